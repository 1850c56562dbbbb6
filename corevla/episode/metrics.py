"""Per-episode driving metrics, computed by the actor from the start, scored as Bench2Drive does.

From the ego's state at every simulation frame (``env.frame_log``), the traffic's speed at
every decision (``env.traffic_log``) and the detections:

- **route completion**: progress along the route over its length, in [0, 1];
- **infractions** and their penalty factors (:data:`PENALTY`, after the CARLA leaderboard /
  Bench2Drive), one factor per infraction:

  ================================  =======
  infraction                        factor
  ================================  =======
  collision with a vehicle          0.60
  collision with a static object    0.65
  off-road                          0.70
  deadlock, or route not completed  0.70
  near miss                         0.90
  ================================  =======

- **driving score** = route completion × the product of the penalty factors;
- **efficiency**: the ego's mean speed over the traffic's mean speed around it (vehicles within
  100 m along the road; the lane's speed limit when there are none), as Bench2Drive's
  efficiency compares the ego with the surrounding traffic (1.0: as fast as the traffic);
- **comfort**: the share of 20-frame windows in which every frame keeps Bench2Drive's bounds:
  longitudinal acceleration in (−4.05, 2.40) m/s², |lateral acceleration| < 4.89 m/s²,
  |jerk| < 8.37 m/s³, |longitudinal jerk| < 4.13 m/s³, |yaw acceleration| < 1.93 rad/s²,
  |yaw rate| < 0.95 rad/s;
- **minimum time to collision** with an object in the ego's path, collisions by kind, speeds,
  accelerations and jerk.
"""

from __future__ import annotations

import math

import numpy as np

from corevla.schemas import Detection, FailureReason

# Bench2Drive comfort bounds.
COMFORT_LON_ACC = (-4.05, 2.40)  # [m/s²]
COMFORT_LAT_ACC = 4.89  # [m/s²]
COMFORT_JERK = 8.37  # [m/s³], magnitude of the jerk vector
COMFORT_LON_JERK = 4.13  # [m/s³]
COMFORT_YAW_ACC = 1.93  # [rad/s²]
COMFORT_YAW_RATE = 0.95  # [rad/s]
COMFORT_WINDOW = 20  # frames
# Infraction penalty factors (CARLA leaderboard / Bench2Drive, plus a near miss).
PENALTY = {"vehicle": 0.60, "obstacle": 0.65, "offroad": 0.70, "deadlock": 0.70, "timeout": 0.70, "near_miss": 0.90}


def _diff(values: np.ndarray, dt: np.ndarray) -> np.ndarray:
    return np.diff(values) / np.where(dt > 0, dt, 1.0) if len(values) > 1 else np.zeros(0)


def comfort_share(t: np.ndarray, speed: np.ndarray, heading: np.ndarray) -> float:
    """The share of ``COMFORT_WINDOW``-frame windows in which every frame keeps the comfort bounds."""
    dt = np.diff(t)
    lon_acc = _diff(speed, dt)  # frame k+1
    yaw_rate = _diff(np.unwrap(heading), dt)
    lat_acc = speed[1:] * yaw_rate
    if len(lon_acc) < 2:
        return 1.0
    yaw_acc = _diff(yaw_rate, dt[1:])  # frame k+2
    lon_jerk = _diff(lon_acc, dt[1:])
    jerk = np.hypot(lon_jerk, _diff(lat_acc, dt[1:]))
    ok = ((lon_acc[1:] > COMFORT_LON_ACC[0]) & (lon_acc[1:] < COMFORT_LON_ACC[1])
          & (np.abs(lat_acc[1:]) < COMFORT_LAT_ACC) & (np.abs(yaw_rate[1:]) < COMFORT_YAW_RATE)
          & (np.abs(yaw_acc) < COMFORT_YAW_ACC) & (np.abs(lon_jerk) < COMFORT_LON_JERK) & (jerk < COMFORT_JERK))
    windows = len(ok) - COMFORT_WINDOW + 1
    if windows <= 0:
        return float(ok.all())
    bad = np.convolve((~ok).astype(np.int64), np.ones(COMFORT_WINDOW, dtype=np.int64), mode="valid")
    return float(np.mean(bad == 0))


def infractions(detections: list[Detection], completed: bool) -> list[str]:
    """The episode's infractions, one entry each, as :data:`PENALTY` names them."""
    out = []
    for d in detections:
        if d.reason is FailureReason.COLLISION:
            kind = d.detail.get("with", "vehicle")
            out.append(kind if kind in ("vehicle", "obstacle") else "vehicle")
        elif d.reason in (FailureReason.OFFROAD, FailureReason.DEADLOCK, FailureReason.NEAR_MISS):
            out.append(d.reason.value)
    if not completed and not any(d.reason.terminal for d in detections):
        out.append("timeout")
    return out


def episode_metrics(env, detections: list[Detection], min_ttc: float, completed: bool) -> dict:
    """Metrics of one finished episode; every value is a plain float/int/dict/list (JSON-able)."""
    log = np.asarray(env.frame_log, dtype=float)  # columns: t, x, y, speed, heading, acc_cmd
    t, x, speed, heading = log[:, 0], log[:, 1], log[:, 3], log[:, 4]
    acc = _diff(speed, np.diff(t))
    jerk = _diff(acc, np.diff(t)[1:]) if len(acc) > 1 else np.zeros(0)
    route = float(env.config["route_length"])
    progress = float(x[-1] - x[0])
    found = infractions(detections, completed)
    collisions = {"vehicle": found.count("vehicle"), "obstacle": found.count("obstacle")}
    completion = float(np.clip(progress / route, 0.0, 1.0)) if route > 0 else 1.0
    traffic = float(np.mean(env.traffic_log)) if getattr(env, "traffic_log", None) else 0.0
    mean_speed = float(speed.mean())
    return {
        "route_progress_m": progress,
        "route_completion": completion,
        "duration_s": float(t[-1] - t[0]),
        "collisions": collisions,
        "infractions": found,
        "mean_speed": mean_speed,
        "max_speed": float(speed.max()),
        "traffic_speed": traffic,
        "efficiency": mean_speed / traffic if traffic > 0 else None,
        "max_accel": float(acc.max()) if len(acc) else 0.0,
        "min_accel": float(acc.min()) if len(acc) else 0.0,
        "max_abs_jerk": float(np.abs(jerk).max()) if len(jerk) else 0.0,
        "min_ttc": min_ttc if math.isfinite(min_ttc) else None,
        "comfort": comfort_share(t, speed, heading),
        "driving_score": completion * math.prod(PENALTY[i] for i in found),
    }

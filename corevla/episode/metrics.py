"""Per-episode driving metrics, computed by the actor from the start.

From the ego's state at every simulation frame (``env.frame_log``) and the detections:
route progress and completion, collisions by kind, speed, longitudinal acceleration and
jerk, minimum time to collision, a Bench2Drive-style comfort share and driving score.
"""

from __future__ import annotations

import math

import numpy as np

from corevla.schemas import Detection, FailureReason

# Bench2Drive comfort bounds (longitudinal only: our ego has no lateral dynamics of note).
COMFORT_ACC = (-4.05, 2.40)  # [m/s²]
COMFORT_JERK = 4.13  # [m/s³], longitudinal
COMFORT_WINDOW = 20  # frames
# Infraction penalties (Bench2Drive / CARLA leaderboard).
PENALTY = {"vehicle": 0.60, "obstacle": 0.65, "timeout": 0.70, "offroad": 0.65, "deadlock": 0.70}


def episode_metrics(env, detections: list[Detection], min_ttc: float, completed: bool) -> dict:
    """Metrics of one finished episode; every value is a plain float/int/dict (JSON-able)."""
    log = np.asarray(env.frame_log, dtype=float)  # columns: t, x, y, speed, heading, acc_cmd
    t, x, speed = log[:, 0], log[:, 1], log[:, 3]
    dt = np.diff(t)
    acc = np.diff(speed) / np.where(dt > 0, dt, 1.0) if len(t) > 1 else np.zeros(0)
    jerk = np.diff(acc) / np.where(dt[1:] > 0, dt[1:], 1.0) if len(acc) > 1 else np.zeros(0)
    ok = (acc[1:] > COMFORT_ACC[0]) & (acc[1:] < COMFORT_ACC[1]) & (np.abs(jerk) < COMFORT_JERK)
    windows = max(len(ok) - COMFORT_WINDOW + 1, 0)
    comfort = (float(np.mean([ok[i:i + COMFORT_WINDOW].all() for i in range(windows)])) if windows else 1.0)
    route = float(env.config["route_length"])
    progress = float(x[-1] - x[0])
    collisions = {"vehicle": 0, "obstacle": 0}
    score = 1.0
    for d in detections:
        if d.reason is FailureReason.COLLISION:
            kind = d.detail.get("with", "vehicle")
            collisions[kind if kind in collisions else "vehicle"] += 1
            score *= PENALTY.get(kind, PENALTY["vehicle"])
        elif d.reason in (FailureReason.OFFROAD, FailureReason.DEADLOCK):
            score *= PENALTY[d.reason.value]
    if not completed and not any(d.reason.terminal for d in detections):
        score *= PENALTY["timeout"]
    completion = float(np.clip(progress / route, 0.0, 1.0)) if route > 0 else 1.0
    return {
        "route_progress_m": progress,
        "route_completion": completion,
        "duration_s": float(t[-1] - t[0]),
        "collisions": collisions,
        "mean_speed": float(speed.mean()),
        "max_speed": float(speed.max()),
        "max_accel": float(acc.max()) if len(acc) else 0.0,
        "min_accel": float(acc.min()) if len(acc) else 0.0,
        "max_abs_jerk": float(np.abs(jerk).max()) if len(jerk) else 0.0,
        "min_ttc": min_ttc if math.isfinite(min_ttc) else None,
        "comfort": comfort,
        "driving_score": completion * score,
    }

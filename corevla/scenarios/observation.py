"""Line-of-sight kinematics observation with a frame history.

highway-env's ``Kinematics`` observation sees every vehicle within range, a stalled car
hidden behind the lead included. This observation sees only what the ego could see: an
object is observed when a straight line from the ego's centre to its centre, or to one of its
two corners nearest the ego, passes through no other object. It returns the ``vehicles``
nearest observed objects (slot 0 is the ego itself) over the last ``frames`` policy steps.

Array layout, float32, shape ``(frames, vehicles, 7)``, oldest frame first; per slot the
features ``presence, x, y, vx, vy, cos_h, sin_h``:

- ego row: x = 0, y = lateral position / 10 m (which lane it is in), vx, vy = own velocity / 30 m/s;
  with ``ego_target_speed``, x holds the ego's target speed / 30 m/s instead (the set point the
  meta-actions move, which its velocity alone does not tell while it speeds up or slows down);
- other rows: position relative to the ego / (100 m, 10 m), velocity relative to the ego / 30 m/s;
- a slot of a vehicle not observed in an older frame is all zeros (presence 0).

Every family observes with the same settings, :data:`corevla.scenarios.switches.DEFAULT_OBSERVATION`
unless the config's ``scenarios.observation`` says otherwise. Like the road switch, that setting
is process-wide (``COREVLA_OBSERVATION`` in the environment, as JSON, which child processes
inherit; :mod:`corevla.scenarios.switches` sets and reads it), because
every process that makes an env (actors, workers, the learner's pools) must observe alike. It
ends up in each env's config, so a replay key holds the observation it was recorded with and a
checkpoint's spec the one it was trained on (a mismatch is refused by ``check_spec``).
"""

from __future__ import annotations

from collections import deque

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.observation import ObservationType

FEATURES = ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")
SCALE_X, SCALE_Y, SCALE_V = 100.0, 10.0, 30.0

def _segments_hit_boxes(origin: np.ndarray, targets: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Which segments origin→target pass through which boxes.

    Args:
        origin: (2,) segment start [m].
        targets: (T, 2) segment ends [m].
        boxes: (B, 5) rectangles as x, y, heading [rad], half length, half width [m].

    Returns:
        (T, B) bool, True where segment t intersects box b (slab test in the box frame).
    """
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    half = boxes[:, 3:5]

    def local(p: np.ndarray) -> np.ndarray:  # (..., 2) world → (..., B, 2) box frames
        d = p[..., None, :] - boxes[:, :2]
        return np.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], axis=-1)

    p0 = local(origin)[None]  # (1, B, 2)
    p1 = local(targets)  # (T, B, 2)
    d = p1 - p0
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - p0) / d
        t2 = (half - p0) / d
    tmin = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
    tmax = np.where(np.isnan(t2), np.inf, np.maximum(t1, t2))
    # A zero-length direction component: inside the slab for all t, or never.
    inside = np.abs(p0) <= half
    tmin = np.where(d == 0, np.where(inside, -np.inf, np.inf), tmin)
    tmax = np.where(d == 0, np.where(inside, np.inf, -np.inf), tmax)
    enter = np.maximum(tmin[..., 0], tmin[..., 1])
    leave = np.minimum(tmax[..., 0], tmax[..., 1])
    return (enter <= leave) & (leave >= 0.0) & (enter <= 1.0)


class OcclusionKinematicsObservation(ObservationType):
    """Kinematics of the nearest objects in line of sight, over a short history.

    Args:
        env: the scenario env (its road objects carry a stable ``uid``).
        vehicles: slots per frame, the ego included.
        frames: history length in policy steps.
        range: perception radius [m].
        occlusion: when False, every object within range is observed (highway-env's behaviour).
        ego_target_speed: the ego row's x feature holds the ego's target speed (else 0).
    """

    def __init__(self, env, vehicles: int = 8, frames: int = 5, range: float = 150.0,
                 occlusion: bool = True, ego_target_speed: bool = False, **_: object) -> None:
        super().__init__(env)
        self.vehicles, self.frames = int(vehicles), int(frames)
        self.range, self.occlusion = float(range), bool(occlusion)
        self.ego_target_speed = bool(ego_target_speed)
        self.history: deque[dict[int, np.ndarray]] = deque(maxlen=self.frames)
        self.visible_uids: list[int] = []

    def space(self) -> spaces.Space:
        return spaces.Box(-np.inf, np.inf, (self.frames, self.vehicles, len(FEATURES)), np.float32)

    def visible(self) -> list:
        """Objects (not the ego) within range and in line of sight, nearest first."""
        ego = self.observer_vehicle
        others = [o for o in self.env.road.vehicles + self.env.road.objects if o is not ego]
        if not others:
            return []
        pos = np.array([o.position for o in others])
        dist = np.linalg.norm(pos - ego.position, axis=1)
        order = [i for i in np.argsort(dist, kind="stable") if dist[i] <= self.range]
        if not self.occlusion or len(order) < 2:
            return [others[i] for i in order]
        cand = [others[i] for i in order]
        boxes = np.array([[o.position[0], o.position[1], o.heading, o.LENGTH / 2 * 0.95,
                           o.WIDTH / 2 * 0.95] for o in cand])
        # Sight points: the centre and the two corners nearest the ego.
        pts = []
        for o in cand:
            corners = o.polygon()[:4]
            near = corners[np.argsort(np.linalg.norm(corners - ego.position, axis=1))[:2]]
            pts.append(np.vstack([o.position, near]))
        pts = np.array(pts)  # (C, 3, 2)
        hits = _segments_hit_boxes(ego.position, pts.reshape(-1, 2), boxes).reshape(len(cand), 3, -1)
        idx = np.arange(len(cand))
        hits[idx, :, idx] = False  # an object does not hide itself
        blocked = hits.any(axis=2).all(axis=1)
        return [o for o, b in zip(cand, blocked) if not b]

    def _row(self, o, ego) -> np.ndarray:
        if o is ego:
            x = float(getattr(ego, "target_speed", 0.0)) / SCALE_V if self.ego_target_speed else 0.0
            return np.array([1.0, x, ego.position[1] / SCALE_Y, ego.velocity[0] / SCALE_V,
                             ego.velocity[1] / SCALE_V, np.cos(ego.heading), np.sin(ego.heading)])
        rel = o.position - ego.position
        vel = o.velocity - ego.velocity
        return np.array([1.0, rel[0] / SCALE_X, rel[1] / SCALE_Y, vel[0] / SCALE_V,
                         vel[1] / SCALE_V, np.cos(o.heading), np.sin(o.heading)])

    def observe(self) -> np.ndarray:
        if not self.env.road:
            return np.zeros(self.space().shape, dtype=np.float32)
        ego = self.observer_vehicle
        seen = self.visible()
        frame = {-1: self._row(ego, ego)}
        for o in seen:
            frame[o.uid] = self._row(o, ego)
        self.history.append(frame)
        self.visible_uids = [o.uid for o in seen[: self.vehicles - 1]]
        obs = np.zeros((self.frames, self.vehicles, len(FEATURES)), dtype=np.float32)
        offset = self.frames - len(self.history)
        for f, past in enumerate(self.history):
            for slot, uid in enumerate([-1, *self.visible_uids]):
                row = past.get(uid)
                if row is not None:
                    obs[offset + f, slot] = row
        return obs

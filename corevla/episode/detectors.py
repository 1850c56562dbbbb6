"""Failure detectors: separate, configurable functions run at every decision step.

Each detector is built from its config section and called with a :class:`StepContext`; it
returns a :class:`~corevla.schemas.Detection` or ``None``. Terminal reasons (collision,
off-road, deadlock) end the episode; near miss and uncertainty flag it and driving goes on
(each fires at most once per episode, at its first occurrence).

Definitions:

- **collision**: the ego's box intersected another object's (highway-env's ``crashed``).
  Severity grows with the closing speed at impact: 0.5 + v_rel / 30 m/s, capped at 1.
- **off-road**: the ego's centre is outside every lane. Severity 0.8.
- **deadlock**: the ego has been below ``speed`` m/s for ``duration`` s while the nearest
  object ahead in its path (within ``lookahead`` m) is itself stopped — it has nowhere to go
  — or for ``open_road_duration`` s with nothing blocking it. Severity 0.6.
- **near miss**: for an object ahead in the ego's path (lateral overlap of the boxes plus
  0.3 m), time to collision gap / closing speed below ``ttc`` s, or a bumper gap below
  ``gap`` m while the ego moves faster than 1 m/s. Severity 1 − TTC / ``ttc`` (gap case:
  1 − gap / ``gap``), at least 0.1.
- **uncertainty**: the entropy of the policy's action distribution above ``entropy`` nats.
  Severity = entropy / log(number of actions).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from corevla.config import DetectorsSection
from corevla.policy.builtin import Decision
from corevla.scenarios.geometry import Ahead, kind_of, objects_ahead
from corevla.schemas import Detection, FailureReason

__all__ = ["Ahead", "StepContext", "build_detectors", "objects_ahead", "worst"]


@dataclass
class StepContext:
    """What a detector sees at one decision step (after the step was simulated)."""

    env: object
    step: int
    time: float  # [s]
    decision: Decision | None
    memory: dict = field(default_factory=dict)  # per-episode state, shared by the detectors
    _ahead: list[Ahead] | None = None

    @property
    def ahead(self) -> list[Ahead]:
        """Objects in the ego's path, nearest first (computed once per step)."""
        if self._ahead is None:
            self._ahead = objects_ahead(self.env)
        return self._ahead


Detector = Callable[[StepContext], Detection | None]


def collision_detector(cfg) -> Detector:
    def detect(ctx: StepContext) -> Detection | None:
        ego = ctx.env.vehicle
        if not ego.crashed:
            return None
        others = [o for o in ctx.env.road.vehicles + ctx.env.road.objects if o is not ego and o.crashed]
        hit = min(others, key=lambda o: np.linalg.norm(o.position - ego.position), default=None)
        v_rel = float(ctx.memory.get("prev_ego_speed", ego.speed) - (hit.speed if hit is not None else 0.0))
        return Detection(reason=FailureReason.COLLISION, step=ctx.step, time=ctx.time,
                         severity=min(1.0, 0.5 + max(v_rel, 0.0) / 30.0), score=v_rel,
                         detail={"with": kind_of(hit) if hit is not None else "unknown",
                                 "other_uid": getattr(hit, "uid", None)})
    return detect


def offroad_detector(cfg) -> Detector:
    def detect(ctx: StepContext) -> Detection | None:
        ego = ctx.env.vehicle
        if ego.on_road:
            return None
        return Detection(reason=FailureReason.OFFROAD, step=ctx.step, time=ctx.time, severity=0.8,
                         score=float(ego.position[1]), detail={"y": float(ego.position[1])})
    return detect


def deadlock_detector(cfg) -> Detector:
    def detect(ctx: StepContext) -> Detection | None:
        ego = ctx.env.vehicle
        if ego.speed >= cfg.speed:
            ctx.memory.pop("stopped_since", None)
            return None
        since = ctx.memory.setdefault("stopped_since", ctx.time)
        stopped = ctx.time - since
        ahead = [a for a in ctx.ahead if a.gap <= cfg.lookahead]
        blocker = ahead[0] if ahead else None
        blocked = blocker is not None and abs(blocker.obj.speed) < cfg.speed
        if (blocked and stopped >= cfg.duration) or stopped >= cfg.open_road_duration:
            return Detection(reason=FailureReason.DEADLOCK, step=ctx.step, time=ctx.time, severity=0.6,
                             score=stopped, detail={"stopped_s": stopped, "blocked": blocked,
                                                    "blocker_uid": getattr(blocker.obj, "uid", None) if blocker else None})
        return None
    return detect


def near_miss_detector(cfg) -> Detector:
    def detect(ctx: StepContext) -> Detection | None:
        if ctx.memory.get("near_miss_fired") or ctx.env.vehicle.crashed:
            return None
        moving = ctx.env.vehicle.speed > 1.0
        for a in ctx.ahead:
            if a.ttc < cfg.ttc or (moving and a.gap < cfg.gap):
                ctx.memory["near_miss_fired"] = True
                sev = 1.0 - a.ttc / cfg.ttc if a.ttc < cfg.ttc else 1.0 - a.gap / cfg.gap
                return Detection(reason=FailureReason.NEAR_MISS, step=ctx.step, time=ctx.time,
                                 severity=float(np.clip(sev, 0.1, 1.0)), score=min(a.ttc, 1e6),
                                 detail={"ttc": min(a.ttc, 1e6), "gap": a.gap, "other_uid": getattr(a.obj, "uid", None)})
            if a.gap > 150.0:
                break
        return None
    return detect


def uncertainty_detector(cfg) -> Detector:
    def detect(ctx: StepContext) -> Detection | None:
        probs = ctx.decision.probs if ctx.decision is not None else None
        if probs is None or ctx.memory.get("uncertainty_fired"):
            return None
        p = np.clip(np.asarray(probs, dtype=float), 1e-12, 1.0)
        entropy = float(-(p * np.log(p)).sum())
        if entropy <= cfg.entropy:
            return None
        ctx.memory["uncertainty_fired"] = True
        return Detection(reason=FailureReason.UNCERTAINTY, step=ctx.step, time=ctx.time,
                         severity=float(min(1.0, entropy / math.log(len(p)))), score=entropy,
                         detail={"entropy": entropy})
    return detect


_BUILDERS = {"collision": collision_detector, "offroad": offroad_detector, "deadlock": deadlock_detector,
             "near_miss": near_miss_detector, "uncertainty": uncertainty_detector}


def build_detectors(cfg: DetectorsSection) -> list[tuple[str, Detector]]:
    """The enabled detectors, in a fixed order (terminal reasons first)."""
    return [(name, build(getattr(cfg, name))) for name, build in _BUILDERS.items() if getattr(cfg, name).enabled]


def worst(detections: list[Detection]) -> Detection | None:
    """The detection a report is filed under: terminal before non-terminal, then severity."""
    return max(detections, key=lambda d: (d.reason.terminal, d.severity), default=None)

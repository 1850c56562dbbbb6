"""Geometry of the ego's path: what is ahead of it, the bumper gap and time to collision."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PATH_MARGIN = 0.3  # [m] added to the half widths when deciding "in the ego's path"


@dataclass(frozen=True)
class Ahead:
    """An object in the ego's path: bumper gap [m], closing speed [m/s], TTC [s] (inf if opening)."""

    obj: object
    gap: float
    closing: float
    ttc: float


def objects_ahead(env) -> list[Ahead]:
    """Objects ahead of the ego whose boxes overlap its path laterally, nearest first.

    The path frame follows the lane, not the ego's heading, so a car stopped halfway through
    a lane change still sees what blocks it.
    """
    ego = env.vehicle
    heading = ego.lane.heading_at(ego.lane.local_coordinates(ego.position)[0]) if ego.lane else ego.heading
    c, s = math.cos(heading), math.sin(heading)
    ego_v = float(ego.velocity @ np.array([c, s]))
    out = []
    for o in env.road.vehicles + env.road.objects:
        if o is ego:
            continue
        d = o.position - ego.position
        dx, dy = d[0] * c + d[1] * s, -d[0] * s + d[1] * c
        if dx <= 0 or abs(dy) > (ego.WIDTH + o.WIDTH) / 2 + PATH_MARGIN:
            continue
        gap = dx - (ego.LENGTH + o.LENGTH) / 2
        closing = ego_v - float(o.velocity @ np.array([c, s]))
        ttc = gap / closing if closing > 1e-6 and gap > 0 else (0.0 if gap <= 0 else math.inf)
        out.append(Ahead(o, float(gap), float(closing), float(ttc)))
    return sorted(out, key=lambda a: a.gap)


def kind_of(obj) -> str:
    """The kind of a road object: "obstacle" (static or walking) or "vehicle"."""
    from highway_env.vehicle.objects import Obstacle

    from corevla.scenarios.vehicles import WalkingObstacle

    return "obstacle" if isinstance(obj, (Obstacle, WalkingObstacle)) else "vehicle"


def lane_lines(road, step_m: float = 5.0) -> list[dict]:
    """The road's lane markings as polylines: ``{"points": [[x, y], ...] [m], "style"}`` with
    style ``"continuous"`` or ``"striped"``, one per drawn lane border (highway-env's
    ``line_types``; a border shared by two lanes comes once per lane). Straight lanes are two
    points; curved ones are sampled every ``step_m`` metres along the lane."""
    from highway_env.road.lane import LineType, StraightLane

    out = []
    for lane in road.network.lanes_list():
        length = float(lane.length)
        n = 1 if isinstance(lane, StraightLane) else max(1, int(math.ceil(length / step_m)))
        s_values = np.linspace(0.0, length, n + 1)
        for side, line in zip((-0.5, 0.5), lane.line_types):
            if line == LineType.NONE:
                continue
            pts = [[float(c) for c in lane.position(s, side * lane.width_at(s))] for s in s_values]
            out.append({"points": pts, "style": "striped" if line == LineType.STRIPED else "continuous"})
    return out

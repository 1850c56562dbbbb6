"""The road every family drives on: highway-env's :class:`Road`, or the same road made fast.

Profiled on the suite, about 95% of a simulated episode is inside ``Road.act``/``Road.step``:
every IDM vehicle looks for its leader and follower by projecting *every* other object onto a
lane, once per frame and per lane it considers, and ``Road.step`` checks every pair of
objects for a collision. :class:`FastRoad` does the same work with less of it and changes no
bit of the result:

- **Neighbour search.** The first query on a lane in a frame projects every object onto that
  lane once (with the lane's own ``local_coordinates`` and ``on_lane``, so every number is the
  one the stock search computes) and keeps the objects on it sorted along the lane; every
  later query on that lane in the same frame is a bisection. Ties are broken exactly as the
  stock loop breaks them (the leader: the last of equals in list order; the follower: the
  first). The tables are dropped whenever positions can have changed: at every ``step``, and
  whenever the list of vehicles or objects is not the one they were built from.
- **Collision broad phase.** Objects are sorted by x; a pair whose x distance exceeds both
  reaches (half the diagonal plus the distance covered in the frame, each) plus a margin
  cannot pass the stock spherical pre-check, so it is not checked. The pairs left are checked
  with the stock ``handle_collisions`` in the stock order (vehicle i against the vehicles
  after it, then against the objects), so the same impacts win.

Whatever the fast path cannot prove equal, it hands to the stock code: a road that searches
connected lanes, an object class with its own collision code, a position that is not finite.

The switch is process-wide (``scenarios.fast_road`` in the config, ``COREVLA_FAST_ROAD`` in
the environment, which child processes inherit). It is not part of an env's config, so a
replay key is the same whichever road recorded it, and replays on either.
"""

from __future__ import annotations

import math
from bisect import bisect_left

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.utils import wrap_to_pi
from highway_env.vehicle.objects import Landmark, RoadObject

from corevla.scenarios.switches import fast_road_enabled

#: [m] added to the broad phase's reach: far above any rounding in the stock pre-check.
BROAD_PHASE_MARGIN_M = 1e-3


def make_road(network: RoadNetwork, np_random, fast: bool | None = None) -> Road:
    """The road of a family's env: :class:`FastRoad` unless the switch (or ``fast``) says no,
    then the stock road. On the fast road a plain ``network`` becomes a
    :class:`FastRoadNetwork` (the same object, its class changed: it adds only a cache)."""
    if not (fast_road_enabled() if fast is None else fast):
        return Road(network=network, np_random=np_random, record_history=False)
    if type(network) is RoadNetwork:
        network.__class__ = FastRoadNetwork
    return FastRoad(network=network, np_random=np_random, record_history=False)


def axis_lane(lane) -> tuple[float, float] | None:
    """``(x0, y0)`` of a straight lane that runs along +x: its ``local_coordinates`` of a point
    are exactly ``(x - x0, y - y0)`` (the products with 1 and 0 are exact, however the dot
    product is evaluated), so they can be taken for many points at once. None otherwise."""
    if type(lane) is not StraightLane:
        return None
    d, n = lane.direction, lane.direction_lateral
    if d[0] == 1.0 and d[1] == 0.0 and n[0] == 0.0 and n[1] == 1.0 and lane.heading == 0.0:
        return float(lane.start[0]), float(lane.start[1])
    return None


class FastRoadNetwork(RoadNetwork):
    """A :class:`RoadNetwork` whose closest-lane search (run for every vehicle after every
    frame) takes the distances to all lanes along +x in one numpy pass, with the stock
    arithmetic, operation for operation; other lanes use their own ``distance_with_heading``."""

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_closest", None)
        return state

    def _closest_table(self):
        table = self.__dict__.get("_closest")
        built_for = (id(self.graph), sum(len(ls) for to in self.graph.values() for ls in to.values()))
        if table is None or table[0] != built_for:
            indexes, lanes = [], []
            for _from, to_dict in self.graph.items():
                for _to, lane_list in to_dict.items():
                    for _id, lane in enumerate(lane_list):
                        indexes.append((_from, _to, _id))
                        lanes.append(lane)
            axis = [axis_lane(lane) for lane in lanes]
            x0 = np.array([a[0] if a else 0.0 for a in axis])
            y0 = np.array([a[1] if a else 0.0 for a in axis])
            length = np.array([float(lane.length) if a else 0.0 for lane, a in zip(lanes, axis)])
            others = [(k, lane) for k, (lane, a) in enumerate(zip(lanes, axis)) if a is None]
            first_axis = next((lane for lane, a in zip(lanes, axis) if a is not None), None)
            table = (built_for, indexes, x0, y0, length, others, first_axis)
            self.__dict__["_closest"] = table
        return table

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None):
        """The index of the lane closest to ``position`` (and ``heading``), as the stock search picks it."""
        _, indexes, x0, y0, length, others, first_axis = self._closest_table()
        if first_axis is None:
            return super().get_closest_lane_index(position, heading)
        s = position[0] - x0
        r = position[1] - y0
        dist = np.abs(r) + np.maximum(s - length, 0.0) + np.maximum(0.0 - s, 0.0)
        if heading is not None:
            # every lane along +x has heading 0: the stock angle term, the same for all of them
            dist = dist + 1.0 * np.abs(wrap_to_pi(heading - first_axis.heading_at(0.0)))
        for k, lane in others:
            dist[k] = lane.distance_with_heading(position, heading)
        return indexes[int(np.argmin(dist))]


_STOCK_COLLISIONS: dict[type, bool] = {}


def _stock_collisions(cls: type) -> bool:
    """Whether objects of ``cls`` collide with highway-env's own code (what the broad phase assumes)."""
    known = _STOCK_COLLISIONS.get(cls)
    if known is None:
        known = _STOCK_COLLISIONS[cls] = (
            getattr(cls, "handle_collisions", None) is RoadObject.handle_collisions
            and getattr(cls, "_is_colliding", None) is RoadObject._is_colliding)
    return known


class FastRoad(Road):
    """highway-env's :class:`Road` with a per-frame, per-lane neighbour table and a collision
    broad phase; every trajectory is bit-identical to the stock road's (see the module doc)."""

    #: the suite's vehicles (:mod:`corevla.scenarios.vehicles`) use their scalar clip on this road
    fast_maths = True

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._drop_tables()

    # the tables are a cache of this frame: never copied (a deep copy of the env rebuilds them)
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for k in ("_tables", "_built_from", "_pinned", "_frame_xy"):
            state.pop(k, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._drop_tables()

    def _drop_tables(self) -> None:
        self._tables: dict = {}
        self._built_from: tuple | None = None
        self._pinned: tuple = ()  # holds the objects the tables name, so their ids stay theirs
        self._frame_xy = None  # this frame's positions, for the lanes along +x

    def invalidate(self) -> None:
        """Forget this frame's tables: call after moving objects by hand between steps."""
        self._drop_tables()

    def _lane_table(self, lane) -> tuple[list[float], list[tuple[float, int, object]]]:
        vehicles, objects = self.vehicles, self.objects
        built_from = (tuple(map(id, vehicles)), tuple(map(id, objects)))
        if built_from != self._built_from:
            self._tables = {}
            self._built_from = built_from
            self._pinned = (list(vehicles), list(objects))
            self._frame_xy = None
        table = self._tables.get(lane)
        if table is None:
            axis = axis_lane(lane)
            rows = self._axis_rows(lane, axis) if axis is not None else None
            if rows is None:
                rows = []
                for order, v in enumerate(vehicles + objects):
                    if isinstance(v, Landmark):
                        continue
                    s_v, lat_v = lane.local_coordinates(v.position)
                    if lane.on_lane(v.position, s_v, lat_v, margin=1):
                        rows.append((s_v, order, v))
                rows.sort(key=lambda r: (r[0], r[1]))
            table = self._tables[lane] = ([r[0] for r in rows], rows)
        return table

    def _axis_rows(self, lane, axis: tuple[float, float]) -> list | None:
        """The rows of a lane along +x in one numpy pass (None where a position is not finite)."""
        if self._frame_xy is None:
            everything = self._pinned[0] + self._pinned[1]
            order = [k for k, v in enumerate(everything) if not isinstance(v, Landmark)]
            xy = np.array([everything[k].position for k in order], dtype=float).reshape(-1, 2)
            self._frame_xy = (xy, np.array(order, dtype=np.int64), everything, bool(np.isfinite(xy).all()))
        xy, order, everything, finite = self._frame_xy
        if not finite:
            return None
        s_v = xy[:, 0] - axis[0]
        lat_v = xy[:, 1] - axis[1]
        # StraightLane.on_lane with margin 1, term for term
        on = (np.abs(lat_v) <= lane.width_at(0.0) / 2 + 1) & (-lane.VEHICLE_LENGTH <= s_v) \
            & (s_v < lane.length + lane.VEHICLE_LENGTH)
        idx = np.flatnonzero(on)
        idx = idx[np.lexsort((order[idx], s_v[idx]))]
        return [(s, int(o), everything[o]) for s, o in zip(s_v[idx].tolist(), order[idx].tolist())]

    def neighbour_vehicles(self, vehicle, lane_index=None):
        """The leader and the follower of ``vehicle`` on ``lane_index`` (default: its own lane),
        as :meth:`Road.neighbour_vehicles` finds them."""
        if self.neighbour_vehicles_connected_lanes:
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        if s != s:  # NaN: no comparison holds in the stock loop
            return None, None
        keys, rows = self._lane_table(lane)
        n = len(rows)
        i = bisect_left(keys, s)
        # leader: the smallest s_v >= s; of equals, the last in list order (rows are sorted by it)
        front = None
        j = i
        while j < n and rows[j][2] is vehicle:
            j += 1
        if j < n:
            k, m = keys[j], j
            while m + 1 < n and keys[m + 1] == k:
                m += 1
            while rows[m][2] is vehicle:
                m -= 1
            front = rows[m][2]
        # follower: the largest s_v < s; of equals, the first in list order
        rear = None
        if i > 0:
            rear = rows[bisect_left(keys, keys[i - 1])][2]
        return front, rear

    def step(self, dt: float) -> None:
        """Step every vehicle, then check for collisions the pairs that can collide, in the stock order."""
        for vehicle in self.vehicles:
            vehicle.step(dt)
        self._drop_tables()
        pairs = self._collision_pairs(dt)
        if pairs is None:
            return self._stock_collisions(dt)
        vehicles, objects, n = self.vehicles, self.objects, len(self.vehicles)
        for i, j in pairs:
            vehicles[i].handle_collisions(vehicles[j] if j < n else objects[j - n], dt)

    def _stock_collisions(self, dt: float) -> None:
        for i, vehicle in enumerate(self.vehicles):
            for other in self.vehicles[i + 1:]:
                vehicle.handle_collisions(other, dt)
            for other in self.objects:
                vehicle.handle_collisions(other, dt)

    def _collision_pairs(self, dt: float) -> list[tuple[int, int]] | None:
        """The (i, j) pairs the stock loop would not rule out by its spherical pre-check, sorted
        in its order (j >= len(vehicles) names an object); None where the broad phase cannot
        be sure (then the stock loop runs)."""
        n = len(self.vehicles)
        items = []
        for idx, o in enumerate(self.vehicles + self.objects):
            if not _stock_collisions(type(o)):
                return None
            x = float(o.position[0])
            reach = o.diagonal / 2 + abs(o.speed) * dt
            if not (math.isfinite(x) and math.isfinite(reach)):
                return None
            items.append((x, reach, idx))
        items.sort()
        max_reach = max((r for _, r, _ in items), default=0.0)
        pairs = []
        for a, (xa, ra, ia) in enumerate(items):
            limit = ra + max_reach + BROAD_PHASE_MARGIN_M
            for b in range(a + 1, len(items)):
                xb, rb, ib = items[b]
                dx = xb - xa
                if dx > limit:
                    break
                if dx <= ra + rb + BROAD_PHASE_MARGIN_M:
                    i, j = (ia, ib) if ia < ib else (ib, ia)
                    if i < n:  # object against object is never checked
                        pairs.append((i, j))
        pairs.sort()
        return pairs

"""The built-in scenario families: two nominal, seven long-tail.

Each env class declares the parameters it draws per seed (``PARAMETERS``, in draw order: see
:mod:`corevla.scenarios.params`), turns them into its config in ``scenario_from(values)`` and
builds the situation in ``_create_hazards()``. Distances are along x [m], speeds [m/s], times [s].
Lane 0 is the leftmost lane; the ego is put where the family forces the reaction it claims
to test (in the hazard's lane, with the lead hiding the hazard where the family says so).
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import LineType, SineLane, StraightLane
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.objects import Obstacle

from corevla.scenarios.base import LANE_WIDTH, CorevlaEnv
from corevla.scenarios.params import Dist, Param
from corevla.scenarios.road import make_road
from corevla.scenarios.vehicles import ScriptedVehicle, StalledVehicle, TrafficVehicle, Trigger, WalkingObstacle


def _lane_pos(lane_id: int, x: float) -> np.ndarray:
    return np.array([x, lane_id * LANE_WIDTH], dtype=float)


class HighwayDenseEnv(CorevlaEnv):
    """Nominal: dense four-lane highway traffic."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(lanes_count=4, route_length=450.0, duration=35.0)
        config["traffic"] = dict(config["traffic"], count=20, window=[-60.0, 380.0])
        return config

    PARAMETERS = (
        Param("ego.lane", Dist.INTEGER, 0, 4, units="lane", doc="the ego's lane (0: leftmost)"),
        Param("ego.speed", Dist.UNIFORM, 21.0, 25.0, units="m/s", doc="the ego's initial speed"),
        Param("traffic.count", Dist.INTEGER, 16, 25, units="vehicles", doc="IDM vehicles around the ego"),
    )

    @classmethod
    def scenario_from(cls, v):
        return {
            "ego": {"lane": v["ego.lane"], "speed": v["ego.speed"]},
            "traffic": {"count": v["traffic.count"], "speed": [20.0, 27.0]},
        }


class _MergeRoadEnv(CorevlaEnv):
    """A three-lane highway with an on-ramp joining the right lane (highway-env merge layout)."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(lanes_count=3, route_length=450.0, duration=30.0)
        config["ego"] = dict(config["ego"], lane=2)
        config["scenario"] = {"merge_start": 300.0, "merge_length": 100.0, "ramp_count": 2}
        return config

    def _create_road(self) -> None:
        n_lanes = self.config["lanes_count"]
        x_b = float(self.config["scenario"]["merge_start"])
        x_c = x_b + float(self.config["scenario"]["merge_length"])
        end = float(self.config["road_length"])
        c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
        net = RoadNetwork()
        for i in range(n_lanes):
            left = c if i == 0 else s
            right = c if i == n_lanes - 1 else n
            for _from, _to, x0, x1, r in (("a", "b", 0.0, x_b, right), ("b", "c", x_b, x_c, n if i == n_lanes - 1 else right),
                                          ("c", "d", x_c, end, right)):
                net.add_lane(_from, _to, StraightLane([x0, i * LANE_WIDTH], [x1, i * LANE_WIDTH],
                                                      line_types=[left, r], speed_limit=30.0))
        y_merge = n_lanes * LANE_WIDTH
        amplitude, converge = 3.25, 80.0
        ramp = StraightLane([0.0, y_merge + 2 * amplitude], [x_b - converge, y_merge + 2 * amplitude],
                            line_types=[c, c], forbidden=True, speed_limit=30.0)
        bend = SineLane(ramp.position(x_b - converge, -amplitude), [x_b, y_merge + amplitude], amplitude,
                        2 * np.pi / (2 * converge), np.pi / 2, line_types=[c, c], forbidden=True,
                        speed_limit=30.0)
        merge = StraightLane([x_b, y_merge], [x_c, y_merge], line_types=[s, c], forbidden=True,
                             speed_limit=30.0)
        net.add_lane("j", "k", ramp)
        net.add_lane("k", "b", bend)
        net.add_lane("b", "c", merge)
        self.road = make_road(net, self.np_random)
        self.add(Obstacle(self.road, merge.position(merge.length, 0.0)))
        self.ramp = ramp

    def lane(self, lane_id: int):
        return self.road.network.get_lane(("a", "b", lane_id))

    def ramp_vehicle(self, x: float, speed: float, cls=TrafficVehicle):
        """A vehicle on the ramp at ramp coordinate x [m], routed into the highway."""
        v = cls(self.road, self.ramp.position(x, 0.0), 0.0, speed)
        v.target_speed = speed
        v.plan_route_to("d")
        return v


class MergeRampEnv(_MergeRoadEnv):
    """Nominal: on-ramp merge traffic joining the right lane."""

    PARAMETERS = (
        Param("ego.lane", Dist.INTEGER, 1, 3, units="lane", doc="the ego's lane (0: leftmost)"),
        Param("ego.speed", Dist.UNIFORM, 21.0, 25.0, units="m/s", doc="the ego's initial speed"),
        Param("traffic.count", Dist.INTEGER, 8, 13, units="vehicles", doc="IDM vehicles on the highway"),
        Param("scenario.ramp_count", Dist.INTEGER, 2, 5, units="vehicles", doc="vehicles joining from the ramp"),
        Param("scenario.merge_start", Dist.UNIFORM, 260.0, 340.0, units="m", doc="where the ramp meets the highway"),
    )

    @classmethod
    def scenario_from(cls, v):
        return {
            "ego": {"lane": v["ego.lane"], "speed": v["ego.speed"]},
            "traffic": {"count": v["traffic.count"]},
            "scenario": {"ramp_count": v["scenario.ramp_count"], "merge_start": v["scenario.merge_start"],
                         "ramp_speed": [18.0, 23.0]},
        }

    def _create_hazards(self) -> None:
        sc = self.config["scenario"]
        lo, hi = sc.get("ramp_speed", [18.0, 23.0])
        x = 20.0 + float(self.np_random.uniform(0.0, 30.0))
        for _ in range(int(sc["ramp_count"])):
            v = self.add(self.ramp_vehicle(x, float(self.np_random.uniform(lo, hi))))
            v.randomize_behavior()
            x += 35.0 + float(self.np_random.uniform(0.0, 40.0))


class StalledRevealEnv(CorevlaEnv):
    """Long tail: on a wet road the lead changes lanes late and reveals a broken-down car."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(duration=40.0)
        config["ego"] = dict(config["ego"], max_brake=-6.0)
        config["scenario"] = {"stall_ahead": 220.0, "lead_gap": 22.0, "reveal": 35.0, "swerve_to": 0,
                              "box_left": None, "box_right": None}
        return config

    PARAMETERS = (
        Param("ego.lane", Dist.INTEGER, 1, 3, units="lane", doc="the ego's lane, the stalled car's too"),
        Param("scenario.stall_ahead", Dist.UNIFORM, 100.0, 170.0, units="m", doc="the stalled car, ahead of the ego"),
        Param("ego.speed", Dist.UNIFORM, 23.0, 27.0, units="m/s", doc="the ego's initial speed, the lead's too"),
        Param("ego.max_brake", Dist.UNIFORM, -5.0, -4.0, units="m/s²", doc="the ego's braking limit (a wet road)"),
        Param("traffic.count", Dist.INTEGER, 6, 11, units="vehicles", doc="IDM vehicles around the ego"),
        Param("scenario.lead_gap", Dist.UNIFORM, 16.0, 28.0, units="m", doc="the lead that hides the stalled car"),
        Param("scenario.reveal", Dist.UNIFORM, 6.0, 20.0, units="m", doc="how far before the stalled car the lead swerves"),
        Param("scenario.box_left", Dist.UNIFORM, -6.0, 4.0, present=0.85, units="m",
              doc="a car beside the ego on the left, its offset (none: the lane is free)"),
        Param("scenario.box_right", Dist.UNIFORM, -6.0, 4.0, present=0.9, units="m",
              doc="a car beside the ego on the right, its offset (none: the lane is free)"),
    )

    @classmethod
    def scenario_from(cls, v):
        ego_lane, stall = v["ego.lane"], v["scenario.stall_ahead"]
        return {
            "ego": {"lane": ego_lane, "speed": v["ego.speed"], "max_brake": v["ego.max_brake"]},
            "traffic": {"count": v["traffic.count"]},
            "route_length": stall + 120.0,
            "scenario": {"stall_ahead": stall, "lead_gap": v["scenario.lead_gap"], "reveal": v["scenario.reveal"],
                         "swerve_to": ego_lane - 1,
                         # Cars beside the ego (offset [m], or none) keep the escape lanes busy.
                         "box_left": v["scenario.box_left"], "box_right": v["scenario.box_right"]},
        }

    def _create_hazards(self) -> None:
        sc, ego = self.config["scenario"], self.vehicle
        lane_id, x0 = int(self.config["ego"]["lane"]), float(ego.position[0])
        x_stall = x0 + float(sc["stall_ahead"])
        self.add(StalledVehicle(self.road, _lane_pos(lane_id, x_stall), 0.0, 0.0))
        lead = ScriptedVehicle(self.road, _lane_pos(lane_id, x0 + float(sc["lead_gap"])), 0.0, ego.speed,
                               enable_lane_change=False)
        lead.target_speed = ego.speed
        self.add(lead.script(Trigger(at_x=x_stall - float(sc["reveal"])), lane_to=int(sc["swerve_to"]),
                             lateral_tau=0.4, blind_until_fired=True))
        self.keep_clear += [(lane_id, x0 - 10.0, x_stall + 30.0),
                            (int(sc["swerve_to"]), x_stall - 120.0, x_stall + 40.0)]
        for side, dx in ((lane_id - 1, sc.get("box_left")), (lane_id + 1, sc.get("box_right"))):
            if dx is not None and 0 <= side < self.config["lanes_count"]:
                v = TrafficVehicle(self.road, _lane_pos(side, x0 + float(dx)), 0.0, ego.speed, enable_lane_change=False)
                v.target_speed = ego.speed
                self.add(v)


class CutInEnv(CorevlaEnv):
    """Long tail: a car in the next lane cuts in with a short gap and brakes."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(duration=35.0, route_length=400.0)
        config["scenario"] = {"from_lane": 0, "ahead": 10.0, "speed_delta": -2.0, "at": 2.0,
                              "brake": 5.0, "brake_to": 12.0}
        return config

    PARAMETERS = (
        Param("ego.lane", Dist.INTEGER, 1, 3, units="lane", doc="the ego's lane, the one cut into"),
        Param("ego.speed", Dist.UNIFORM, 23.0, 27.0, units="m/s", doc="the ego's initial speed"),
        Param("traffic.count", Dist.INTEGER, 6, 11, units="vehicles", doc="IDM vehicles around the ego"),
        Param("cut_from_left", Dist.BERNOULLI, p=0.5, doc="the cutter comes from the left lane (it does anyway when the ego is in the rightmost lane)"),
        Param("scenario.ahead", Dist.UNIFORM, 4.0, 14.0, units="m", doc="the cutter's start, ahead of the ego"),
        Param("scenario.speed_delta", Dist.UNIFORM, -4.0, 0.0, units="m/s", doc="the cutter's speed against the ego's"),
        Param("scenario.at", Dist.UNIFORM, 1.0, 4.0, units="s", doc="when it cuts in"),
        Param("scenario.brake", Dist.UNIFORM, 4.0, 7.0, units="m/s²", doc="how hard it brakes once in"),
        Param("scenario.brake_to", Dist.UNIFORM, 8.0, 16.0, units="m/s", doc="the speed it brakes to"),
    )

    @classmethod
    def scenario_from(cls, v):
        ego_lane = v["ego.lane"]
        return {
            "ego": {"lane": ego_lane, "speed": v["ego.speed"]},
            "traffic": {"count": v["traffic.count"]},
            "scenario": {"from_lane": ego_lane - 1 if v["cut_from_left"] or ego_lane == 2 else ego_lane + 1,
                         "ahead": v["scenario.ahead"], "speed_delta": v["scenario.speed_delta"], "at": v["scenario.at"],
                         "brake": v["scenario.brake"], "brake_to": v["scenario.brake_to"]},
        }

    def _create_hazards(self) -> None:
        sc, ego = self.config["scenario"], self.vehicle
        lane_id, x0 = int(self.config["ego"]["lane"]), float(ego.position[0])
        cutter = ScriptedVehicle(self.road, _lane_pos(int(sc["from_lane"]), x0 + float(sc["ahead"])), 0.0,
                                 ego.speed + float(sc["speed_delta"]), enable_lane_change=False)
        cutter.target_speed = cutter.speed
        self.add(cutter.script(Trigger(time=float(sc["at"])), lane_to=lane_id, lateral_tau=0.3,
                               brake=float(sc["brake"]), brake_to=float(sc["brake_to"])))
        self.keep_clear += [(lane_id, x0 - 10.0, x0 + 120.0),
                            (int(sc["from_lane"]), x0 - 30.0, x0 + 150.0)]


class HardBrakeEnv(CorevlaEnv):
    """Long tail: a stop wave on a wet road — the traffic ahead in every lane brakes hard to a stop.

    The ego (brakes at most 3.5-4.5 m/s² on the wet road) follows a lead that is a little
    slower than itself; the leads of every lane brake at 8-9.5 m/s² to a stop at about the
    same time, wait, then drive on. Cars beside the ego keep a free swerve from being the
    obvious answer.
    """

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(duration=35.0, route_length=350.0)
        config["ego"] = dict(config["ego"], max_brake=-4.0)
        config["scenario"] = {"lead_gap": 40.0, "lead_speed": -3.0, "at": 3.0, "brake": 9.0, "pause": 2.0,
                              "box_left": 0.0, "box_right": 0.0, "side_gap": [40.0, 40.0], "side_delay": [0.2, 0.2]}
        return config

    PARAMETERS = (
        Param("ego.lane", Dist.INTEGER, 0, 3, units="lane", doc="the ego's lane"),
        Param("ego.speed", Dist.UNIFORM, 24.0, 28.0, units="m/s", doc="the ego's initial speed"),
        Param("ego.max_brake", Dist.UNIFORM, -4.5, -3.5, units="m/s²", doc="the ego's braking limit"),
        Param("traffic.count", Dist.INTEGER, 4, 8, units="vehicles", doc="IDM vehicles behind the ego"),
        Param("scenario.lead_gap", Dist.UNIFORM, 30.0, 50.0, units="m", doc="the lead, ahead of the ego"),
        Param("scenario.lead_speed", Dist.UNIFORM, -5.0, -1.0, units="m/s", doc="the leads' speed against the ego's"),
        Param("scenario.at", Dist.UNIFORM, 1.0, 4.0, units="s", doc="when the lead brakes"),
        Param("scenario.brake", Dist.UNIFORM, 8.0, 9.5, units="m/s²", doc="how hard the leads brake, to a stop"),
        Param("scenario.pause", Dist.UNIFORM, 1.0, 4.0, units="s", doc="how long they stand before driving on"),
        Param("scenario.box_left", Dist.UNIFORM, -8.0, 6.0, units="m", doc="the car beside the ego on the left, its offset"),
        Param("scenario.box_right", Dist.UNIFORM, -8.0, 6.0, units="m", doc="the car beside the ego on the right, its offset"),
        Param("scenario.side_gap.0", Dist.UNIFORM, 20.0, 50.0, units="m", doc="the left lane's lead, ahead of the ego"),
        Param("scenario.side_gap.1", Dist.UNIFORM, 20.0, 50.0, units="m", doc="the right lane's lead, ahead of the ego"),
        Param("scenario.side_delay.0", Dist.UNIFORM, 0.0, 0.8, units="s", doc="the left lead brakes this much later"),
        Param("scenario.side_delay.1", Dist.UNIFORM, 0.0, 0.8, units="s", doc="the right lead brakes this much later"),
    )

    @classmethod
    def scenario_from(cls, v):
        return {
            "ego": {"lane": v["ego.lane"], "speed": v["ego.speed"], "max_brake": v["ego.max_brake"]},
            "traffic": {"count": v["traffic.count"], "window": [-80.0, 0.0]},
            "scenario": {"lead_gap": v["scenario.lead_gap"], "lead_speed": v["scenario.lead_speed"],
                         "at": v["scenario.at"], "brake": v["scenario.brake"], "pause": v["scenario.pause"],
                         "box_left": v["scenario.box_left"], "box_right": v["scenario.box_right"],
                         "side_gap": [v["scenario.side_gap.0"], v["scenario.side_gap.1"]],
                         "side_delay": [v["scenario.side_delay.0"], v["scenario.side_delay.1"]]},
        }

    def _create_hazards(self) -> None:
        sc, ego = self.config["scenario"], self.vehicle
        lane_id, x0 = int(self.config["ego"]["lane"]), float(ego.position[0])
        speed = ego.speed + float(sc["lead_speed"])
        sides = [lane_id - 1, lane_id + 1]
        leads = [(lane_id, float(sc["lead_gap"]), 0.0)]
        leads += [(side, float(sc["side_gap"][i]), float(sc["side_delay"][i])) for i, side in enumerate(sides)]
        for lane, gap, delay in leads:
            if not 0 <= lane < self.config["lanes_count"]:
                continue
            lead = ScriptedVehicle(self.road, _lane_pos(lane, x0 + gap), 0.0, speed, enable_lane_change=False)
            lead.target_speed = speed
            self.add(lead.script(Trigger(time=float(sc["at"]) + delay), brake=float(sc["brake"]), brake_to=0.0,
                                 resume_after=float(sc["pause"]), resume_speed=speed))
            self.keep_clear.append((lane, x0 - 10.0, x0 + 250.0))
        # Boxed in: a car beside the ego in each adjacent lane.
        for side, dx in zip(sides, (float(sc["box_left"]), float(sc["box_right"]))):
            if 0 <= side < self.config["lanes_count"]:
                v = TrafficVehicle(self.road, _lane_pos(side, x0 + dx), 0.0, ego.speed, enable_lane_change=False)
                v.target_speed = speed
                self.add(v)


class ConstructionZoneEnv(CorevlaEnv):
    """Long tail: the ego's lane is closed by cones ahead, with dense traffic in the open lanes."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(duration=45.0)
        config["scenario"] = {"closed_lane": 2, "close_ahead": 240.0, "zone_length": 80.0}
        return config

    PARAMETERS = (
        Param("scenario.closed_lane", Dist.CHOICE, values=(0, 2), units="lane", doc="the closed lane, the ego's too"),
        Param("scenario.close_ahead", Dist.UNIFORM, 170.0, 260.0, units="m", doc="the first cone, ahead of the ego"),
        Param("ego.speed", Dist.UNIFORM, 21.0, 25.0, units="m/s", doc="the ego's initial speed"),
        Param("traffic.count", Dist.INTEGER, 14, 21, units="vehicles", doc="IDM vehicles around the ego"),
        Param("scenario.zone_length", Dist.UNIFORM, 60.0, 120.0, units="m", doc="the length of the coned zone"),
    )

    @classmethod
    def scenario_from(cls, v):
        closed, ahead = v["scenario.closed_lane"], v["scenario.close_ahead"]
        return {
            "ego": {"lane": closed, "speed": v["ego.speed"]},
            "traffic": {"count": v["traffic.count"], "speed": [16.0, 23.0], "min_gap": 20.0,
                        "window": [-80.0, 420.0]},
            "route_length": ahead + 140.0,
            "scenario": {"closed_lane": closed, "close_ahead": ahead, "zone_length": v["scenario.zone_length"]},
        }

    def _create_hazards(self) -> None:
        sc = self.config["scenario"]
        lane_id, x0 = int(sc["closed_lane"]), float(self.vehicle.position[0])
        start = x0 + float(sc["close_ahead"])
        for i, x in enumerate(np.arange(start, start + float(sc["zone_length"]) + 1e-6, 8.0)):
            cone = Obstacle(self.road, _lane_pos(lane_id, float(x)))
            cone.LENGTH = cone.WIDTH = 1.0 if i else 2.0
            self.add(cone)
        self.keep_clear.append((lane_id, x0 - 80.0, start + float(sc["zone_length"]) + 40.0))


class MergeAggressiveEnv(_MergeRoadEnv):
    """Long tail: a car on the on-ramp merges into the ego's lane without yielding."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config["scenario"] = dict(config["scenario"], offset=0.0, merger_speed=22.0, merge_at=20.0)
        return config

    PARAMETERS = (
        Param("ego.speed", Dist.UNIFORM, 23.0, 27.0, units="m/s", doc="the ego's initial speed (right lane)"),
        Param("traffic.count", Dist.INTEGER, 6, 11, units="vehicles", doc="IDM vehicles on the highway"),
        Param("scenario.merge_start", Dist.UNIFORM, 240.0, 320.0, units="m", doc="where the ramp meets the highway"),
        Param("scenario.offset", Dist.UNIFORM, -1.2, 0.6, units="s", doc="the merger reaches the merge point this much after the ego"),
        Param("scenario.merger_speed", Dist.UNIFORM, 20.0, 26.0, units="m/s", doc="the merger's speed"),
        Param("scenario.merge_at", Dist.UNIFORM, 0.0, 30.0, units="m", doc="where along the merge it forces in"),
    )

    @classmethod
    def scenario_from(cls, v):
        return {
            "ego": {"lane": 2, "speed": v["ego.speed"]},
            "traffic": {"count": v["traffic.count"]},
            "scenario": {"merge_start": v["scenario.merge_start"], "offset": v["scenario.offset"],
                         "merger_speed": v["scenario.merger_speed"], "merge_at": v["scenario.merge_at"]},
        }

    def _create_hazards(self) -> None:
        sc, ego = self.config["scenario"], self.vehicle
        n_lanes, x0 = self.config["lanes_count"], float(ego.position[0])
        x_b = float(sc["merge_start"])
        merge_x = x_b + float(sc["merge_at"])
        # Time for the ego to reach the merge point; the merger arrives `offset` s later.
        t_ego = (merge_x - x0) / max(ego.speed, 1.0) + float(sc["offset"])
        speed = float(sc["merger_speed"])
        ramp_x = max(5.0, merge_x - speed * t_ego)
        merger = self.ramp_vehicle(ramp_x, speed, cls=ScriptedVehicle)
        merger.enable_lane_change = False
        self.add(merger.script(Trigger(at_x=merge_x), lane_to=n_lanes - 1, lateral_tau=0.35,
                               ignore_others=True))
        self.keep_clear += [(n_lanes - 1, x0 - 10.0, merge_x + 150.0)]


class SuddenObstacleEnv(CorevlaEnv):
    """Long tail: an object steps into the ego's lane from behind a van parked on the shoulder."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(duration=30.0)
        config["scenario"] = {"van_ahead": 230.0, "trigger": 40.0, "walk_speed": 2.0, "stop_offset": 0.0}
        return config

    PARAMETERS = (
        Param("scenario.van_ahead", Dist.UNIFORM, 180.0, 280.0, units="m", doc="the parked van, ahead of the ego"),
        Param("ego.speed", Dist.UNIFORM, 22.0, 27.0, units="m/s", doc="the ego's initial speed (right lane)"),
        Param("traffic.count", Dist.INTEGER, 6, 11, units="vehicles", doc="IDM vehicles around the ego"),
        Param("scenario.trigger", Dist.UNIFORM, 20.0, 40.0, units="m", doc="the ego this close: the obstacle steps out"),
        Param("scenario.walk_speed", Dist.UNIFORM, 2.0, 3.5, units="m/s", doc="how fast it steps out"),
        Param("scenario.stop_offset", Dist.UNIFORM, -0.8, 0.8, units="m", doc="where it stops, across the lane's centre"),
    )

    @classmethod
    def scenario_from(cls, v):
        van = v["scenario.van_ahead"]
        return {
            "ego": {"lane": 2, "speed": v["ego.speed"]},
            "traffic": {"count": v["traffic.count"]},
            "route_length": van + 120.0,
            "scenario": {"van_ahead": van, "trigger": v["scenario.trigger"], "walk_speed": v["scenario.walk_speed"],
                         "stop_offset": v["scenario.stop_offset"]},
        }

    def _create_hazards(self) -> None:
        sc, ego = self.config["scenario"], self.vehicle
        lane_id = self.config["lanes_count"] - 1
        x0 = float(ego.position[0])
        x_van = x0 + float(sc["van_ahead"])
        y_shoulder = lane_id * LANE_WIDTH + LANE_WIDTH * 1.05
        van = Obstacle(self.road, [x_van, y_shoulder])
        van.LENGTH, van.WIDTH = 6.0, 2.2
        van.diagonal = float(np.hypot(van.LENGTH, van.WIDTH))
        self.add(van)
        self.add(WalkingObstacle(self.road, [x_van + 4.0, y_shoulder], trigger=Trigger(ego_within=float(sc["trigger"])),
                                 ego=ego, walk_speed=float(sc["walk_speed"]),
                                 stop_y=lane_id * LANE_WIDTH + float(sc["stop_offset"])))
        self.keep_clear.append((lane_id, x0 - 10.0, x_van + 40.0))


class JamTailEnv(CorevlaEnv):
    """Long tail: the tail of a stopped queue, hidden by a lead that changes lanes late.

    The queue moves off ``release`` seconds after the ego has come within 30 m of it (stop
    and go), so a driver who stops in time waits a few seconds, never long enough for the
    deadlock detector.
    """

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(duration=45.0)
        config["scenario"] = {"queue_ahead": 240.0, "lead_gap": 22.0, "reveal": 45.0, "release": 3.0,
                              "stagger": 60.0}
        return config

    PARAMETERS = (
        Param("scenario.queue_ahead", Dist.UNIFORM, 130.0, 210.0, units="m", doc="the jam's tail, ahead of the ego"),
        Param("ego.speed", Dist.UNIFORM, 24.0, 28.0, units="m/s", doc="the ego's initial speed (middle lane)"),
        Param("traffic.count", Dist.INTEGER, 3, 7, units="vehicles", doc="IDM vehicles around the ego"),
        Param("scenario.lead_gap", Dist.UNIFORM, 16.0, 28.0, units="m", doc="the lead that hides the jam"),
        Param("scenario.reveal", Dist.UNIFORM, 20.0, 45.0, units="m", doc="how far before the tail the lead swerves"),
        Param("scenario.release", Dist.UNIFORM, 1.5, 3.5, units="s", doc="how long the jam stands once the ego is close"),
        Param("scenario.stagger", Dist.UNIFORM, 50.0, 80.0, units="m", doc="the other lanes' queues start this much further on"),
    )

    @classmethod
    def scenario_from(cls, v):
        queue = v["scenario.queue_ahead"]
        return {
            "ego": {"lane": 1, "speed": v["ego.speed"]},
            "traffic": {"count": v["traffic.count"], "window": [-60.0, 120.0]},
            "route_length": queue + 150.0,
            "scenario": {"queue_ahead": queue, "lead_gap": v["scenario.lead_gap"], "reveal": v["scenario.reveal"],
                         "release": v["scenario.release"], "stagger": v["scenario.stagger"]},
        }

    def _create_hazards(self) -> None:
        sc, ego = self.config["scenario"], self.vehicle
        lane_id, x0 = int(self.config["ego"]["lane"]), float(ego.position[0])
        tail = x0 + float(sc["queue_ahead"])
        for lane in range(self.config["lanes_count"]):
            start = tail + (0.0 if lane == lane_id else float(sc["stagger"]))
            for k in range(4):
                v = ScriptedVehicle(self.road, _lane_pos(lane, start + 9.0 * k), 0.0, 0.0, enable_lane_change=False)
                v.target_speed = 0.0
                self.add(v.script(Trigger(time=0.0), ego=ego, brake=6.0, brake_to=0.0,
                                  resume_after=float(sc["release"]) + 0.7 * (3 - k), resume_speed=20.0,
                                  release=Trigger(ego_within=30.0 + 9.0 * k + (start - tail))))
        lead = ScriptedVehicle(self.road, _lane_pos(lane_id, x0 + float(sc["lead_gap"])), 0.0, ego.speed,
                               enable_lane_change=False)
        lead.target_speed = ego.speed
        swerve = lane_id - 1 if lane_id > 0 else lane_id + 1
        self.add(lead.script(Trigger(at_x=tail - float(sc["reveal"])), lane_to=swerve, lateral_tau=0.4,
                             blind_until_fired=True))
        self.keep_clear += [(lane, x0 - 10.0, tail + 120.0) for lane in range(self.config["lanes_count"])]

"""The base scenario env: a straight highway, a bounded ego, seeded traffic, line-of-sight obs.

Every family subclasses :class:`CorevlaEnv` and overrides only what it changes (highway-env
style): ``_create_road()`` for the road, ``_create_hazards()`` for the scripted situation, and
``PARAMETERS`` with ``scenario_from()`` for the per-seed parameters (speeds, gaps, timings),
declared distributions whose drawn values end up in the config so a replay key holds every
number that made the episode.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import action_factory
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.objects import Obstacle

from corevla.scenarios.observation import OcclusionKinematicsObservation
from corevla.scenarios.params import Param, draw
from corevla.scenarios.road import make_road
from corevla.scenarios.switches import observation_config
from corevla.scenarios.vehicles import BoundedEgoVehicle, TrafficVehicle

LANE_WIDTH = 4.0  # [m]
TARGET_SPEEDS = [0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0]  # [m/s]


class CorevlaEnv(AbstractEnv):
    """A straight multi-lane highway with an ego, IDM traffic and a family-specific hazard.

    Lane 0 is the leftmost lane (y = 0); lane ``lanes_count - 1`` the rightmost.
    """

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "observation": observation_config(),  # scenarios.observation in the config
                "action": {"type": "DiscreteMetaAction", "target_speeds": TARGET_SPEEDS},
                "simulation_frequency": 10,  # [Hz]
                "policy_frequency": 2,  # [Hz]
                "duration": 30.0,  # [s]
                "lanes_count": 3,
                "road_length": 3000.0,  # [m]
                "route_length": 450.0,  # [m] of progress along x that completes the route
                "offroad_terminal": True,
                "ego": {"lane": 1, "x": 50.0, "speed": 25.0, "max_brake": -8.0, "max_accel": 3.0},
                "traffic": {
                    "count": 10,
                    "speed": [20.0, 26.0],  # [m/s] uniform range
                    "window": [-60.0, 350.0],  # [m] spawn range relative to the ego
                    "min_gap": 25.0,  # [m] between spawned vehicles in one lane
                },
                "scenario": {},
            }
        )
        return config

    #: The parameters drawn per seed, in draw order (:mod:`corevla.scenarios.params`).
    PARAMETERS: tuple[Param, ...] = ()

    @classmethod
    def scenario_from(cls, values: dict) -> dict:
        """The per-seed overrides of the config (``ego``, ``traffic``, ``scenario``, ...) made of
        the drawn ``values`` (parameter name → value)."""
        return {}

    @classmethod
    def sample_scenario(cls, rng: np.random.Generator) -> dict:
        """Per-seed overrides of the config: the declared parameters drawn from ``rng``. A family
        of a user's may override this and draw in code instead (its parameters are then not
        declared: ``corevla scenarios show`` says so)."""
        return cls.scenario_from(draw(cls.PARAMETERS, rng))

    # -- spaces -----------------------------------------------------------------------------
    def define_spaces(self) -> None:
        self.observation_type = OcclusionKinematicsObservation(self, **self.config["observation"])
        self.action_type = action_factory(self, self.config["action"])
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    # -- scene ------------------------------------------------------------------------------
    def _reset(self) -> None:
        self._next_uid = 0
        self.keep_clear: list[tuple[int, float, float]] = []  # (lane, x_from, x_to) free of traffic
        self.frame_log: list[tuple[float, ...]] = []
        self.traffic_log: list[float] = []  # the traffic's mean speed around the ego, once per decision [m/s]
        self._create_road()
        self._create_ego()
        self._create_hazards()
        self._create_traffic()
        self.start_x = float(self.vehicle.position[0])
        self._log_frame()
        self._log_traffic()

    def _create_road(self) -> None:
        net = RoadNetwork.straight_road_network(
            self.config["lanes_count"], length=self.config["road_length"], speed_limit=30.0
        )
        self.road = make_road(net, self.np_random)

    def lane(self, lane_id: int):
        """The straight lane ``lane_id`` of the main road."""
        return self.road.network.get_lane(("0", "1", lane_id))

    def add(self, obj):
        """Give a road object a stable uid and put it on the road; returns it."""
        obj.uid = self._next_uid
        self._next_uid += 1
        if isinstance(obj, Obstacle):
            self.road.objects.append(obj)
        else:
            self.road.vehicles.append(obj)
        return obj

    def _create_ego(self) -> None:
        cfg = self.config["ego"]
        lane = self.lane(int(cfg["lane"]))
        ego = BoundedEgoVehicle(
            self.road, lane.position(float(cfg["x"]), 0.0), lane.heading_at(float(cfg["x"])),
            float(cfg["speed"]), target_speeds=self.config["action"]["target_speeds"],
        )
        ego.max_brake, ego.max_accel = float(cfg["max_brake"]), float(cfg["max_accel"])
        self.add(ego)
        self.controlled_vehicles = [ego]

    def _create_hazards(self) -> None:
        """Add the family's scripted vehicles and obstacles (none on the base road)."""

    def _traffic_lanes(self) -> list[int]:
        return list(range(self.config["lanes_count"]))

    def _create_traffic(self) -> None:
        """Seeded IDM traffic around the ego, never inside a ``keep_clear`` zone."""
        cfg = self.config["traffic"]
        ego_x = float(self.vehicle.position[0])
        lanes = self._traffic_lanes()
        for _ in range(int(cfg["count"])):
            for _attempt in range(30):
                lane_id = int(lanes[self.np_random.integers(len(lanes))])
                x = ego_x + float(self.np_random.uniform(*cfg["window"]))
                if self._free(lane_id, x, float(cfg["min_gap"])):
                    break
            else:
                continue
            lane = self.lane(lane_id)
            v = TrafficVehicle(self.road, lane.position(x, 0.0), lane.heading_at(x),
                           float(self.np_random.uniform(*cfg["speed"])))
            v.target_speed = v.speed
            v.randomize_behavior()
            self.add(v)

    def _free(self, lane_id: int, x: float, gap: float) -> bool:
        for zone_lane, x0, x1 in self.keep_clear:
            if zone_lane == lane_id and x0 - gap / 2 <= x <= x1 + gap / 2:
                return False
        for v in self.road.vehicles + self.road.objects:
            if v.lane_index is not None and v.lane_index[2] == lane_id and abs(v.position[0] - x) < gap:
                return False
        return True

    # -- dynamics ---------------------------------------------------------------------------
    def _simulate(self, action=None) -> None:
        """Step the road at the simulation frequency, logging the ego at every frame."""
        frames = int(self.config["simulation_frequency"] // self.config["policy_frequency"])
        dt = 1.0 / self.config["simulation_frequency"]
        for frame in range(frames):
            if action is not None and frame == 0:
                self.action_type.act(action)
            self.road.act()
            self.road.step(dt)
            self.steps += 1
            self._log_frame()
        self._log_traffic()

    def _log_frame(self) -> None:
        ego = self.vehicle
        acc = float(ego.action["acceleration"]) if getattr(ego, "action", None) else 0.0
        self.frame_log.append((self.steps / self.config["simulation_frequency"],
                               float(ego.position[0]), float(ego.position[1]), float(ego.speed),
                               float(ego.heading), acc))

    TRAFFIC_RANGE = 100.0  # [m] vehicles this close (along the road) are the traffic around the ego

    def _log_traffic(self) -> None:
        """The mean speed of the other vehicles within ``TRAFFIC_RANGE`` of the ego (the speed
        limit of the ego's lane when there are none): what the efficiency metric compares with."""
        ego = self.vehicle
        x = ego.position[0]
        speeds = [v.speed for v in self.road.vehicles if v is not ego and abs(v.position[0] - x) < self.TRAFFIC_RANGE]
        if speeds:
            self.traffic_log.append(float(sum(speeds) / len(speeds)))
        else:
            limit = getattr(self.road.network.get_lane(ego.lane_index), "speed_limit", None) if ego.lane_index else None
            self.traffic_log.append(float(limit) if limit else float(ego.speed))

    # -- episode end ------------------------------------------------------------------------
    @property
    def progress(self) -> float:
        """Distance travelled along the route [m]."""
        return float(self.vehicle.position[0] - self.start_x)

    @property
    def route_completed(self) -> bool:
        return self.progress >= float(self.config["route_length"])

    def _is_terminated(self) -> bool:
        ego = self.vehicle
        offroad = self.config["offroad_terminal"] and not ego.on_road
        return bool(ego.crashed or offroad or self.route_completed)

    def _is_truncated(self) -> bool:
        return self.time >= float(self.config["duration"])

    def _rewards(self, action) -> dict[str, float]:
        ego = self.vehicle
        return {
            "collision": float(ego.crashed),
            "speed": float(utils.lmap(ego.speed * np.cos(ego.heading), [0.0, 30.0], [0.0, 1.0])),
            "on_road": float(ego.on_road),
        }

    def _reward(self, action) -> float:
        r = self._rewards(action)
        return (r["speed"] - r["collision"]) * r["on_road"]

    def _info(self, obs, action=None) -> dict:
        ego = self.vehicle
        return {"speed": float(ego.speed), "crashed": bool(ego.crashed),
                "on_road": bool(ego.on_road), "progress": self.progress,
                "route_completed": self.route_completed}

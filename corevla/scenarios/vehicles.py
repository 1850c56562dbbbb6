"""Vehicle classes of the scenario suite: a physically bounded ego and scripted hazards.

highway-env's controlled vehicles track their target speed with no acceleration limit
(a target of 0 m/s from 25 m/s brakes at over 4 g), which makes every hazard trivially
survivable. :class:`BoundedEgoVehicle` clips the commanded acceleration to physical limits.
The hazard makers (a lead that swerves late, a lead that brakes hard, a car that cuts in,
an object that walks into the lane) are IDM vehicles with a small script layered on top.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env import utils
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle
from highway_env.vehicle.kinematics import Vehicle

#: Emergency braking limit of the ego [m/s²] (negative) and its acceleration limit [m/s²].
EGO_MAX_BRAKE = -8.0
EGO_MAX_ACCEL = 3.0


def clip(x, lo, hi) -> np.float64:
    """``np.clip`` of one number, without numpy's per-call dispatch: the same decisions in the
    same order (NaN passes; ``x if x > lo else lo``, then ``y if y < hi else hi``) and the
    same result type."""
    if x != x:
        return np.float64(x)
    y = x if x > lo else lo
    return np.float64(y if y < hi else hi)


def fast_maths(vehicle) -> bool:
    """Whether ``vehicle`` drives on the fast road (:mod:`corevla.scenarios.road`)."""
    return getattr(vehicle.road, "fast_maths", False)


class FastSteering:
    """highway-env's lane-following steering with :func:`clip` for ``np.clip`` on the fast
    road (the stock method elsewhere). Every other operation is the stock one, in its order,
    so the angle is the same to the bit (the equivalence test checks it on every family)."""

    def steering_control(self, target_lane_index) -> float:
        if not fast_maths(self):
            return super().steering_control(target_lane_index)
        lane = self.road.network.get_lane(target_lane_index)
        s, r = lane.local_coordinates(self.position)
        future_heading = lane.heading_at(s + self.speed * self.TAU_PURSUIT)
        heading_command = np.arcsin(clip(-self.KP_LATERAL * r / utils.not_zero(self.speed), -1, 1))
        heading_ref = future_heading + clip(heading_command, -np.pi / 4, np.pi / 4)
        heading_rate = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        slip = np.arcsin(clip(self.LENGTH / 2 / utils.not_zero(self.speed) * heading_rate, -1, 1))
        angle = np.arctan(2 * np.tan(slip))
        return float(clip(angle, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))


class TrafficVehicle(FastSteering, IDMVehicle):
    """The suite's IDM + MOBIL traffic: highway-env's :class:`IDMVehicle`, with its per-frame
    decision (``act``) and IDM acceleration written with :func:`clip` on the fast road; the
    stock methods run on the stock road."""

    def act(self, action: dict | str | None = None) -> None:
        if not fast_maths(self):
            return super().act(action)
        if self.crashed:
            return
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        steering = clip(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE,
                        self.MAX_STEERING_ANGLE)
        front, rear = self.road.neighbour_vehicles(self, self.lane_index)
        acc = self.acceleration(ego_vehicle=self, front_vehicle=front, rear_vehicle=rear)
        if self.lane_index != self.target_lane_index:  # changing lanes: mind both lanes
            front, rear = self.road.neighbour_vehicles(self, self.target_lane_index)
            acc = min(acc, self.acceleration(ego_vehicle=self, front_vehicle=front, rear_vehicle=rear))
        Vehicle.act(self, {"steering": steering, "acceleration": clip(acc, -self.ACC_MAX, self.ACC_MAX)})

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        if not fast_maths(self):
            return super().acceleration(ego_vehicle, front_vehicle, rear_vehicle)
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        target = getattr(ego_vehicle, "target_speed", 0)
        if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
            target = clip(target, 0, ego_vehicle.lane.speed_limit)
        acc = self.COMFORT_ACC_MAX * (1 - np.power(max(ego_vehicle.speed, 0) / abs(utils.not_zero(target)),
                                                   self.DELTA))
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            acc -= self.COMFORT_ACC_MAX * np.power(self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(d), 2)
        return acc


class BoundedEgoVehicle(FastSteering, MDPVehicle):
    """The ego: a meta-action vehicle whose acceleration is clipped to physical limits.

    The limits (``max_brake``, ``max_accel`` in m/s²) are instance attributes so a scenario
    config can change them; it never drives backwards.
    """

    max_brake: float = EGO_MAX_BRAKE
    max_accel: float = EGO_MAX_ACCEL

    def clip_actions(self) -> None:
        super().clip_actions()
        if not self.crashed:
            acc = float(clip(self.action["acceleration"], self.max_brake, self.max_accel))
            if self.speed <= 0.0 and acc < 0.0:
                acc = 0.0
            self.action["acceleration"] = acc


class StalledVehicle(Vehicle):
    """A broken-down car: a plain vehicle at rest that never moves."""

    def act(self, action: dict | str | None = None) -> None:
        self.action = {"steering": 0.0, "acceleration": 0.0}

    def step(self, dt: float) -> None:
        self.speed = 0.0
        super().step(dt)


@dataclass(frozen=True)
class Trigger:
    """When a script fires: at a time [s], or when the ego comes within a distance [m].

    ``at_x`` fires when the scripted vehicle's own x passes a value [m] (used for "swerve when
    the stalled car is this close"). The first condition that holds fires the script once.
    """

    time: float | None = None
    ego_within: float | None = None
    at_x: float | None = None

    def fired(self, clock: float, vehicle: Vehicle, ego: Vehicle | None) -> bool:
        if self.time is not None and clock >= self.time:
            return True
        if self.at_x is not None and vehicle.position[0] >= self.at_x:
            return True
        if self.ego_within is not None and ego is not None:
            gap = vehicle.position[0] - ego.position[0]
            return 0.0 <= gap <= self.ego_within
        return False


class ScriptedVehicle(TrafficVehicle):
    """An IDM vehicle that performs one scripted manoeuvre when its trigger fires.

    Manoeuvres (any combination):

    - ``lane_to``: change to this lane id (MOBIL is turned off for the rest of the episode);
      ``lateral_tau`` [s] sets how abrupt the change is (highway-env's default is 0.6 s).
    - ``brake``: decelerate at this rate [m/s², positive] down to ``brake_to`` [m/s], ignoring IDM.
    - ``target_speed``: new cruise speed [m/s] after the trigger.
    - ``ignore_others``: never react to vehicles ahead, before or after the trigger (a driver
      that does not yield and does not slow for the end of its lane).
    - ``blind_until_fired``: hold speed, ignoring what is ahead, until the trigger fires (a
      lead that swerves late instead of braking early for the hazard it hides).
    - ``resume_after``: once braked down to ``brake_to`` (and, when given, once the
      ``release`` trigger fired), wait this long [s], then drive on at ``resume_speed`` [m/s]
      under IDM again (a queue that moves off).
    """

    def __init__(self, road, position, heading=0.0, speed=0.0, **kwargs) -> None:
        super().__init__(road, position, heading, speed, **kwargs)
        self.clock = 0.0
        self.trigger: Trigger = Trigger()
        self.lane_to: int | None = None
        self.lateral_tau: float | None = None
        self.brake: float | None = None
        self.brake_to: float = 0.0
        self.after_speed: float | None = None
        self.ignore_others = False
        self.blind_until_fired = False
        self.ego: Vehicle | None = None
        self.fired = False
        self.resume_after: float | None = None
        self.resume_speed: float = 0.0
        self.stopped_since: float | None = None
        self.release: Trigger | None = None

    def script(
        self,
        trigger: Trigger,
        *,
        ego: Vehicle | None = None,
        lane_to: int | None = None,
        lateral_tau: float | None = None,
        brake: float | None = None,
        brake_to: float = 0.0,
        target_speed: float | None = None,
        ignore_others: bool = False,
        resume_after: float | None = None,
        resume_speed: float = 0.0,
        release: Trigger | None = None,
        blind_until_fired: bool = False,
    ) -> ScriptedVehicle:
        """Arm the manoeuvre; returns self so construction reads as one expression."""
        self.trigger, self.ego = trigger, ego
        self.lane_to, self.lateral_tau = lane_to, lateral_tau
        self.brake, self.brake_to = brake, brake_to
        self.after_speed, self.ignore_others = target_speed, ignore_others
        self.resume_after, self.resume_speed, self.release = resume_after, resume_speed, release
        self.blind_until_fired = blind_until_fired
        return self

    def _fire(self) -> None:
        self.fired = True
        self.fired_speed = float(self.speed)  # [m/s] at the moment the script fired
        if self.lane_to is not None:
            _from, _to, _ = self.target_lane_index
            self.target_lane_index = (_from, _to, self.lane_to)
            self.enable_lane_change = False
        if self.lateral_tau is not None:
            self.KP_LATERAL = 1.0 / self.lateral_tau
        if self.after_speed is not None:
            self.target_speed = self.after_speed

    def act(self, action: dict | str | None = None) -> None:
        if not self.fired and self.trigger.fired(self.clock, self, self.ego):
            self._fire()
        if self.crashed:
            return
        if self.ignore_others or (self.blind_until_fired and not self.fired):
            self.follow_road()
            steering = float(
                clip(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE,
                        self.MAX_STEERING_ANGLE)
            )
            acc = self.COMFORT_ACC_MAX * (1.0 - (max(self.speed, 0.0) / max(self.target_speed, 0.1)) ** 4)
            Vehicle.act(self, {"steering": steering, "acceleration": acc})
        else:
            super().act(action)
        if self.fired and self.brake is not None:
            if self.speed > self.brake_to + 1e-6:
                self.action["acceleration"] = -self.brake
            else:
                self.action["acceleration"] = 0.0
                self.target_speed = self.brake_to
                released = self.release is None or self.release.fired(self.clock, self, self.ego)
                if self.stopped_since is None and released:
                    self.stopped_since = self.clock
                if (self.resume_after is not None and self.stopped_since is not None
                        and self.clock - self.stopped_since >= self.resume_after):
                    self.brake = None
                    self.target_speed = self.resume_speed

    def step(self, dt: float) -> None:
        self.clock += dt
        super().step(dt)
        if self.fired and self.brake is not None and self.speed < self.brake_to:
            self.speed = self.brake_to


class WalkingObstacle(Vehicle):
    """A small object that walks laterally from the roadside into the road and stops.

    It stands still at the roadside until its trigger fires, then moves in −y (towards the
    lower lane ids, i.e. from the right shoulder into the road) at ``walk_speed`` [m/s] until
    its y reaches ``stop_y`` [m], where it stays (fallen load, animal, pedestrian frozen in
    the lane).
    """

    LENGTH = 1.0
    WIDTH = 1.0

    def __init__(self, road, position, *, trigger: Trigger, ego: Vehicle, walk_speed: float,
                 stop_y: float) -> None:
        super().__init__(road, position, heading=0.0, speed=0.0)
        self.trigger, self.ego = trigger, ego
        self.walk_speed, self.stop_y = walk_speed, stop_y
        self.clock = 0.0
        self.walking = False

    def act(self, action: dict | str | None = None) -> None:
        self.action = {"steering": 0.0, "acceleration": 0.0}

    def step(self, dt: float) -> None:
        self.clock += dt
        if not self.walking and self.trigger.fired(self.clock, self, self.ego):
            self.walking = True
        if self.walking and not self.crashed and self.position[1] > self.stop_y:
            self.position = self.position + np.array([0.0, -min(self.walk_speed * dt,
                                                                self.position[1] - self.stop_y)])
        self.speed = 0.0
        self.on_state_update()

    @property
    def velocity(self) -> np.ndarray:
        moving = self.walking and self.position[1] > self.stop_y
        return np.array([0.0, -self.walk_speed if moving else 0.0])

"""Failure detectors on constructed situations in real highway-env envs.

Each case starts from a real env (an empty four-lane road from the highway-dense family, or a
family instance), places road objects through highway-env's own classes, steps the simulator
and calls the detector functions built from the default :class:`DetectorsSection`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Obstacle

from corevla.episode.detectors import (
    StepContext,
    build_detectors,
    collision_detector,
    deadlock_detector,
    near_miss_detector,
    objects_ahead,
    offroad_detector,
    uncertainty_detector,
    worst,
)
from corevla.episode.rollout import run_episode
from corevla.config import DeadlockDetector, DetectorsSection, load_config
from corevla.policy.builtin import IDLE, LANE_LEFT, Decision, make_policy
from corevla.schemas import Detection, FailureReason
from corevla.scenarios.vehicles import StalledVehicle

CFG = DetectorsSection()


def ahead_of_ego(env, dx: float, lane_offset: int = 0):
    """A position ``dx`` m ahead of the ego's centre, ``lane_offset`` lanes to the side."""
    ego = env.vehicle
    lane_id = ego.lane_index[2] + lane_offset
    return env.lane(lane_id).position(float(ego.position[0]) + dx, 0.0)


def add_vehicle(env, dx: float, speed: float, lane_offset: int = 0) -> IDMVehicle:
    v = IDMVehicle(env.road, ahead_of_ego(env, dx, lane_offset), 0.0, speed)
    v.target_speed = speed
    return env.add(v)


class Stepper:
    """Steps an env like the rollout does and runs detectors on every step."""

    def __init__(self, env) -> None:
        self.env, self.memory, self.step_no = env, {}, 0

    def step(self, action: int = IDLE, decision: Decision | None = None) -> StepContext:
        self.memory["prev_ego_speed"] = float(self.env.vehicle.speed)
        self.env.step(action)
        self.step_no += 1
        return StepContext(self.env, self.step_no, float(self.env.time), decision or Decision(action), self.memory)


# -- collision -------------------------------------------------------------------------------
def test_collision_with_a_vehicle_fires(clear_env):
    env = clear_env(ego={"speed": 25.0, "lane": 1})
    other = add_vehicle(env, dx=3.0, speed=10.0)  # overlapping the ego's box
    detect = collision_detector(CFG.collision)
    ctx = Stepper(env).step()
    assert env.vehicle.crashed and other.crashed
    d = detect(ctx)
    assert d is not None and d.reason is FailureReason.COLLISION
    assert d.detail["with"] == "vehicle" and d.detail["other_uid"] == other.uid
    assert d.step == 1 and d.time == pytest.approx(env.time)
    assert d.score > 10.0  # closing speed from 25 m/s onto a much slower car
    assert d.severity == pytest.approx(min(1.0, 0.5 + d.score / 30.0))
    assert d.reason.terminal


def test_collision_with_an_obstacle_names_the_obstacle(clear_env):
    env = clear_env(ego={"speed": 20.0, "lane": 2})
    cone = env.add(Obstacle(env.road, ahead_of_ego(env, 3.0)))
    d = collision_detector(CFG.collision)(Stepper(env).step())
    assert d is not None and d.detail == {"with": "obstacle", "other_uid": cone.uid}
    assert d.severity == pytest.approx(min(1.0, 0.5 + 20.0 / 30.0))


def test_collision_silent_on_a_safe_road(clear_env):
    env = clear_env(ego={"speed": 25.0, "lane": 1})
    add_vehicle(env, dx=60.0, speed=25.0)
    add_vehicle(env, dx=0.0, speed=25.0, lane_offset=1)  # alongside, in the next lane
    detect = collision_detector(CFG.collision)
    stepper = Stepper(env)
    for _ in range(6):
        assert detect(stepper.step()) is None
    assert not env.vehicle.crashed


# -- off-road --------------------------------------------------------------------------------
def test_offroad_fires_when_the_ego_leaves_every_lane(clear_env):
    env = clear_env(ego={"speed": 20.0, "lane": 0})
    ego = env.vehicle
    ego.position = np.array([ego.position[0], -15.0])  # well left of lane 0 (y = 0 +- 2 m)
    ctx = Stepper(env).step()
    assert not ego.on_road
    d = offroad_detector(CFG.offroad)(ctx)
    assert d is not None and d.reason is FailureReason.OFFROAD and d.reason.terminal
    assert d.severity == 0.8 and d.detail["y"] == pytest.approx(float(ego.position[1])) and d.detail["y"] < -4


def test_offroad_silent_on_the_road(clear_env):
    env = clear_env(ego={"speed": 20.0, "lane": 0})
    detect = offroad_detector(CFG.offroad)
    stepper = Stepper(env)
    for action in (IDLE, LANE_LEFT, IDLE, IDLE):  # a lane change left from lane 0 is refused
        assert detect(stepper.step(action)) is None
    assert env.vehicle.on_road


# -- deadlock --------------------------------------------------------------------------------
def _stopped_ego_env(clear_env):
    env = clear_env(ego={"speed": 0.0, "lane": 1})
    ego = env.vehicle
    ego.speed, ego.target_speed, ego.speed_index = 0.0, 0.0, 0
    return env


def _run_deadlock(env, seconds: float, cfg=CFG.deadlock):
    detect, stepper = deadlock_detector(cfg), Stepper(env)
    fired = []
    while env.time < seconds - 1e-9:
        d = detect(stepper.step())
        if d is not None:
            fired.append(d)
    return fired, stepper


def test_deadlock_fires_behind_a_stationary_object(clear_env):
    env = _stopped_ego_env(clear_env)
    stalled = env.add(StalledVehicle(env.road, ahead_of_ego(env, 10.0), 0.0, 0.0))
    duration = CFG.deadlock.duration
    fired, _ = _run_deadlock(env, duration + 1.0)
    assert env.vehicle.speed < CFG.deadlock.speed
    assert fired, "no deadlock after standing behind a stalled car"
    d = fired[0]
    assert d.reason is FailureReason.DEADLOCK and d.reason.terminal and d.severity == 0.6
    assert d.detail["blocked"] is True and d.detail["blocker_uid"] == stalled.uid
    # It fires once the stop has lasted `duration`, not before.
    assert d.detail["stopped_s"] >= duration
    assert d.time <= duration + 0.5 + 1e-9


def test_deadlock_silent_behind_a_moving_vehicle(clear_env):
    env = _stopped_ego_env(clear_env)
    creeper = add_vehicle(env, dx=10.0, speed=2.0)  # slow, but moving: the ego could follow
    fired, stepper = _run_deadlock(env, CFG.deadlock.duration + 1.0)
    assert fired == []
    assert creeper.speed > CFG.deadlock.speed
    # It was a blocker in the ego's path the whole time, just not a stationary one.
    ahead = [a for a in objects_ahead(env) if a.gap <= CFG.deadlock.lookahead]
    assert ahead and ahead[0].obj is creeper
    assert stepper.memory["stopped_since"] == pytest.approx(0.5)


def test_deadlock_fires_on_open_road_after_open_road_duration(clear_env):
    cfg = DeadlockDetector(duration=2.0, open_road_duration=4.0)
    env = _stopped_ego_env(clear_env)
    add_vehicle(env, dx=10.0, speed=2.0)
    fired, _ = _run_deadlock(env, 3.0, cfg)
    assert fired == []  # past `duration`, but the blocker moves
    env2 = _stopped_ego_env(clear_env)
    add_vehicle(env2, dx=10.0, speed=2.0)
    fired, _ = _run_deadlock(env2, 5.0, cfg)
    assert fired and fired[0].detail["blocked"] is False
    assert fired[0].detail["stopped_s"] >= cfg.open_road_duration


def test_deadlock_silent_while_driving_and_resets_on_moving_off(clear_env):
    env = clear_env(ego={"speed": 20.0, "lane": 1})
    env.add(StalledVehicle(env.road, ahead_of_ego(env, 300.0), 0.0, 0.0))
    fired, stepper = _run_deadlock(env, CFG.deadlock.duration + 1.0)
    assert fired == [] and "stopped_since" not in stepper.memory


# -- near miss -------------------------------------------------------------------------------
def test_near_miss_fires_on_low_time_to_collision(clear_env):
    env = clear_env(ego={"speed": 25.0, "lane": 1})
    stalled = env.add(StalledVehicle(env.road, ahead_of_ego(env, 5.0 + 21.0), 0.0, 0.0))
    detect = near_miss_detector(CFG.near_miss)
    ctx = Stepper(env).step()  # 0.5 s at ~25 m/s: about 8 m of bumper gap left
    a = objects_ahead(env)[0]
    assert a.obj is stalled and 0 < a.gap < 15 and a.ttc < CFG.near_miss.ttc
    d = detect(ctx)
    assert d is not None and d.reason is FailureReason.NEAR_MISS and not d.reason.terminal
    assert d.detail["other_uid"] == stalled.uid
    assert d.detail["ttc"] == pytest.approx(a.ttc)
    assert d.severity == pytest.approx(max(0.1, 1.0 - a.ttc / CFG.near_miss.ttc))
    # At most once per episode.
    assert detect(StepContext(env, 2, float(env.time), Decision(IDLE), ctx.memory)) is None


def test_near_miss_fires_on_a_short_gap_at_equal_speed(clear_env):
    env = clear_env(ego={"speed": 20.0, "lane": 1})
    # 5 m long cars, centres 6.5 m apart: 1.5 m of bumper gap, no closing speed.
    ego = env.vehicle
    lead = env.add(IDMVehicle(env.road, ahead_of_ego(env, 6.5), 0.0, float(ego.speed)))
    lead.target_speed = float(ego.speed)
    ctx = StepContext(env, 0, float(env.time), Decision(IDLE), {})
    a = objects_ahead(env)[0]
    assert a.gap == pytest.approx(1.5) and math.isinf(a.ttc)
    d = near_miss_detector(CFG.near_miss)(ctx)
    assert d is not None and d.detail["gap"] == pytest.approx(1.5)
    assert d.severity == pytest.approx(1.0 - 1.5 / CFG.near_miss.gap)


def test_near_miss_silent_when_following_at_a_safe_distance(clear_env):
    env = clear_env(ego={"speed": 25.0, "lane": 1})
    add_vehicle(env, dx=50.0, speed=25.0)
    add_vehicle(env, dx=8.0, speed=10.0, lane_offset=1)  # slow, close, but in the next lane
    detect, stepper = near_miss_detector(CFG.near_miss), Stepper(env)
    for _ in range(4):
        assert detect(stepper.step()) is None


def test_constant_policy_into_a_stalled_car_near_miss_then_collision(clear_env):
    env = clear_env(ego={"speed": 25.0, "lane": 2})
    stalled = env.add(StalledVehicle(env.road, ahead_of_ego(env, 70.0), 0.0, 0.0))
    dets = build_detectors(CFG)
    policy, stepper = make_policy("constant"), Stepper(env)
    found: list[Detection] = []
    for _ in range(20):
        decision = policy.act(None, env)
        ctx = stepper.step(decision.action, decision)
        found += [d for _, detect in dets if (d := detect(ctx)) is not None]
        if any(d.reason.terminal for d in found):
            break
    reasons = [d.reason for d in found]
    assert reasons == [FailureReason.NEAR_MISS, FailureReason.COLLISION]
    near, hit = found
    assert near.step < hit.step
    assert near.detail["other_uid"] == hit.detail["other_uid"] == stalled.uid
    assert hit.detail["with"] == "vehicle"
    assert worst(found) is hit


# -- uncertainty -----------------------------------------------------------------------------
def test_uncertainty_fires_on_a_flat_distribution(clear_env):
    env = clear_env()
    detect = uncertainty_detector(CFG.uncertainty)
    flat = Decision(IDLE, probs=np.full(5, 0.2))
    ctx = StepContext(env, 3, 1.5, flat, {})
    d = detect(ctx)
    assert d is not None and d.reason is FailureReason.UNCERTAINTY and not d.reason.terminal
    assert d.score == pytest.approx(math.log(5)) and d.severity == pytest.approx(1.0)
    assert d.step == 3 and d.time == 1.5
    assert detect(StepContext(env, 4, 2.0, flat, ctx.memory)) is None  # once per episode


def test_uncertainty_silent_on_a_confident_or_missing_distribution(clear_env):
    env = clear_env()
    detect = uncertainty_detector(CFG.uncertainty)
    sure = Decision(IDLE, probs=np.array([0.01, 0.96, 0.01, 0.01, 0.01]))
    assert detect(StepContext(env, 1, 0.5, sure, {})) is None
    assert detect(StepContext(env, 1, 0.5, Decision(IDLE), {})) is None
    assert detect(StepContext(env, 1, 0.5, None, {})) is None
    # Just below / above the threshold (1.2 nats).
    p_low = np.array([0.7, 0.1, 0.1, 0.05, 0.05])
    h_low = float(-(p_low * np.log(p_low)).sum())
    assert h_low < CFG.uncertainty.entropy
    assert detect(StepContext(env, 1, 0.5, Decision(0, probs=p_low), {})) is None
    p_high = np.array([0.3, 0.25, 0.15, 0.15, 0.15])
    assert float(-(p_high * np.log(p_high)).sum()) > CFG.uncertainty.entropy
    assert detect(StepContext(env, 1, 0.5, Decision(0, probs=p_high), {})) is not None


def test_uncertainty_in_a_rollout_with_the_random_policy(suite):
    cfg = load_config(None, ["detectors.uncertainty.enabled=true"])
    fam = suite.get("merge-ramp")
    res = run_episode(fam, 1, make_policy("random"), cfg.detectors, max_steps=4)
    unc = [d for d in res.detections if d.reason is FailureReason.UNCERTAINTY]
    assert len(unc) == 1 and unc[0].step == 1
    assert res.failure_report is not None
    # Disabled by default: the same episode raises no uncertainty flag.
    res0 = run_episode(fam, 1, make_policy("random"), DetectorsSection(), max_steps=4)
    assert not [d for d in res0.detections if d.reason is FailureReason.UNCERTAINTY]
    assert res0.digest == res.digest


# -- assembly --------------------------------------------------------------------------------
def test_build_detectors_follows_enabled_flags():
    assert [n for n, _ in build_detectors(DetectorsSection())] == ["collision", "offroad", "deadlock", "near_miss"]
    cfg = load_config(None, ["detectors.uncertainty.enabled=true", "detectors.offroad.enabled=false"])
    assert [n for n, _ in build_detectors(cfg.detectors)] == ["collision", "deadlock", "near_miss", "uncertainty"]


def test_worst_prefers_terminal_then_severity():
    mk = lambda reason, sev: Detection(reason=reason, step=1, time=0.5, severity=sev, score=0.0)  # noqa: E731
    near = mk(FailureReason.NEAR_MISS, 0.95)
    dead = mk(FailureReason.DEADLOCK, 0.6)
    crash = mk(FailureReason.COLLISION, 0.9)
    assert worst([near, dead]) is dead
    assert worst([near, dead, crash]) is crash
    assert worst([near, mk(FailureReason.UNCERTAINTY, 0.5)]) is near
    assert worst([]) is None

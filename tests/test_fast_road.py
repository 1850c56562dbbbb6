"""The fast road changes no bit: the same trajectory digests as highway-env's stock road.

Whole episodes of every family (idm, a network policy, the oracle) on both roads; the
neighbour search and the collision broad phase against the stock code on crafted and random
scenes (ties, overlaps, objects); a replay recorded on one road verified on the other; and the
switch (config and environment) with its bad values.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.objects import Obstacle

from corevla.config import CorevlaConfig, load_config
from corevla.episode.rollout import run_episode
from corevla.errors import ConfigError
from corevla.policy.builtin import NetworkPolicy, make_policy
from corevla.policy.network import build_policy, observation_spec
from corevla.replay import verify
from corevla.scenarios.road import FastRoad, FastRoadNetwork, make_road
from corevla.scenarios.switches import FAST_ROAD_VAR as ENV_VAR
from corevla.scenarios.switches import fast_road_enabled, use_fast_road
from corevla.scenarios.suite import ScenarioSuite
from corevla.scenarios.vehicles import TrafficVehicle
from corevla.search import LookaheadPlanner

SUITE = ScenarioSuite.default()
DETECTORS = CorevlaConfig().detectors


@pytest.fixture(autouse=True)
def _restore_switch(monkeypatch):
    monkeypatch.setenv(ENV_VAR, "1")  # whatever a test sets, the next one starts on the default


def _both(family, seed, policy, **kw):
    out = {}
    for fast in (False, True):
        use_fast_road(fast)
        res = run_episode(family, seed, policy, DETECTORS, **kw)
        out[fast] = res
    return out[False], out[True]


def _network_policy():
    net = build_policy(observation_spec(SUITE), seed=0)
    return NetworkPolicy(net, "untrained-seed0", "test")


@pytest.mark.parametrize("name", SUITE.names())
def test_every_family_gives_the_same_digests_on_both_roads(name):
    """One gate seed per family (a different index per family, so the sample spreads), with
    idm and with a network policy: every step digest is the same."""
    family = SUITE.get(name)
    k = SUITE.names().index(name)
    for policy, seed in ((make_policy("idm"), family.seeds.gate[k]), (_network_policy(), family.seeds.gate[k + 10])):
        stock, fast = _both(family, seed, policy)
        assert stock.steps > 0
        assert fast.replay_key.step_digests == stock.replay_key.step_digests, (name, seed, policy.name)
        assert (fast.success, fast.failure_reason, fast.metrics) == (stock.success, stock.failure_reason, stock.metrics)


def test_the_oracle_answers_the_same_on_both_roads():
    family = SUITE.get("cut-in")
    seed = family.seeds.gate[3]
    stock, fast = _both(family, seed, LookaheadPlanner(horizon=8), max_steps=10)
    assert stock.steps == 10
    assert fast.replay_key.actions == stock.replay_key.actions
    assert fast.digest == stock.digest


def test_the_road_is_the_fast_one_by_default_and_the_stock_one_when_switched_off(monkeypatch):
    family = SUITE.get("highway-dense")
    env, _ = family.make_env(family.seeds.gate[0])
    assert type(env.road) is FastRoad and type(env.road.network) is FastRoadNetwork
    load_config(None, ["scenarios.fast_road=false"])
    assert not fast_road_enabled()
    env, _ = family.make_env(family.seeds.gate[0])
    assert type(env.road) is Road and type(env.road.network) is RoadNetwork
    load_config(None, [])
    assert fast_road_enabled()


def test_a_bad_switch_value_is_refused_by_name(monkeypatch):
    monkeypatch.setenv(ENV_VAR, "maybe")
    with pytest.raises(ConfigError, match=r"COREVLA_FAST_ROAD='maybe'.*expected 1 or 0"):
        fast_road_enabled()
    with pytest.raises(ConfigError, match="scenarios.fast_road"):
        load_config(None, ["scenarios.fast_road=maybe"])


@pytest.mark.parametrize("recorded_fast", [True, False])
def test_a_replay_recorded_on_one_road_replays_on_the_other(recorded_fast):
    family = SUITE.get("stalled-reveal")
    use_fast_road(recorded_fast)
    res = run_episode(family, family.seeds.gate[5], make_policy("idm"), DETECTORS)
    use_fast_road(not recorded_fast)
    check = verify(res.replay_key, SUITE)
    assert check.matched, check


# -- the parts, against the stock code on the same objects ------------------------------------
def _scene(fast: bool, rng: np.random.Generator, n: int, *, ties: bool):
    net = RoadNetwork.straight_road_network(3, length=1000.0, speed_limit=30.0)
    road = make_road(net, np.random.default_rng(0), fast=fast)
    xs = rng.uniform(0.0, 120.0, n)
    if ties:  # several objects at exactly the same longitudinal coordinate, across lanes
        xs[: n // 2] = np.round(xs[: n // 2] / 10.0) * 10.0
    for x in xs:
        lane = road.network.get_lane(("0", "1", int(rng.integers(3))))
        y_off = float(rng.choice([0.0, 0.0, rng.uniform(-2.5, 2.5)]))
        v = TrafficVehicle(road, lane.position(float(x), y_off), float(rng.uniform(-0.3, 0.3)),
                           float(rng.uniform(0.0, 30.0)))
        road.vehicles.append(v)
    for _ in range(2):
        lane = road.network.get_lane(("0", "1", int(rng.integers(3))))
        road.objects.append(Obstacle(road, lane.position(float(rng.uniform(0, 120)), 0.0)))
    return road


@pytest.mark.parametrize("ties", [False, True])
def test_neighbour_search_matches_the_stock_search_on_random_scenes(ties):
    rng = np.random.default_rng(7 if ties else 8)
    checked = 0
    for _ in range(40):
        fast = _scene(True, rng, int(rng.integers(2, 30)), ties=ties)
        stock_road = copy.deepcopy(fast)
        stock_road.__class__ = Road  # the same objects, the stock methods
        stock_road.network.__class__ = RoadNetwork
        lanes = fast.network.lanes_list()
        for v_fast, v_stock in zip(fast.vehicles, stock_road.vehicles):
            for lane_id in range(len(lanes)):
                idx = ("0", "1", lane_id)
                got = fast.neighbour_vehicles(v_fast, idx)
                want = Road.neighbour_vehicles(stock_road, v_stock, idx)
                got_ix = tuple(None if g is None else fast.vehicles.index(g) if g in fast.vehicles
                               else ("o", fast.objects.index(g)) for g in got)
                want_ix = tuple(None if w is None else stock_road.vehicles.index(w) if w in stock_road.vehicles
                                else ("o", stock_road.objects.index(w)) for w in want)
                assert got_ix == want_ix
                checked += 1
    assert checked > 1000


def test_collision_broad_phase_matches_the_stock_checks_on_crowded_scenes():
    rng = np.random.default_rng(11)
    crashes = 0
    for _ in range(60):
        fast = _scene(True, rng, int(rng.integers(5, 40)), ties=False)
        stock_road = copy.deepcopy(fast)
        stock_road.__class__ = Road
        stock_road.network.__class__ = RoadNetwork
        for road in (fast, stock_road):
            for v in road.vehicles:
                v.act()
        for _frame in range(5):
            Road.step(stock_road, 0.1)
            fast.step(0.1)
            for a, b in zip(fast.vehicles + fast.objects, stock_road.vehicles + stock_road.objects):
                assert a.crashed == b.crashed
                assert np.array_equal(a.position, b.position) and a.heading == b.heading and a.speed == b.speed
                assert (a.impact is None) == (b.impact is None)
                if a.impact is not None:
                    assert np.array_equal(a.impact, b.impact)
        crashes += sum(v.crashed for v in fast.vehicles)
    assert crashes > 0  # the scenes do collide: the narrow phase ran

"""Policies: the built-ins and a checkpoint directory, each driving real episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from corevla.episode.rollout import run_episode
from corevla.config import DetectorsSection, load_config
from corevla.errors import CorevlaError
from corevla.policy.builtin import (
    BUILTIN_POLICIES,
    FASTER,
    ConstantPolicy,
    IDMPolicy,
    NetworkPolicy,
    RandomPolicy,
    make_policy,
)
from corevla.policy.checkpoint import SIDECAR_FILE, save_checkpoint
from corevla.policy.network import PolicySpec, build_policy
from corevla.replay import verify
from corevla.scenarios import ACTIONS

FAMILY, SEED = "merge-ramp", 1  # a short nominal episode (37 decision steps with IDM)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "policy-0"
    save_checkpoint(path, build_policy(PolicySpec(), seed=0))
    assert (path / SIDECAR_FILE).is_file() and (path / "weights.safetensors").is_file()
    return path


def assert_full_episode(res, fam) -> None:
    """The episode ran to its own end: a terminal detection, route completed, or time up."""
    key = res.replay_key
    assert res.steps > 0 and len(key.actions) == res.steps and len(key.step_digests) == res.steps + 1
    assert all(0 <= a < len(ACTIONS) for a in key.actions)
    duration_steps = int(key.config["duration"] * key.config["policy_frequency"])
    terminal = any(d.reason.terminal for d in res.detections)
    completed = res.metrics["route_completion"] >= 1.0
    assert terminal or completed or res.steps >= duration_steps, (res.steps, res.detections, res.metrics)
    assert res.success == (completed and not terminal)
    assert res.family == fam.name


@pytest.mark.parametrize("ref", ["idm", "constant", "random"])
def test_builtin_policies_drive_a_full_episode(suite, ref):
    fam = suite.get(FAMILY)
    policy = make_policy(ref)
    assert policy.name == ref and policy.version == ref
    res = run_episode(fam, SEED, policy, DetectorsSection())
    assert_full_episode(res, fam)
    assert res.replay_key.policy_version == ref
    assert verify(res.replay_key).matched


def test_idm_completes_the_nominal_route(suite):
    fam = suite.get(FAMILY)
    res = run_episode(fam, SEED, make_policy("idm"), DetectorsSection())
    assert res.success and res.failure_reason is None and res.failure_report is None
    assert res.metrics["route_completion"] == 1.0


def test_idm_speeds_up_to_cruise_on_an_empty_road(clear_env):
    env = clear_env(ego={"speed": 15.0, "lane": 1})
    policy = IDMPolicy(cruise_speed=25.0)
    actions = []
    for _ in range(16):
        d = policy.act(None, env)
        actions.append(d.action)
        env.step(d.action)
    assert FASTER in actions
    assert env.vehicle.speed == pytest.approx(25.0, abs=0.5)
    assert not env.vehicle.crashed


def test_checkpoint_policy_drives_a_full_episode(suite, checkpoint):
    fam = suite.get(FAMILY)
    policy = make_policy(str(checkpoint))
    assert isinstance(policy, NetworkPolicy)
    sha = json.loads((checkpoint / SIDECAR_FILE).read_text())["sha256"]["weights.safetensors"]
    assert policy.version == "sha256:" + sha[:12]
    res = run_episode(fam, SEED, policy, DetectorsSection())
    assert_full_episode(res, fam)
    assert res.replay_key.policy_version == policy.version
    # Greedy and deterministic: the same episode again.
    again = run_episode(fam, SEED, make_policy(str(checkpoint)), DetectorsSection())
    assert again.digest == res.digest and again.replay_key.actions == res.replay_key.actions


def test_checkpoint_decision_carries_probs_and_attention(suite, checkpoint):
    fam = suite.get("highway-dense")
    env, obs = fam.make_env(4)
    policy = make_policy(str(checkpoint))
    try:
        for _ in range(3):
            d = policy.act(obs, env)
            spec = policy.spec
            assert d.probs is not None and d.probs.shape == (spec.num_actions,)
            assert float(d.probs.sum()) == pytest.approx(1.0, abs=1e-5)
            assert (d.probs >= 0).all()
            assert d.action == int(np.argmax(d.probs))
            assert d.attention is not None and d.attention.shape == (spec.vehicles,)
            assert float(d.attention.sum()) == pytest.approx(1.0, abs=1e-5)
            present = obs[-1, :, 0] > 0.5
            present[0] = True
            assert present.sum() >= 2  # dense traffic: some vehicles in sight
            assert np.allclose(d.attention[~present], 0.0)
            assert (d.attention[present] > 0).all()
            obs, *_ = env.step(d.action)
    finally:
        env.close()


def test_checkpoint_version_from_metadata(tmp_path):
    path = save_checkpoint(tmp_path / "named", build_policy(PolicySpec(), seed=1), metadata={"version": "round-3"})
    assert make_policy(str(path)).version == "round-3"
    # A checkpoint path is a valid actor.policy in the config.
    assert load_config(None, [f"actor.policy={path}"]).actor.policy == str(path)


def test_random_policy_is_reproducible_per_seed():
    def seq(seed: int, n: int = 40) -> list[int]:
        p = RandomPolicy()
        p.reset(seed)
        return [p.act(None, None).action for _ in range(n)]

    assert seq(11) == seq(11)
    assert seq(11) != seq(12)
    assert set(seq(11)) == set(range(len(ACTIONS)))  # uniform over all meta-actions
    d = RandomPolicy().act(None, None)
    assert d.probs is not None and float(np.sum(d.probs)) == pytest.approx(1.0)


def test_random_policy_episodes_are_reproducible(suite):
    fam = suite.get(FAMILY)
    a = run_episode(fam, SEED, make_policy("random"), DetectorsSection(), max_steps=12)
    b = run_episode(fam, SEED, make_policy("random"), DetectorsSection(), max_steps=12)
    assert a.replay_key.actions == b.replay_key.actions and a.digest == b.digest
    c = run_episode(fam, SEED + 1, make_policy("random"), DetectorsSection(), max_steps=12)
    assert c.replay_key.actions != a.replay_key.actions


def test_constant_policy_always_idles(clear_env):
    env = clear_env()
    p = ConstantPolicy()
    p.reset(3)
    assert {p.act(None, env).action for _ in range(5)} == {ACTIONS.index("IDLE")}


def test_unknown_policy_names_the_allowed_values(tmp_path):
    with pytest.raises(CorevlaError) as info:
        make_policy("no/such/path")
    msg = str(info.value)
    assert "no/such/path" in msg
    for name in BUILTIN_POLICIES:
        assert name in msg
    assert "checkpoint" in msg
    with pytest.raises(CorevlaError, match="idm, constant, random"):
        make_policy("IDM")


def test_cli_rollout_with_a_checkpoint(cli, checkpoint):
    r = cli("rollout", "--scenario", "cut-in", "--seed", "2", "--policy", checkpoint, "--json", "--max-steps", "3")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert 0 < doc["steps"] <= 3
    assert doc["failure_report"] is None or doc["failure_report"]["policy_version"].startswith("sha256:")

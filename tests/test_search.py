"""The lookahead oracle: it survives long-tail episodes the demonstrator fails."""

from __future__ import annotations

from corevla.episode.rollout import run_episode
from corevla.config import CorevlaConfig
from corevla.policy.builtin import make_policy
from corevla.search import LookaheadPlanner, lookahead

DETECTORS = CorevlaConfig().detectors


def test_oracle_recovers_a_cut_in_the_demonstrator_fails(suite):
    fam = suite.get("cut-in")
    failed = None
    for seed in fam.seeds.gate[:10]:
        res = run_episode(fam, seed, make_policy("idm"), DETECTORS)
        if not res.success:
            failed = (seed, res)
            break
    assert failed is not None, "the demonstrator survived 10 cut-in gate seeds: the family is not a long tail"
    seed, idm_res = failed
    oracle = LookaheadPlanner()
    res = run_episode(fam, seed, oracle, DETECTORS)
    assert res.success, f"oracle failed cut-in seed {seed}: {res.failure_reason}"
    assert oracle.interventions >= 1  # it drove like the demonstrator until it had to intervene
    assert res.replay_key.actions != idm_res.replay_key.actions


def test_lookahead_does_not_touch_the_real_env(suite):
    fam = suite.get("hard-brake")
    env, _ = fam.make_env(fam.seeds.gate[0])
    from corevla.replay import state_bytes

    before = state_bytes(env)
    out = lookahead(env, (4, 4), make_policy("idm"), horizon=6)
    assert state_bytes(env) == before
    assert out.fail_step <= 6 and out.progress > 0


def _drive(fam, seed, reuse, steps):
    planner = LookaheadPlanner(reuse=reuse)
    res = run_episode(fam, seed, planner, DETECTORS, max_steps=steps)
    return res, planner


def test_reused_rollouts_give_the_same_answers_as_fresh_ones(suite):
    """The kept rollout stands in for most lookaheads, and the oracle drives exactly as it does
    when every lookahead is simulated afresh (construction-zone makes it intervene)."""
    reused = interventions = 0
    for name in ("construction-zone", "hard-brake", "cut-in"):
        fam = suite.get(name)
        fresh, p_fresh = _drive(fam, fam.seeds.gate[0], False, 24)
        kept, p_kept = _drive(fam, fam.seeds.gate[0], True, 24)
        assert kept.replay_key.actions == fresh.replay_key.actions, name
        assert kept.replay_key.step_digests == fresh.replay_key.step_digests, name
        assert p_kept.rollouts == p_fresh.rollouts and p_fresh.reused == 0
        reused += p_kept.reused
        interventions += p_kept.interventions
    assert interventions > 0  # the manoeuvre search ran, not only the default continuation
    assert reused > 40


def test_a_rollout_is_not_reused_when_the_env_is_not_where_it_said(suite):
    """Step the env with another action than the planner chose: nothing is reused, and the
    next answer is what a fresh planner gives from there."""
    from corevla.policy.builtin import FASTER, SLOWER

    fam = suite.get("cut-in")
    env, obs = fam.make_env(fam.seeds.gate[1])
    planner = LookaheadPlanner()
    first = planner.act(obs, env).action
    obs, *_ = env.step(SLOWER if first != SLOWER else FASTER)
    before = planner.reused
    got = planner.act(obs, env).action
    assert planner.reused == before
    assert got == LookaheadPlanner(reuse=False).act(obs, env).action


def test_a_default_with_state_turns_reuse_off():
    class Counting:
        def act(self, obs, env):  # pragma: no cover - never driven here
            raise AssertionError

    assert LookaheadPlanner().reuse is True
    assert LookaheadPlanner(default=Counting()).reuse is False

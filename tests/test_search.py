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

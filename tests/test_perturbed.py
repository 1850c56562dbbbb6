"""A policy made worse on purpose (for the gate's sensitivity benchmark): reproducible from the
seed, identical to its inner policy at probability 0, and worse at probability 1."""

from __future__ import annotations

import pytest

from corevla.config import CorevlaConfig
from corevla.episode.evaluate import PolicyRef, evaluate
from corevla.episode.rollout import run_episode
from corevla.policy.builtin import make_policy
from corevla.policy.perturbed import ForcedFaster
from corevla.replay import verify
from corevla.scenarios import ScenarioSuite

DETECTORS = CorevlaConfig().detectors


def test_a_forced_faster_policy_is_reproducible_and_as_bad_as_asked():
    fam = ScenarioSuite.default().get("highway-dense")
    seeds = list(fam.seeds.gate)[:3]
    plain = [run_episode(fam, s, make_policy("idm"), DETECTORS) for s in seeds]
    never = [run_episode(fam, s, ForcedFaster(make_policy("idm"), 0.0), DETECTORS) for s in seeds]
    assert [r.digest for r in never] == [r.digest for r in plain]  # probability 0: the inner policy
    always = ForcedFaster(make_policy("idm"), 1.0, gap_m=150.0)
    first = [run_episode(fam, s, always, DETECTORS) for s in seeds]
    again = [run_episode(fam, s, ForcedFaster(make_policy("idm"), 1.0, gap_m=150.0), DETECTORS) for s in seeds]
    assert [r.digest for r in first] == [r.digest for r in again]  # the coin comes from the seed
    assert [r.digest for r in first] != [r.digest for r in plain]
    assert first[0].replay_key.policy_version == "idm+faster(1,150m)"
    assert verify(first[0].replay_key).matched  # it replays from its actions, like any episode
    with pytest.raises(ValueError, match="probability 1.5"):
        ForcedFaster(make_policy("idm"), 1.5)


def test_a_policy_reference_made_faster_drives_the_same_episodes_in_a_pool():
    fam = ScenarioSuite.default().get("highway-dense")
    ref = PolicyRef.builtin("idm").made_faster(1.0, 150.0)
    assert ref != PolicyRef.builtin("idm") and ref.faster == (1.0, 150.0)
    seed = int(fam.seeds.gate[0])
    (row,) = evaluate(ref, [("highway-dense", seed)], processes=1)
    direct = run_episode(fam, seed, ForcedFaster(make_policy("idm"), 1.0, 150.0), DETECTORS)
    assert row["digest"] == direct.digest

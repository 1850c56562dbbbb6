"""The census design of the gate's nominal families (orchestrator.gate_census): its tests against
exact computation and simulation, then real gates on real episodes through the CLI."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy import stats

from orchestrator.gate import Cell
from tests.conftest import COREVLA, _cli_env
from orchestrator.gate_census import (Census, CensusCache, census_mde, look_indexes, stratify,
                                      update_census_cell)


def _population(n: int, fails: int, flagged: int, seed: int = 0) -> Census:
    """A reference's census: ``fails`` failed and ``flagged`` flagged passes among ``n`` seeds."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    success = np.ones(n, bool)
    success[order[:fails]] = False
    flag = np.zeros(n, bool)
    flag[order[fails:fails + flagged]] = True
    return Census("f", list(range(n)), success.tolist(), [1.0 if s else 0.3 for s in success], flag.tolist())


def _rows(success: np.ndarray, score: np.ndarray) -> dict[int, dict]:
    return {i: {"success": bool(s), "metrics": {"driving_score": float(x)}} for i, (s, x) in
            enumerate(zip(success, score))}


def test_the_strata_split_by_every_reference_and_draw_a_fresh_order_per_offset():
    base, root = _population(200, 6, 4, seed=1), _population(200, 5, 0, seed=2)
    st = stratify("f", [base, root], 1.0, 50, offset=0)
    clean = base.clean(1.0) & root.clean(1.0)
    assert sorted(st.sampled) == list(np.flatnonzero(clean)) and len(st.enumerated) == int((~clean).sum())
    assert set(st.draws) <= set(st.sampled) and len(st.draws) == 50
    assert stratify("f", [base, root], 1.0, 50, offset=0).draws == st.draws  # a function of the offset
    assert stratify("f", [base, root], 1.0, 50, offset=60).draws != st.draws  # a fresh order each round
    # the first look drives the enumerated stratum and its share of the draws; later looks only new draws
    first = look_indexes(st, 1, 20, 20, {})
    assert set(st.enumerated) <= set(first) and set(st.draws[:20]) <= set(first)
    driven = {i: {} for i in first}
    assert not set(look_indexes(st, 2, 20, 40, driven)) & set(first)
    with pytest.raises(ValueError, match="different seeds"):
        stratify("f", [base, Census("f", [1, 2], [True] * 2, [1.0] * 2, [False] * 2)], 1.0, 5, 0)


def test_the_success_cell_is_exact_against_the_population_it_judges():
    """On a population where the candidate's difference sits exactly at the boundary, the
    rejection rate over every possible sample is at most the level (the binomial's exact tail),
    and the estimate of Δ is unbiased."""
    n_all = 300
    base = _population(n_all, 9, 3)
    st = stratify("f", [base], 1.0, 120, offset=0)
    n_a = len(st.sampled)
    # the candidate: fixes 3 of the baseline's failures on U, fails k seeds of A, where k makes
    # Δ = −δ_r exactly on the population (the boundary of the rejection side's null)
    delta = 0.02
    k = round(delta * n_all + 3)
    cand = np.asarray(base.success, bool).copy()
    u_fail = [i for i in st.enumerated if not base.success[i]]
    cand[u_fail[:3]] = True
    cand[st.sampled[:k]] = False
    true_delta = (cand.astype(float) - np.asarray(base.success, float)).mean()
    assert true_delta == pytest.approx(-delta)
    rows = _rows(cand, np.where(cand, 1.0, 0.3))
    level = 0.05
    cell = Cell("f", "success", 0.05, reject_margin=delta, census="f")
    # the rejection decision depends on the draws only through the count of A's failures among n:
    # its exact rate over samples is the binomial mass of the counts that reject
    n = 120
    f_a = k / n_a
    rejects = 0.0
    for x in range(n + 1):
        st.draws = [st.sampled[0]] * x + [st.sampled[-1]] * (n - x)  # x failures, n − x passes
        update_census_cell(cell, st, base, rows, n, level)
        if cell.p_inferior <= level:
            rejects += stats.binom.pmf(x, n, f_a)
    assert 0.0 < rejects <= level + 1e-12
    # the estimate is unbiased: its mean over many random samples is the population's Δ
    rng = np.random.default_rng(0)
    est = []
    for _ in range(2000):
        st.draws = [st.sampled[int(j)] for j in rng.integers(0, n_a, size=40)]
        update_census_cell(cell, st, base, rows, 40, level)
        est.append(cell.delta)
    assert abs(np.mean(est) - true_delta) < 3 * np.std(est) / math.sqrt(len(est))


def test_the_score_cell_holds_its_level_at_the_boundary_by_simulation():
    n_all = 400
    base = _population(n_all, 8, 0, seed=3)
    st = stratify("f", [base], 1.0, 150, offset=0)
    n_a = len(st.sampled)
    rng = np.random.default_rng(1)
    score = np.asarray(base.score, float).copy()
    cand_success = np.asarray(base.success, bool).copy()
    # on A: lose a little score on many seeds (ties broken, mostly small differences)
    loss = rng.uniform(0.0, 0.1, size=n_a)
    delta = 0.02
    loss *= (delta * n_all) / loss.sum()  # the population's Δ exactly −δ
    cand_score = score.copy()
    cand_score[st.sampled] -= loss
    rows = _rows(cand_success, cand_score)
    cell = Cell("f", "driving_score", 0.05, reject_margin=delta, census="f")
    level, runs, rejected = 0.05, 1500, 0
    for r in range(runs):
        st.draws = [st.sampled[int(j)] for j in rng.integers(0, n_a, size=150)]
        update_census_cell(cell, st, base, rows, 150, level)
        rejected += cell.p_inferior <= level
    assert cell.delta == pytest.approx(-delta, abs=0.01)
    assert rejected / runs <= level + 3 * math.sqrt(level * (1 - level) / runs)


def test_a_known_outcome_decides_exactly_and_the_mde_matches_the_binomial_power():
    base = _population(100, 4, 0)
    st = stratify("f", [base], 1.0, 60, offset=0)
    cand = np.asarray(base.success, bool).copy()
    cand[[i for i in st.enumerated]] = False  # fails every seed the baseline failed: no fix
    cand[st.sampled[:3]] = False
    rows = _rows(cand, np.where(cand, 1.0, 0.3))
    # H0 of the rejection side at margin 0: Δ ≥ 0 needs a fix on U to offset any loss on A; none
    # was made, so one failure on A decides it
    cell = Cell("f", "success", 0.05, reject_margin=0.0, census="f")
    st.draws = [st.sampled[0]] + [st.sampled[10]] * 59
    update_census_cell(cell, st, base, rows, 60, 0.01)
    assert cell.p_inferior == 0.0 and cell.p_noninferior > 0.01
    # the MDE: at the reported regression, the binomial power of the critical count is 80%
    cell = Cell("f", "success", 0.05, reject_margin=0.02, census="f")
    mde = census_mde(cell, st, base, rows, 60, 0.01)
    n_a, n_all = len(st.sampled), len(st.seeds)
    f0 = 0.02 * n_all / n_a
    crit = next(c for c in range(61) if stats.binom.sf(c - 1, 60, f0) <= 0.01)
    assert stats.binom.sf(crit - 1, 60, mde * n_all / n_a) == pytest.approx(0.8, abs=1e-3)


def test_a_census_that_does_not_read_back_is_driven_again(tmp_path):
    cache = CensusCache(tmp_path)
    c = _population(10, 1, 1)
    cache.put("k", c)
    assert cache.get("k") == c
    (tmp_path / "k.json").write_text('{"family": "f", "seeds": [1')  # torn
    assert cache.get("k") is None
    (tmp_path / "k.json").write_text(json.dumps({"family": "f"}))  # a row short
    assert cache.get("k") is None


# -- real gates ---------------------------------------------------------------------------------
SUITE = {"name": "census", "seed_set": "gate", "families": ["highway-dense", "merge-ramp"],
         "gate": {"margins": {"success": 0.05, "driving_score": 0.05}, "look_seeds": 10, "max_seeds": 30,
                  "census": {"seeds": 40, "sample_seeds": 30}}}


@pytest.fixture(scope="module")
def first_gate(tmp_path_factory) -> dict:
    """``constant`` against ``idm`` on a census of 40 seeds a family, once for the module: the
    tests below start from copies of its workdir."""
    root = tmp_path_factory.mktemp("census")
    (root / "suite.yaml").write_text(yaml.safe_dump(SUITE))
    r = subprocess.run([COREVLA, "gate", "--candidate", "constant", "--baseline", "idm", "--suite",
                        str(root / "suite.yaml"), "--no-bank", "--report", str(root / "r1"), "--workdir",
                        str(root / "w"), "--set", "learner.processes=2"], capture_output=True, text=True,
                       timeout=300, env=_cli_env())
    return {"root": root, "suite": root / "suite.yaml", "run": r,
            "doc": json.loads((root / "r1" / "gate.json").read_text()) if r.returncode == 1 else None}


def _workdir(first: dict, tmp_path: Path) -> Path:
    wd = tmp_path / "w"
    shutil.copytree(first["root"] / "w", wd)
    return wd


def test_a_census_gate_rejects_a_worse_candidate_on_few_episodes_and_caches_the_baseline(cli, first_gate, tmp_path):
    r = first_gate["run"]
    assert r.returncode == 1, r.stdout + r.stderr
    out = r.stdout + r.stderr
    doc = first_gate["doc"]
    assert doc["verdict"] == "reject"
    census_look = [x for x in doc["looks"] if x.get("census")]
    assert census_look and census_look[0]["episodes"] == 80  # the baseline on 40 seeds of each family, once
    bad = [c for c in doc["cells"] if c["decision"] == "inferior"]
    assert bad and all(c["census"] == c["family"] for c in bad)
    assert set(doc["census"]) == {"highway-dense", "merge-ramp"}
    assert "census" in out and (first_gate["root"] / "r1" / "gate.md").read_text().count("(census)") >= 4
    wd = _workdir(first_gate, tmp_path)
    assert len(list((wd / "census").glob("*.json"))) == 2
    # the baseline against itself: the cached census, the candidate alone, never a rejection
    r = cli("gate", "--candidate", "idm", "--baseline", "idm", "--suite", str(first_gate["suite"]), "--no-bank",
            "--report", str(tmp_path / "r2"), "--workdir", str(wd), "--set", "learner.processes=2")
    assert r.returncode == 12, r.stdout + r.stderr
    doc = json.loads((tmp_path / "r2" / "gate.json").read_text())
    assert not [x for x in doc["looks"] if x.get("census")]  # nothing driven for the census: it was cached
    assert all(c["decision"] != "inferior" for c in doc["cells"])
    assert all(c["mde"] > 0 for c in doc["cells"])
    per = {f: d for f, d in doc["census"].items()}
    # the candidate drove the enumerated seeds and its distinct draws, nothing else
    assert doc["episodes"] == sum(d["enumerated"] + d["distinct_draws"] for d in per.values())


def test_a_promoted_candidate_s_census_reuses_its_gate_and_equals_one_driven_afresh(first_gate, tmp_path):
    from corevla.config import load_config
    from corevla.scenarios.suite import ScenarioSuite
    from orchestrator.bench import load_suite, resolve_policy
    from orchestrator.gate import drive_census

    assert first_gate["doc"] is not None, first_gate["run"].stderr
    wd = _workdir(first_gate, tmp_path)
    gated = first_gate["doc"]["census"]
    kept = sorted((wd / "census").glob("*.partial"))
    assert len(kept) == 2  # the candidate's episodes on the census seeds, one file a family
    suite = load_suite(first_gate["suite"], ScenarioSuite.default())
    constant = resolve_policy("constant", None)
    n, outcomes = drive_census(load_config(None, ["learner.processes=2"], wd), constant, suite)
    reused = sum(d["enumerated"] + d["distinct_draws"] for d in gated.values())
    assert 0 < reused and n == 2 * 40 - reused  # only the seeds its gate did not drive
    assert all(o.version == "constant" for o in outcomes) and outcomes  # constant fails: bank cases
    assert not list((wd / "census").glob("*.partial"))  # the whole census replaces the part
    fresh = tmp_path / "fresh"
    n2, _ = drive_census(load_config(None, ["learner.processes=2"], fresh), constant, suite)
    assert n2 == 80
    ours = {p.name: json.loads(p.read_text()) for p in (wd / "census").glob("*.json")}
    theirs = {p.name: json.loads(p.read_text()) for p in (fresh / "census").glob("*.json")}
    assert set(theirs) <= set(ours) and all(ours[k] == theirs[k] for k in theirs)  # to the episode
    assert drive_census(load_config(None, ["learner.processes=2"], wd), constant, suite)[0] == 0  # cached


# -- importance sampling of the sampled stratum -------------------------------------------------
def _gap_census(n: int, fail_where, seed: int = 0):
    """A census over one declared parameter ``gap`` ∈ [0, 10] (m), failing where ``fail_where(gap)``
    (with its probability); returns (params, values, census)."""
    from corevla.scenarios.params import Dist, Param

    rng = np.random.default_rng(seed)
    params = [Param("gap", Dist.UNIFORM, 0.0, 10.0)]
    values = [{"gap": round(float(rng.uniform(0, 10)), 3)} for _ in range(n)]
    success = [not rng.random() < fail_where(v["gap"]) for v in values]
    return params, values, Census("f", list(range(n)), success, [1.0 if s else 0.2 for s in success], [False] * n)


def _settings(**kw):
    from orchestrator.bench import ImportanceSettings

    return ImportanceSettings(**kw)


def test_importance_weights_are_exactly_unbiased_and_bounded_on_a_small_population():
    from orchestrator.gate_census import selection_probs

    rng = np.random.default_rng(3)
    for eps in (0.1, 0.3, 1.0):
        r = rng.gamma(0.5, size=7)
        r[2] = 0.0  # a seed the proposal gives no mass: the defensive share still reaches it
        pi = selection_probs(r, eps)
        assert math.isclose(pi.sum(), 1.0) and np.all(pi >= eps / 7 - 1e-15)
        w = 1.0 / (7 * pi)
        assert w.max() <= 1.0 / eps + 1e-12
        for _ in range(5):  # E_π[w·d] is the population mean, to rounding, for any outcomes d
            d = rng.uniform(-1, 1, size=7)
            assert math.isclose(float(pi @ (w * d)), float(d.mean()), abs_tol=1e-12)
    with pytest.raises(ValueError, match="finite and non-negative"):
        selection_probs(np.array([1.0, -1.0]), 0.3)


def test_importance_is_fitted_where_failures_cluster_and_refused_where_they_do_not():
    from orchestrator.gate_census import fit_importance

    params, values, near = _gap_census(1000, lambda gap: 0.5 if gap < 1.5 else 0.0)
    sampled = [i for i in range(1000) if near.success[i]]
    imp = fit_importance("f", params, values, [near], sampled, _settings())
    assert imp.used and imp.gain >= 2.0 and imp.ess_fraction >= 0.3, imp.why
    st = stratify("f", [near], 1.0, 400, offset=0, importance=lambda s: imp)
    assert st.weights is not None and max(st.weights.values()) <= 1 / 0.3 + 1e-9
    drawn_near = sum(values[i]["gap"] < 1.5 for i in st.draws) / 400
    assert drawn_near > 2 * sum(values[i]["gap"] < 1.5 for i in sampled) / len(sampled)  # concentrated there
    # failures spread evenly: nothing to concentrate, drawn uniformly, and the report says why
    params, values, spread = _gap_census(1000, lambda gap: 0.07)
    imp = fit_importance("f", params, values, [spread], [i for i in range(1000) if spread.success[i]], _settings())
    assert not imp.used and "min_gain" in imp.why and imp.gain < 2.0
    few = fit_importance("f", params, values[:100], [Census("f", list(range(100)), spread.success[:100],
                                                            spread.score[:100], [False] * 100)], [], _settings())
    assert not few.used and "fewer than the 20" in few.why
    assert "declares no parameters" in fit_importance("f", None, None, [spread], [], _settings()).why
    assert "off" in fit_importance("f", params, values, [spread], [], _settings(enabled=False)).why


def test_the_importance_cell_holds_its_level_at_the_boundary_by_simulation():
    """The candidate's extra failures sit where the draws rarely go (the largest weights): the
    hardest case for a weighted test. At Δ exactly at the rejection margin the rejection rate stays
    at most the level (2,000 simulated gates, with 2.5 standard errors of slack)."""
    from orchestrator.gate_census import fit_importance

    params, values, base = _gap_census(600, lambda gap: 0.6 if gap < 1.0 else 0.0, seed=5)
    sampled = [i for i in range(600) if base.success[i]]
    imp = fit_importance("f", params, values, [base], sampled, _settings(min_gain=0.0))
    assert imp.used, imp.why
    st = stratify("f", [base], 1.0, 200, offset=0, importance=lambda s: imp)
    delta, level, n_draws = 0.03, 0.05, 200
    # the candidate fails the 18 sampled seeds of largest weight: Δ = −18/600 = −0.03 exactly
    worst = sorted(sampled, key=lambda i: -st.weights[i])[:18]
    success = np.array(base.success)
    success[worst] = False
    rows = _rows(success, np.where(success, 1.0, 0.2))
    probs = np.asarray(imp.probs)
    rng = np.random.default_rng(11)
    rejected, deltas = 0, []
    runs = 2000
    for _ in range(runs):
        st.draws = [sampled[int(j)] for j in rng.choice(len(sampled), size=n_draws, p=probs / probs.sum())]
        cell = Cell("f", "success", 0.05, reject_margin=delta, census="f")
        update_census_cell(cell, st, base, rows, n_draws, level)
        rejected += cell.p_inferior <= level
        deltas.append(cell.delta)
    assert rejected / runs <= level + 2.5 * math.sqrt(level * (1 - level) / runs), rejected
    # and the weighted estimate is unbiased for the true −0.03
    assert abs(np.mean(deltas) + 0.03) <= 3 * np.std(deltas) / math.sqrt(runs)

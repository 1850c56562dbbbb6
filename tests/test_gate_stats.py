"""The gate's tests on their own: their size by exact enumeration where the outcome space is small,
by simulation with enough draws elsewhere, and the decisions of a look on pairs built by hand.

Each test here failed on the statistics the gate had before (a plug-in bootstrap for driving
scores, the Suissa–Shuster statistic on a 120-point grid, pooled cells that switched off a
family's rejection); the comment at each says how."""

from __future__ import annotations

import numpy as np
import pytest

from corevla.scenarios import ScenarioSuite
from orchestrator.bench import Suite
from tests.conftest import TEN_POINTS
from orchestrator.stats import (_outcomes, bounded_mean_p, multinomial_mass, paired_success_p, pocock_spending,
                                tango_z)

ALPHA = 0.05


def _exact_size(n: int, margin: float, alternative: str, alpha: float = ALPHA) -> tuple[float, float]:
    """The largest rejection probability of the level-``alpha`` test over the null (its boundary and
    two interior lines), computed exactly: every outcome's p-value, then the mass of the rejection
    region at each of 400 discordance rates per line."""
    w, l, r, logc, _ = _outcomes(n, -margin)
    p = np.array([paired_success_p(int(a), int(b), n, margin, alternative=alternative) for a, b in zip(w, l)])
    region = p <= alpha
    worst, at = 0.0, 0.0
    step = 0.03 if alternative == "greater" else -0.03
    for d0 in (-margin, -margin - step, -margin - 2 * step):  # Δ = d0: on and inside H0
        if not -1 < d0 < 1:
            continue
        for q in np.linspace(max(0.0, -d0), (1.0 - d0) / 2.0, 400):
            size = float(multinomial_mass(q, d0, w[region], l[region], r[region], logc[region]).sum())
            if size > worst:
                worst, at = size, q
    return worst, at


@pytest.mark.parametrize("n,margin,alternative", [
    (12, 0.10, "greater"), (25, 0.10, "greater"), (25, 0.02, "greater"), (30, 0.0, "greater"),  # 0: superiority
    (12, 0.10, "less"), (25, 0.10, "less"), (25, 0.02, "less")])
def test_the_success_test_keeps_its_size_by_exact_enumeration(n, margin, alternative):
    """The size of the paired success test is at most alpha everywhere on the null, counted exactly
    (the test it replaces was checked on 200 draws with a tolerance of 0.03, which could not tell
    0.05 from 0.08)."""
    size, at = _exact_size(n, margin, alternative)
    assert size <= ALPHA + 1e-9, (size, at)
    assert size > ALPHA / 4  # a test that never rejects would pass the line above


def test_the_supremum_is_found_not_sampled():
    """The p-value is the supremum of the tail over the nuisance discordance rate: it matches a
    3,000-point grid. The old 120-point grid gave 0.00024 for one win in 300 pairs at δ 0.02,
    where the supremum is 0.00043: a p-value too small by half."""
    for wins, losses, n in [(1, 0, 300), (10, 10, 300), (1, 3, 300), (0, 1, 600), (2, 2, 600)]:
        p = paired_success_p(wins, losses, n, 0.02, alternative="greater")
        fine = paired_success_p(wins, losses, n, 0.02, alternative="greater", grid=3000)
        assert p == pytest.approx(fine, rel=0.02) and p >= fine * 0.98, (wins, losses, n, p, fine)


def test_the_success_statistic_counts_wins():
    """Wins are evidence of non-inferiority: with the old statistic (divided by the observed
    discordance) 3 wins and no loss in 60 pairs had a larger p-value than no discordant pair at all."""
    ties = paired_success_p(0, 0, 60, 0.10, alternative="greater")
    assert ties == pytest.approx(0.0069, abs=1e-4)
    ps = [paired_success_p(k, 0, 60, 0.10, alternative="greater") for k in range(6)]
    assert ps == sorted(ps, reverse=True) and ps[3] < ties / 5
    ps = [paired_success_p(k, 0, 20, 0.10, alternative="greater") for k in range(4)]
    assert ps[0] > 0.1 and ps[3] < 0.05  # one family at 20 pairs can pass on its wins
    assert tango_z(0, 0, 10, 0.0) == 0.0  # no discordance at Δ0 = 0: no evidence either way
    assert paired_success_p(0, 18, 20, 0.1, alternative="less") < 1e-4  # clearly worse
    assert paired_success_p(15, 1, 30, 0.0, alternative="greater") < 1e-3  # clearly better
    with pytest.raises(ValueError, match="alternative"):
        paired_success_p(1, 1, 2, 0.1, alternative="two-sided")
    with pytest.raises(ValueError, match="at most n"):
        paired_success_p(3, 3, 5, 0.1, alternative="greater")


def _tied_null(rng: np.random.Generator, n: int, margin: float, loss: float, draws: int) -> np.ndarray:
    """Paired driving-score differences on the boundary of the null: 0 (tied) mostly, −``loss``
    with probability margin/loss, so the mean is exactly −margin."""
    return np.where(rng.random((draws, n)) < margin / loss, -loss, 0.0)


@pytest.mark.parametrize("margin,loss", [(0.10, 0.4), (0.10, 1.0), (0.05, 0.4)])
def test_the_driving_score_test_keeps_its_size_on_tied_differences_at_every_look(margin, loss):
    """Differences tied at 0 with a few large losses (what driving scores look like) on the boundary
    of the null: the test rejects at most alpha of the time even when any of three looks (20, 40,
    60 pairs) may reject at the full alpha. 4,000 draws tell 0.05 from 0.065 (three standard
    errors); the plug-in bootstrap it replaces rejected 0.08–0.13 of them at one look."""
    draws = _tied_null(np.random.default_rng(7), 60, margin, loss, 4000)
    rejected = [any(bounded_mean_p(d[:k], -margin, alternative="greater") <= ALPHA for k in (20, 40, 60))
                for d in draws]
    assert np.mean(rejected) <= ALPHA + 3 * np.sqrt(ALPHA * (1 - ALPHA) / len(draws)), np.mean(rejected)
    # the same draws sit on the boundary of the other side's null (Δ ≥ −margin) too
    rejected = [any(bounded_mean_p(d[:k], -margin, alternative="less") <= ALPHA for k in (20, 40, 60)) for d in draws]
    assert np.mean(rejected) <= ALPHA + 3 * np.sqrt(ALPHA * (1 - ALPHA) / len(draws)), np.mean(rejected)


def test_the_driving_score_test_has_the_power_a_valid_test_can_have():
    """n tied pairs are as likely as (1 − margin)^n under a null that loses the whole score now and
    then, so no valid test has p below that; the betting test comes close, and sees a clear loss."""
    assert bounded_mean_p([0.0] * 60, -0.1, alternative="greater") == pytest.approx(0.0034, abs=1e-4)
    assert 0.9 ** 40 < bounded_mean_p([0.0] * 40, -0.1, alternative="greater") < 2 * 0.9 ** 40
    worse = [-0.5, -0.4, -0.6, -0.45] * 5
    assert bounded_mean_p(worse, -0.1, alternative="less") < 0.01
    assert bounded_mean_p(worse, -0.1, alternative="greater") == 1.0
    noisy = np.clip(np.random.default_rng(1).normal(0.0, 0.3, 40), -1, 1)
    assert 0.01 < bounded_mean_p(noisy, 0.0, alternative="greater") <= 1.0
    assert bounded_mean_p([], -0.1, alternative="greater") == 1.0
    with pytest.raises(ValueError, match=r"outside \[-1, 1\]"):
        bounded_mean_p([0.2, 1.5], -0.1, alternative="greater")
    with pytest.raises(ValueError, match="alternative"):
        bounded_mean_p([0.0], -0.1, alternative="two-sided")


# -- a look's decisions --------------------------------------------------------------------------
def _row(ok: bool) -> dict:
    return {"success": ok, "metrics": {"driving_score": 1.0 if ok else 0.4}}


TIE, LOST = (_row(True), _row(True)), (_row(False), _row(True))


def _looks(batches: list[dict[str, list]], families: list[str], share: float = 0.5) -> list[list]:
    """Run ``decide_look`` over looks of the batches (pairs per family added at each look), as
    ``run_gate`` does; the cells (family ones, then pooled ones) after each look."""
    from orchestrator.gate import Cell, Superiority, _update_cell, decide_look, pooled_cells

    scenarios = ScenarioSuite.default()
    cells = [Cell(f, m, 0.10) for f in families for m in ("success", "driving_score")]
    pooled = pooled_cells(families, scenarios, TEN_POINTS, True)
    sup = Superiority(families=families)
    pairs: dict[str, list] = {f: [] for f in families}
    spent, out = 0.0, []
    for k, batch in enumerate(batches, 1):
        for f in families:
            pairs[f] += batch.get(f, [])
        increment = pocock_spending(k / len(batches), ALPHA) - spent
        spent += increment
        for c in cells:
            if not c.settled:
                _update_cell(c, pairs[c.family], ALPHA, 200)
        for c in pooled:
            if not c.settled:
                _update_cell(c, [p for f in c.members for p in pairs[f]], ALPHA, 200,
                             blocks=[pairs[f] for f in c.members])
        decide_look(cells, pooled, sup, increment, k, share)
        out.append([(c.name, c.decision, c.via) for c in cells + pooled])
    return out


def test_a_family_non_inferior_through_the_pooled_cell_is_still_tested_and_rejects_alone():
    """merge-ramp loses one of its first 40 pairs: at look 2 the pooled nominal success cell (80
    pairs) is shown non-inferior and merge-ramp's success cell is non-inferior via it. It keeps
    driving and being tested; when it loses 16 of its next 20 it is rejected on its own. (Before,
    a cell non-inferior via the pooled cell entered Holm with p 1 and never drove again: one
    nominal family 15 points worse was rejected in at most 0.3% of simulated gates.)"""
    families = ["highway-dense", "merge-ramp"]
    looks = _looks([{"highway-dense": [TIE] * 20, "merge-ramp": [LOST] + [TIE] * 19},
                    {"highway-dense": [TIE] * 20, "merge-ramp": [TIE] * 20},
                    {"highway-dense": [TIE] * 20, "merge-ramp": [LOST] * 16 + [TIE] * 4}], families)
    at2 = {name: (d, via) for name, d, via in looks[1]}
    assert at2["nominal/success"] == ("non-inferior", None)
    assert at2["merge-ramp/success"] == ("non-inferior", "nominal/success")
    at3 = {name: (d, via) for name, d, via in looks[2]}
    assert at3["merge-ramp/success"] == ("inferior", None)
    assert at3["highway-dense/success"] == ("non-inferior", None)  # shown on its own pairs by then


def test_the_pooled_rejection_share_is_given_in_advance():
    """A regression spread over both nominal families (each 10 losses in 60) shows inferior on the
    pooled cell, with its own share of the look's alpha; with no share it never can."""
    families = ["highway-dense", "merge-ramp"]
    lost = [LOST] * 4 + [TIE] * 16
    batch = {"highway-dense": lost, "merge-ramp": lost}
    pooled = {name: d for name, d, _ in _looks([batch] * 3, families, share=0.5)[-1]}
    assert pooled["nominal/success"] == "inferior"
    none = {name: d for name, d, _ in _looks([batch] * 3, families, share=0.0)[-1]}
    assert none["nominal/success"] != "inferior"


def test_every_round_gates_on_fresh_seeds():
    """The loop's round n starts its gate past every seed rounds 1 … n−1 could drive: the pairs'
    budget, or the floor's seeds when it has one."""
    from orchestrator.gate import round_seed_offset

    scenarios = ScenarioSuite.default()
    from orchestrator.bench import load_suite

    plain = load_suite(None, scenarios, ["gate.max_seeds=40"])
    assert [round_seed_offset(n, plain) for n in (1, 2, 3)] == [0, 40, 80]
    floor = load_suite(None, scenarios, ["gate.max_seeds=40", "gate.nominal_floor=0.99", "gate.floor_seeds=300"])
    assert [round_seed_offset(n, floor) for n in (1, 2)] == [0, 300]


def test_the_minimum_detectable_effect_is_what_a_simulation_of_the_exact_test_detects():
    """The success test's reported MDE (a normal approximation) against 400 simulated gates of the
    exact test: a regression of that size (failures nested) is rejected in about 80% of them, one of
    two thirds of it far less often. The driving-score MDE is found by simulation of the betting
    test; a fresh simulation with other draws agrees."""
    from orchestrator.stats import mde_mean, mde_success

    rng = np.random.default_rng(11)
    n, margin, level = 60, 0.10, 0.02
    mde = mde_success(n, 0.0, margin, level)
    assert margin < mde < 0.4
    for d, low, high in ((mde, 0.70, 0.92), (margin + (mde - margin) / 3, 0.0, 0.45)):
        draws = rng.multinomial(n, [0.0, d, 1.0 - d], size=400)
        hit = np.mean([paired_success_p(int(w), int(l), n, margin, alternative="less") <= level for w, l, _ in draws])
        assert low <= hit <= high, (d, hit)
    assert mde_success(300, 0.0, 0.02, 0.05) < mde_success(60, 0.0, 0.02, 0.05)  # more pairs see less
    assert mde_success(0, 0.0, 0.02, 0.05) == float("inf")

    cand, base = np.ones(60), np.ones(60)  # tied at a driving score of 1
    d = mde_mean(cand, base, margin, level, fail_score=0.4)
    share = d / 0.6  # failing a pair at 0.4 takes 0.6 off its score
    fails = rng.random((400, 60)) < share
    hit = np.mean([bounded_mean_p(np.where(f, -0.6, 0.0), -margin, alternative="less") <= level for f in fails])
    assert 0.70 <= hit <= 0.92, (d, hit)
    assert mde_mean(cand, base, 0.10, level, fail_score=0.95) == float("inf")  # failing costs too little to see


def test_the_pooled_driving_score_test_holds_its_size_when_families_differ():
    """Pooled over two families, the null is their average: one family tied at 0, the other losing
    0.4 half the time (average −0.1, the boundary at margin 0.1), interleaved one of each a round
    and bet on once a round, rejects at most alpha of 4,000 draws; and all ties in 80 pairs show
    more than 40 (each pair counts, where a mean per round would not)."""
    rng = np.random.default_rng(5)
    draws = 4000
    a = np.zeros((draws, 40))
    b = np.where(rng.random((draws, 40)) < 0.5, -0.4, 0.0)
    mixed = np.stack([a, b], axis=2).reshape(draws, 80)  # a0, b0, a1, b1, ...
    rejected = np.mean([bounded_mean_p(x, -0.1, alternative="greater", group=2) <= ALPHA for x in mixed])
    assert rejected <= ALPHA + 3 * np.sqrt(ALPHA * (1 - ALPHA) / draws), rejected
    assert bounded_mean_p([0.0] * 80, -0.1, alternative="greater", group=2) < 0.002
    assert bounded_mean_p([0.0] * 81, -0.1, alternative="greater", group=2) == bounded_mean_p(
        [0.0] * 80, -0.1, alternative="greater", group=2)  # past the last whole round: left out


def test_the_rejection_side_may_have_margins_of_its_own():
    """With ``gate.reject_margins`` at 0 a candidate is rejected once shown worse at all: 8 losses
    and no win in 100 pairs is inferior past 0, not past the 0.10 promotion margin; the promotion
    side keeps its margin. The report line says where it rejects."""
    from orchestrator.bench import load_suite
    from orchestrator.gate import Cell, Superiority, _update_cell, decide_look

    suite = load_suite(None, ScenarioSuite.default(), ["gate.reject_margins={success: 0.0, driving_score: 0.0}"])
    assert suite.gate.reject_margins.success == 0.0 and suite.gate.margins.success == 0.05
    pairs = [LOST] * 8 + [TIE] * 92
    strict, loose = Cell("merge-ramp", "success", 0.10, reject_margin=0.0), Cell("merge-ramp", "success", 0.10)
    for c in (strict, loose):
        _update_cell(c, pairs, ALPHA, 200)
        decide_look([c], [], Superiority(families=[]), ALPHA, 1)
    assert strict.decision == "inferior" and strict.p_inferior < 0.01
    assert loose.decision == "open" and loose.p_inferior > 0.5
    assert "rejected past 0" in strict.describe() and "rejected past" not in loose.describe()

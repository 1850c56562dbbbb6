"""Proposals over declared parameters and the variance-reduced estimates built on them: the
likelihood-ratio weights against exact small cases, unbiasedness against exact answers, and the
errors of fits and mixtures that have nothing to stand on."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from corevla.errors import BadInputError
from corevla.scenarios.params import Dist, Param, log_density
from corevla.scenarios.proposal import Marginal, Mixture, Proposal, fit_cem
from orchestrator.sampling import effective_sample_size, neyman_allocation, stratified_mean, weighted_mean

COIN = Param("coin", Dist.BERNOULLI, p=0.1)
LANE = Param("lane", Dist.INTEGER, 0, 3)
GAP = Param("gap", Dist.UNIFORM, 0.0, 10.0)
BOX = Param("box", Dist.UNIFORM, -6.0, 4.0, present=0.85)


def test_the_weights_of_a_defensive_mixture_are_exact_on_a_small_case():
    """One coin, true with probability 0.1; the proposal says 0.5; mixed with ε 0.2 the draws come
    true with probability 0.2·0.1 + 0.8·0.5 = 0.42, so a true draw weighs 0.1/0.42 and a false one
    0.9/0.58, and the weighted mean of any f is exactly its mean under the nominal."""
    q = Mixture((COIN,), Proposal((Marginal(COIN, probs=(0.5, 0.5)),)), epsilon=0.2)
    assert q.weight({"coin": True}) == pytest.approx(0.1 / 0.42, rel=1e-12)
    assert q.weight({"coin": False}) == pytest.approx(0.9 / 0.58, rel=1e-12)
    assert math.exp(q.log_q({"coin": True})) == pytest.approx(0.42, rel=1e-12)
    assert 0.42 * q.weight({"coin": True}) + 0.58 * q.weight({"coin": False}) == pytest.approx(1.0)
    assert max(q.weight({"coin": c}) for c in (True, False)) <= 1 / 0.2  # bounded by 1/ε


def test_the_mixture_draws_what_its_density_says_and_reweights_exactly():
    """A lane, a coin and an optional offset's presence: over every discrete value, Σ q·w·f is
    Σ p·f exactly, and 40,000 draws of the mixture fall as its density says."""
    box_present = Param("present", Dist.BERNOULLI, p=0.85)  # the optional parameter's coin, alone
    params = (LANE, COIN, box_present)
    g = Proposal((Marginal(LANE, probs=(0.7, 0.2, 0.1)), Marginal(COIN, probs=(0.3, 0.7)),
                  Marginal(box_present, probs=(0.5, 0.5))))
    q = Mixture(params, g, epsilon=0.25)
    support = [dict(zip(("lane", "coin", "present"), v)) for v in itertools.product(range(3), (False, True), (False, True))]

    def f(v: dict) -> float:
        return float(v["coin"] and v["lane"] == 2) + 0.5 * v["present"]

    exact = sum(math.exp(log_density(params, v)) * f(v) for v in support)
    reweighted = sum(math.exp(q.log_q(v)) * q.weight(v) * f(v) for v in support)
    assert reweighted == pytest.approx(exact, rel=1e-12)
    assert sum(math.exp(q.log_q(v)) for v in support) == pytest.approx(1.0, rel=1e-12)
    rng = np.random.default_rng(1)
    draws = [q.draw(rng) for _ in range(40_000)]
    for v in support:
        seen = sum(d == v for d in draws) / len(draws)
        want = math.exp(q.log_q(v))
        assert abs(seen - want) <= 4 * math.sqrt(want * (1 - want) / len(draws)) + 1e-4, (v, seen, want)


def test_a_cross_entropy_proposal_estimates_a_rare_failure_without_bias_and_with_less_variance():
    """Failures where the gap is under 1 m (10% of the nominal uniform on [0, 10)): a proposal
    fitted on 40 failed draws, mixed with the nominal, gives an estimate of the failure rate whose
    interval holds the exact 0.1 and whose standard error is below plain sampling's at the same n."""
    rng = np.random.default_rng(2)
    plain = [{"gap": GAP.draw(rng), "box": BOX.draw(rng)} for _ in range(400)]
    failed = [v for v in plain if v["gap"] < 1.0]
    g = fit_cem((GAP, BOX), failed)
    a, b = g.marginals[0].beta
    assert a / (a + b) < 0.35  # the proposal moved towards small gaps
    q = Mixture((GAP, BOX), g, epsilon=0.2)
    draws = [q.draw(rng) for _ in range(2000)]
    w = np.array([q.weight(v) for v in draws])
    y = np.array([float(v["gap"] < 1.0) for v in draws])
    est, se, lo, hi = weighted_mean(y, w)
    assert lo <= 0.1 <= hi and w.max() <= 1 / 0.2 + 1e-9
    assert se < math.sqrt(0.1 * 0.9 / len(draws))  # plain sampling's standard error at the same n
    assert weighted_mean(np.ones(len(w)), w)[0] == pytest.approx(1.0, abs=4 * w.std() / math.sqrt(len(w)))
    assert 0.2 * len(w) < effective_sample_size(w) < len(w)


def test_fits_and_mixtures_with_nothing_to_stand_on_are_refused():
    with pytest.raises(BadInputError, match="no failed episode"):
        fit_cem((GAP,), [])
    with pytest.raises(BadInputError, match="not all zero"):
        fit_cem((GAP,), [{"gap": 1.0}], weights=[0.0])
    with pytest.raises(BadInputError, match="epsilon 0: expected 0 < epsilon"):
        Mixture((GAP,), Proposal.nominal((GAP,)), epsilon=0.0)
    with pytest.raises(BadInputError, match="the family declares gap"):
        Mixture((GAP,), Proposal.nominal((COIN,)))
    q = Mixture((GAP,), Proposal.nominal((GAP,)), epsilon=0.5)
    assert q.weight({"gap": 12.0}) == 0.0  # outside the family: no weight
    with pytest.raises(ValueError, match="one weight per outcome"):
        weighted_mean([1.0, 0.0], [1.0])
    with pytest.raises(ValueError, match="non-negative"):
        weighted_mean([1.0], [-1.0])
    # a proposal that gives a discrete value no mass is still covered by the mixture's nominal part
    g = Proposal((Marginal(LANE, probs=(1.0, 0.0, 0.0)),))
    assert Mixture((LANE,), g, epsilon=0.1).weight({"lane": 2}) == pytest.approx(1 / 0.1)


def test_the_stratified_estimate_and_the_neyman_allocation():
    """Two strata of known weight: the estimate is Σ W ȳ, its variance Σ W² s²/n; the allocation
    follows W·σ, keeps a floor, and sums to the total."""
    est, se, lo, hi = stratified_mean([(0.9, [1.0] * 10), (0.1, [0.0, 1.0, 0.0, 1.0])])
    assert est == pytest.approx(0.9 + 0.1 * 0.5)
    assert se == pytest.approx(math.sqrt(0.01 * (1 / 3) / 4))
    with pytest.raises(ValueError, match="sum to 0.9"):
        stratified_mean([(0.5, [1.0]), (0.4, [1.0])])
    with pytest.raises(ValueError, match="has no draw"):
        stratified_mean([(0.5, [1.0]), (0.5, [])])
    alloc = neyman_allocation([0.95, 0.05], [0.05, 0.5], 100)
    assert sum(alloc) == 100 and alloc[1] > 30  # the rare, variable stratum gets far more than 5%
    assert neyman_allocation([0.5, 0.5], [0.0, 0.0], 10) == [5, 5]
    with pytest.raises(ValueError, match="cannot give"):
        neyman_allocation([0.5, 0.5], [0.1, 0.1], 3)

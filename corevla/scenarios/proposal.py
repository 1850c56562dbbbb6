"""Proposals over a family's declared parameters, for rare-event evaluation.

A family's nominal distribution p is its declared parameters (:mod:`corevla.scenarios.params`).
A **proposal** g draws the same parameters from other distributions, concentrated where
failures happen: a scaled Beta on each uniform parameter, a categorical on each discrete one.
It is fitted by the cross-entropy method (:func:`fit_cem`; Rubinstein, and O'Kelly et al.,
"Scalable End-to-End Autonomous Vehicle Testing via Rare-event Simulation", NeurIPS 2018) on
parameters where policies failed.

What the gate draws from is the **defensive mixture** q = ε·p + (1 − ε)·g (Hesterberg, 1995,
:class:`Mixture`): the likelihood ratio p/q is at most 1/ε wherever p is positive, so an
estimate stays bounded where the candidate fails somewhere the proposal did not look.
Expectations under p are estimated from draws of q weighted by p/q (:meth:`Mixture.weight`).

Example:
    >>> import numpy as np
    >>> from corevla.scenarios.params import Dist, Param
    >>> params = (Param("gap", Dist.UNIFORM, 0.0, 10.0),)
    >>> q = Mixture(params, Proposal.nominal(params), epsilon=0.5)
    >>> round(q.weight({"gap": 3.0}), 6)  # the proposal is the nominal: weight 1
    1.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from scipy import stats

from corevla.errors import BadInputError
from corevla.scenarios.params import Dist, Param, log_density


@dataclass(frozen=True)
class Marginal:
    """The proposal of one parameter: ``beta`` (a, b) on [low, high] for a uniform one, ``probs``
    over its values (integers low…high−1, the choice's values, or False/True) for a discrete one,
    and ``present`` for an optional one."""

    param: Param
    beta: tuple[float, float] | None = None
    probs: tuple[float, ...] | None = None
    present: float | None = None

    def _support(self) -> list[Any]:
        p = self.param
        if p.dist is Dist.INTEGER:
            return list(range(int(p.low), int(p.high)))
        if p.dist is Dist.CHOICE:
            return list(p.values)
        return [False, True]

    def draw(self, rng: np.random.Generator) -> Any:
        p = self.param
        if p.present is not None and not rng.random() < self.present:
            return None
        if p.dist is Dist.UNIFORM:
            a, b = self.beta
            return round(float(p.low + (p.high - p.low) * rng.beta(a, b)), p.decimals)
        support = self._support()
        return support[int(rng.choice(len(support), p=np.asarray(self.probs)))]

    def log_density(self, value: Any) -> float:
        p = self.param
        lp = 0.0
        if p.present is not None:
            if value is None:
                return math.log1p(-self.present) if self.present < 1 else -math.inf
            lp = math.log(self.present) if self.present > 0 else -math.inf
        elif value is None:
            return -math.inf
        if p.dist is Dist.UNIFORM:
            # a rounded value stands for its rounding step: at an end, the step's inner half
            edge = 0.25 * 10.0 ** -p.decimals / (p.high - p.low)
            z = min(max((float(value) - p.low) / (p.high - p.low), edge), 1.0 - edge)
            a, b = self.beta
            return lp + float(stats.beta.logpdf(z, a, b)) - math.log(p.high - p.low)
        support = self._support()
        if value not in support:
            return -math.inf
        q = self.probs[support.index(value)]
        return lp + math.log(q) if q > 0 else -math.inf


@dataclass(frozen=True)
class Proposal:
    """A product of :class:`Marginal` s, one per declared parameter, in declaration order."""

    marginals: tuple[Marginal, ...]

    @classmethod
    def nominal(cls, params: Sequence[Param]) -> Proposal:
        """The nominal distribution written as a proposal (Beta(1, 1) is the uniform)."""
        out = []
        for p in params:
            present = p.present
            if p.dist is Dist.UNIFORM:
                out.append(Marginal(p, beta=(1.0, 1.0), present=present))
            elif p.dist is Dist.BERNOULLI:
                out.append(Marginal(p, probs=(1.0 - p.p, p.p), present=present))
            else:
                k = int(p.high - p.low) if p.dist is Dist.INTEGER else len(p.values)
                out.append(Marginal(p, probs=tuple([1.0 / k] * k), present=present))
        return cls(tuple(out))

    @property
    def params(self) -> tuple[Param, ...]:
        return tuple(m.param for m in self.marginals)

    def draw(self, rng: np.random.Generator) -> dict[str, Any]:
        return {m.param.name: m.draw(rng) for m in self.marginals}

    def log_density(self, values: dict[str, Any]) -> float:
        return float(sum(m.log_density(values[m.param.name]) for m in self.marginals))

    def to_json(self) -> list[dict[str, Any]]:
        return [{"name": m.param.name, "beta": list(m.beta) if m.beta else None,
                 "probs": list(m.probs) if m.probs else None, "present": m.present} for m in self.marginals]


@dataclass(frozen=True)
class Mixture:
    """The defensive mixture q = ε·p + (1 − ε)·g of the nominal distribution p of ``params`` and
    the proposal g: what the gate draws from. Its likelihood ratio p/q is at most 1/ε."""

    params: tuple[Param, ...]
    proposal: Proposal
    epsilon: float = 0.2
    _names: tuple[str, ...] = field(init=False, repr=False, default=())

    def __post_init__(self) -> None:
        if not 0.0 < self.epsilon <= 1.0:
            raise BadInputError(f"defensive mixture: epsilon {self.epsilon:g}: expected 0 < epsilon ≤ 1 (at 0 the "
                                f"weights are unbounded where the proposal has no mass)")
        names = tuple(p.name for p in self.params)
        if names != tuple(p.name for p in self.proposal.params):
            raise BadInputError(f"defensive mixture: the proposal draws {', '.join(m.param.name for m in self.proposal.marginals)}; "
                                f"the family declares {', '.join(names)}")
        object.__setattr__(self, "_names", names)

    def draw(self, rng: np.random.Generator) -> dict[str, Any]:
        """One draw of q: from the nominal with probability ε, else from the proposal."""
        if rng.random() < self.epsilon:
            return {p.name: p.draw(rng) for p in self.params}
        return self.proposal.draw(rng)

    def log_q(self, values: dict[str, Any]) -> float:
        lp, lg = log_density(self.params, values), self.proposal.log_density(values)
        parts = [math.log(self.epsilon) + lp] + ([math.log1p(-self.epsilon) + lg] if self.epsilon < 1 else [])
        top = max(parts)
        if not math.isfinite(top):
            return top
        return top + math.log(sum(math.exp(x - top) for x in parts))

    def weight(self, values: dict[str, Any]) -> float:
        """The likelihood ratio p/q of a draw: at most 1/ε; 0 where p is 0 (outside the family)."""
        lp = log_density(self.params, values)
        if lp == -math.inf:
            return 0.0
        return math.exp(lp - self.log_q(values))


def fit_cem(params: Sequence[Param], values: Sequence[dict[str, Any]], weights: Sequence[float] | None = None, *,
            smoothing: float = 0.3, min_concentration: float = 2.0) -> Proposal:
    """The cross-entropy method's proposal from the parameters of failed episodes (``values``,
    each weighted by its likelihood ratio when they were drawn from an earlier proposal): a Beta
    matched to each uniform parameter's weighted mean and variance, a categorical of the weighted
    frequencies of each discrete one, each moved ``smoothing`` of the way back to the nominal's so
    that no value loses all of its mass. ``min_concentration`` (a + b) keeps a Beta from
    collapsing on a few failures, and a, b ≥ 1 keep its density bounded.

    A fit with no failure, or weights that sum to zero, has no support to stand on: a
    :class:`~corevla.errors.BadInputError` says so (fall back to plain seeds)."""
    if not values:
        raise BadInputError("cross-entropy fit: no failed episode to fit the proposal on; drive plain seeds instead")
    w = np.ones(len(values)) if weights is None else np.asarray(weights, dtype=float)
    if len(w) != len(values) or np.any(~np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise BadInputError(f"cross-entropy fit: the weights must be finite, non-negative and not all zero "
                            f"(got {len(w)} for {len(values)} draws, sum {float(np.nansum(w)):g})")
    if not 0.0 < smoothing <= 1.0:
        raise BadInputError(f"cross-entropy fit: smoothing {smoothing:g}: expected 0 < smoothing ≤ 1")
    w = w / w.sum()
    nominal = Proposal.nominal(params)
    out = []
    for m0 in nominal.marginals:
        p = m0.param
        xs = [v.get(p.name) for v in values]
        present = None
        if p.present is not None:
            here = float(sum(wi for wi, x in zip(w, xs) if x is not None))
            present = smoothing * p.present + (1 - smoothing) * here
        keep = [(wi, x) for wi, x in zip(w, xs) if x is not None]
        if not keep:
            out.append(Marginal(p, beta=m0.beta, probs=m0.probs, present=present))
            continue
        ww = np.array([k[0] for k in keep])
        ww = ww / ww.sum()
        if p.dist is Dist.UNIFORM:
            z = np.clip((np.array([float(k[1]) for k in keep]) - p.low) / (p.high - p.low), 1e-3, 1 - 1e-3)
            mean = float(ww @ z)
            var = float(ww @ (z - mean) ** 2)
            # the moments smoothed towards the uniform's (mean 1/2, variance 1/12), then a Beta of them
            mean_s = smoothing * 0.5 + (1 - smoothing) * mean
            var_s = smoothing / 12 + (1 - smoothing) * var
            conc = max(mean_s * (1 - mean_s) / max(var_s, 1e-6) - 1.0, min_concentration)
            # a, b ≥ 1: a bounded density, so no draw at an end of the range weighs nothing
            out.append(Marginal(p, beta=(max(mean_s * conc, 1.0), max((1 - mean_s) * conc, 1.0)), present=present))
        else:
            support = m0._support()
            freq = np.array([sum(wi for wi, x in zip(ww, [k[1] for k in keep]) if x == s) for s in support])
            probs = smoothing * np.asarray(m0.probs) + (1 - smoothing) * freq
            out.append(Marginal(p, probs=tuple(float(x) for x in probs / probs.sum()), present=present))
    return Proposal(tuple(out))

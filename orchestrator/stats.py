"""The statistics of the benchmark and the gate: pure functions of counts and samples.

- :func:`wilson`: the Wilson score interval of a rate.
- :func:`bootstrap_mean`: the mean of a sample and its bootstrap interval (scipy's BCa; the
  percentile interval when BCa cannot be computed, e.g. for a constant sample).
- :func:`paired_success_p`: the exact unconditional p-value (Suissa–Shuster style) of a
  one-sided hypothesis on the difference of two paired success rates, from the discordant
  pairs: the supremum over the nuisance discordance rate of the tail probability, so its size
  holds whatever the discordance rate is.
- :func:`paired_mean_p`: the p-value of a one-sided hypothesis on a mean paired difference,
  from the paired bootstrap's standard error.
- :func:`floor_p`, :func:`floor_failures_allowed`, :func:`floor_min_episodes`: the exact
  binomial test that a success rate is at least an absolute floor, and what it takes to pass.
- :func:`holm`: Holm's step-down rejections at a family-wise error rate.
- :func:`pocock_spending`, :func:`obf_spending`: the Lan–DeMets Pocock-type and
  O'Brien–Fleming-type alpha-spending functions (:data:`SPENDING` by name).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from scipy import stats

from corevla.config import floor_min_episodes  # the config checks a floor with it, before any episode


def wilson(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of ``successes / n`` (``(0, 1)`` when ``n`` is 0)."""
    if n <= 0:
        return 0.0, 1.0
    z = stats.norm.ppf(0.5 + confidence / 2)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def bootstrap_mean(x: Sequence[float], confidence: float = 0.95, *, resamples: int = 2000,
                   seed: int = 0) -> tuple[float, float, float]:
    """(mean, low, high) of ``x`` with a bootstrap interval (BCa; percentile when BCa fails)."""
    a = np.asarray([v for v in x if v is not None], dtype=float)
    if len(a) == 0:
        return math.nan, math.nan, math.nan
    mean = float(a.mean())
    if len(a) == 1 or np.all(a == a[0]):
        return mean, mean, mean
    rng = np.random.default_rng(seed)
    for method in ("BCa", "percentile"):
        try:
            res = stats.bootstrap((a,), np.mean, confidence_level=confidence, n_resamples=resamples, method=method,
                                  random_state=rng, vectorized=True)
        except (ValueError, FloatingPointError):
            continue
        lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
        if math.isfinite(lo) and math.isfinite(hi):
            return mean, lo, hi
    return mean, mean, mean


def _statistic(w: np.ndarray, l: np.ndarray, n: int, margin: float) -> np.ndarray:
    """(W − L + n·margin) / √(W + L): evidence for Δ > −margin, scaled by the discordant pairs
    (Suissa and Shuster's statistic for margin 0)."""
    return (w - l + n * margin) / np.sqrt(np.maximum(w + l, 1))


def _tail(n: int, p_win: float, p_loss: float, t_obs: float, margin: float, upper: bool) -> float:
    """P(T ≥ t_obs) (``upper``) or P(T ≤ t_obs) for (W, L, rest) ~ Multinomial(n; p_win, p_loss, ·)."""
    w = np.arange(n + 1)
    r = 0.0 if p_win >= 1 else min(1.0, p_loss / (1 - p_win))
    # joint[w, l] = P(W = w) P(L = l | W = w), with L | W ~ Bin(n − w, r)
    joint = stats.binom.pmf(w, n, p_win)[:, None] * stats.binom.pmf(w[None, :], (n - w)[:, None], r)
    t = _statistic(w[:, None], w[None, :], n, margin)
    eps = 1e-9  # ties count as at least as extreme
    return float(joint[(t >= t_obs - eps) if upper else (t <= t_obs + eps)].sum())


def paired_success_p(wins: int, losses: int, n: int, margin: float, *, alternative: str, grid: int = 120) -> float:
    """The exact unconditional p-value of a one-sided hypothesis on Δ = p_cand − p_base.

    ``wins``: pairs the candidate succeeded and the baseline failed; ``losses``: the reverse;
    ``n``: all pairs. ``alternative="greater"`` tests H0: Δ ≤ −margin against Δ > −margin
    (non-inferiority; ``margin`` 0: superiority); ``"less"`` tests H0: Δ ≥ −margin against
    Δ < −margin (worse than the margin allows). The statistic is
    T = (W − L + n·margin) / √(W + L); the p-value is the largest tail probability of T over
    every discordance rate on the boundary Δ = −margin, so the test keeps its size whatever
    that rate is (an exact unconditional test after Suissa and Shuster, 1985).

    Example:
        >>> round(paired_success_p(0, 0, 60, 0.10, alternative="greater"), 4)  # 60 identical pairs
        0.0018
    """
    if n <= 0:
        return 1.0
    if alternative not in ("greater", "less"):
        raise ValueError(f"alternative {alternative!r}: expected 'greater' or 'less'")
    t_obs = float(_statistic(np.array(wins), np.array(losses), n, margin))
    d = -float(margin)  # the boundary: p_win − p_loss = d
    lo, hi = max(0.0, -d), (1.0 - d) / 2.0  # p_loss keeps both probabilities in [0, 1], their sum ≤ 1
    best = 0.0
    for p_loss in np.linspace(lo, hi, grid):
        p_win = max(p_loss + d, 0.0)
        best = max(best, _tail(n, p_win, p_loss, t_obs, margin, upper=alternative == "greater"))
    return min(1.0, best)


def paired_mean_p(diffs: Sequence[float], threshold: float, *, alternative: str, resamples: int = 2000,
                  seed: int = 0) -> float:
    """The p-value of a one-sided hypothesis on the mean of paired differences, from a paired
    bootstrap of the mean: the bootstrap's standard error and the normal tail.

    ``alternative="greater"``: H0: mean ≤ threshold; ``"less"``: H0: mean ≥ threshold. The normal
    tail keeps the p-value continuous, so the small levels a sequential look spends can be
    reached with a few thousand resamples (a count of resamples could not go below 1/resamples).
    Differences that are all equal have no spread: the p-value is then 0 or 1.
    """
    d = np.asarray(diffs, dtype=float)
    if len(d) == 0:
        return 1.0
    if alternative not in ("greater", "less"):
        raise ValueError(f"alternative {alternative!r}: expected 'greater' or 'less'")
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), size=(resamples, len(d)))].mean(axis=1)
    se, mean = float(means.std(ddof=1)), float(d.mean())
    gap = mean - threshold if alternative == "greater" else threshold - mean
    if se == 0.0:
        return 0.0 if gap > 0 else 1.0
    return float(stats.norm.sf(gap / se))


def floor_p(successes: int, n: int, floor: float) -> float:
    """The exact binomial p-value of H0: p < ``floor`` against p ≥ ``floor``, from ``successes``
    in ``n`` independent episodes: P(X ≥ successes) for X ~ Bin(n, floor), the largest it gets
    over H0.

    Example:
        >>> round(floor_p(299, 299, 0.99), 4)  # 299 episodes, none failed
        0.0495
    """
    if n <= 0:
        return 1.0
    return float(stats.binom.sf(successes - 1, n, floor))


def floor_failures_allowed(n: int, floor: float, alpha: float) -> int:
    """The most failures in ``n`` episodes with which the floor is still shown at ``alpha``
    (−1: not even none; see :func:`floor_min_episodes`)."""
    if n < floor_min_episodes(floor, alpha):
        return -1
    # floor_p(n − f, n) grows with f: the largest f with p ≤ alpha
    f = int(stats.binom.ppf(alpha, n, 1.0 - floor))  # a first guess near the quantile, then step
    while f >= 0 and floor_p(n - f, n, floor) > alpha:
        f -= 1
    while f + 1 <= n and floor_p(n - f - 1, n, floor) <= alpha:
        f += 1
    return f


def holm(pvalues: Sequence[float], alpha: float) -> list[bool]:
    """Holm's step-down procedure: which hypotheses are rejected at family-wise error ``alpha``."""
    order = np.argsort(pvalues, kind="stable")
    m = len(pvalues)
    out = [False] * m
    for rank, i in enumerate(order):
        if pvalues[i] <= alpha / (m - rank):
            out[i] = True
        else:
            break
    return out


def pocock_spending(t: float, alpha: float) -> float:
    """The alpha spent by information fraction ``t`` ∈ [0, 1] (Lan–DeMets, Pocock type):
    ``alpha · ln(1 + (e − 1) t)``; more of it early than O'Brien–Fleming, so clear cases stop sooner."""
    if t <= 0:
        return 0.0
    return float(alpha * math.log(1.0 + (math.e - 1.0) * min(t, 1.0)))


SPENDING = {}  # filled below: name -> function


def obf_spending(t: float, alpha: float) -> float:
    """The alpha spent by information fraction ``t`` ∈ [0, 1] (Lan–DeMets, O'Brien–Fleming
    type, one-sided): ``2 (1 − Φ(z_{1−α/2} / √t))``; 0 at t = 0 and ``alpha`` at t = 1."""
    if t <= 0:
        return 0.0
    t = min(t, 1.0)
    return float(2.0 * (1.0 - stats.norm.cdf(stats.norm.ppf(1.0 - alpha / 2.0) / math.sqrt(t))))


SPENDING.update({"pocock": pocock_spending, "obrien-fleming": obf_spending})

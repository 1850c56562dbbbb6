"""The statistics of the benchmark and the gate: pure functions of counts and samples.

- :func:`wilson`: the Wilson score interval of a rate.
- :func:`bootstrap_mean`: the mean of a sample and its bootstrap interval (scipy's BCa; the
  percentile interval when BCa cannot be computed, e.g. for a constant sample).
- :func:`paired_success_p`: the exact unconditional p-value of a one-sided hypothesis on the
  difference of two paired success rates, the outcomes ordered by Tango's score statistic
  (:func:`tango_z`): the supremum over the nuisance discordance rate of the tail probability,
  so its size holds whatever the discordance rate is.
- :func:`bounded_mean_p`: an anytime-valid p-value of a one-sided hypothesis on the mean of
  bounded values (paired differences of driving scores), by betting (Waudby-Smith and Ramdas).
- :func:`mde_success`, :func:`mde_mean`: the minimum detectable effect of each rejection test
  (the smallest regression it sees with 80% power at a level).
- :func:`floor_p`, :func:`floor_failures_allowed`, :func:`floor_min_episodes`: the exact
  binomial test that a success rate is at least an absolute floor, and what it takes to pass.
- :func:`holm`: Holm's step-down rejections at a family-wise error rate.
- :func:`pocock_spending`, :func:`obf_spending`: the Lan–DeMets Pocock-type and
  O'Brien–Fleming-type alpha-spending functions (:data:`SPENDING` by name).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any, Sequence

import numpy as np
from scipy import optimize, stats
from scipy.special import gammaln, xlogy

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


def tango_z(wins: Any, losses: Any, n: int, delta0: float) -> np.ndarray:
    """Tango's score statistic for H0: Δ = ``delta0`` on ``n`` paired binary outcomes (Tango, 1998).

    Δ = p_win − p_loss, ``wins``/``losses`` the discordant pairs either way. The variance is the
    one under the null: with q̃ the restricted maximum-likelihood estimate of p_loss given
    p_win = q̃ + δ0, Var(W − L) = n (2q̃ + δ0 − δ0²), so Z = (W − L − nδ0) / √(n (2q̃ + δ0 − δ0²)).
    Wins raise Z (the Suissa–Shuster statistic, divided by the observed discordance, gave them
    nothing). Where the null variance is 0 (δ0 = 0 and no discordant pair), Z is 0.
    """
    w, l = np.asarray(wins, dtype=float), np.asarray(losses, dtype=float)
    var = null_variance(w, l, n, delta0)
    num = w - l - n * delta0
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(var > 1e-12, num / np.sqrt(np.maximum(var, 1e-300)), np.sign(num) * np.inf)
    return np.where((var <= 1e-12) & (num == 0), 0.0, z)


def null_variance(wins: Any, losses: Any, n: int, delta0: float) -> np.ndarray:
    """Var(W − L) under H0: Δ = ``delta0``, at the restricted maximum-likelihood estimate of
    p_loss from ``wins`` and ``losses`` (Tango's closed form): n (2q̃ + δ0 − δ0²)."""
    w, l = np.asarray(wins, dtype=float), np.asarray(losses, dtype=float)
    a = 2.0 * n
    b = -w - l + (2.0 * n - w + l) * delta0
    c = -l * delta0 * (1.0 - delta0)
    q = (-b + np.sqrt(np.maximum(b * b - 4.0 * a * c, 0.0))) / (2.0 * a)
    return n * (2.0 * q + delta0 - delta0 * delta0)


@lru_cache(maxsize=16)
def _outcomes(n: int, delta0: float) -> tuple[np.ndarray, ...]:
    """Every outcome (W, L, rest) of ``n`` pairs: counts, log multinomial coefficients, Tango's Z."""
    w, l = np.meshgrid(np.arange(n + 1, dtype=float), np.arange(n + 1, dtype=float), indexing="ij")
    keep = (w + l) <= n
    w, l = w[keep], l[keep]
    r = n - w - l
    logc = gammaln(n + 1) - gammaln(w + 1) - gammaln(l + 1) - gammaln(r + 1)
    return w, l, r, logc, tango_z(w, l, n, delta0)


def multinomial_mass(p_loss: float, delta0: float, w: np.ndarray, l: np.ndarray, r: np.ndarray,
                     logc: np.ndarray) -> np.ndarray:
    """P(W = w, L = l) under p_win = ``p_loss`` + ``delta0`` (0 · log 0 taken as 0)."""
    p_win = max(p_loss + delta0, 0.0)
    p_rest = max(1.0 - p_win - p_loss, 0.0)
    return np.exp(logc + xlogy(w, p_win) + xlogy(l, p_loss) + xlogy(r, p_rest))


def paired_success_p(wins: int, losses: int, n: int, margin: float, *, alternative: str,
                     grid: int | None = None) -> float:
    """The exact unconditional p-value of a one-sided hypothesis on Δ = p_cand − p_base.

    ``wins``: pairs the candidate succeeded and the baseline failed; ``losses``: the reverse;
    ``n``: all pairs. ``alternative="greater"`` tests H0: Δ ≤ −margin against Δ > −margin
    (non-inferiority; ``margin`` 0: superiority); ``"less"`` tests H0: Δ ≥ −margin against
    Δ < −margin (worse than the margin allows). The outcomes are ordered by Tango's score
    statistic (:func:`tango_z`); the p-value is the largest tail probability over every
    discordance rate on the boundary Δ = −margin (Suissa and Shuster, 1985), found on a
    ``grid`` (default max(64, n/2) points: the tail of a discrete statistic has many local
    maxima) and refined around its largest ones (a 120-point grid alone understated it by half
    at 300 pairs), so the test keeps its size whatever that rate is.

    Example:
        >>> round(paired_success_p(0, 0, 60, 0.10, alternative="greater"), 4)  # 60 identical pairs
        0.0069
        >>> paired_success_p(3, 0, 60, 0.10, alternative="greater") < 0.0069  # wins are evidence
        True
    """
    if n <= 0:
        return 1.0
    if alternative not in ("greater", "less"):
        raise ValueError(f"alternative {alternative!r}: expected 'greater' or 'less'")
    if not (wins >= 0 and losses >= 0 and wins + losses <= n):
        raise ValueError(f"{wins} wins and {losses} losses in {n} pairs: expected counts ≥ 0 that sum to at most n")
    d0 = -float(margin)
    w, l, r, logc, z = _outcomes(int(n), d0)
    z_obs = float(tango_z(wins, losses, n, d0))
    eps = 1e-9  # ties count as at least as extreme
    tail = (z >= z_obs - eps) if alternative == "greater" else (z <= z_obs + eps)
    w, l, r, logc = w[tail], l[tail], r[tail], logc[tail]

    def mass(q: float) -> float:
        return float(multinomial_mass(q, d0, w, l, r, logc).sum())

    lo, hi = max(0.0, -d0), (1.0 - d0) / 2.0  # p_loss keeps both probabilities in [0, 1], their sum ≤ 1
    grid = grid or max(64, n // 2)
    qs = np.linspace(lo, hi, grid)
    vals = np.array([mass(q) for q in qs])
    best = float(vals.max())
    peaks = [i for i in range(grid) if vals[i] >= vals[max(i - 1, 0)] and vals[i] >= vals[min(i + 1, grid - 1)]]
    for i in sorted(peaks, key=lambda i: -vals[i])[:4]:
        res = optimize.minimize_scalar(lambda q: -mass(q), bounds=(qs[max(i - 1, 0)], qs[min(i + 1, grid - 1)]),
                                       method="bounded", options={"xatol": 1e-9})
        best = max(best, -float(res.fun))
    return min(1.0, best)


def bounded_mean_p(x: Sequence[float], threshold: float, *, alternative: str, low: float = -1.0,
                   high: float = 1.0, cap: float = 0.9, prior_var: float = 0.05, group: int = 1) -> float:
    """An anytime-valid p-value of a one-sided hypothesis on the mean of values in [low, high].

    ``alternative="greater"``: H0: mean ≤ threshold; ``"less"``: H0: mean ≥ threshold. The
    test bets against H0 (Waudby-Smith and Ramdas, "Estimating means of bounded random
    variables by betting", JRSS-B 2023): with the values scaled to u ∈ [0, 1] and the
    threshold to m, the wealth K_t = ∏ (1 + λ_i (u_i − m)) is a non-negative supermartingale
    under H0 whatever the distribution, ties included, for any bet λ_i ∈ [0, 1/m) fixed before
    u_i is seen. Ville's inequality gives P(sup_t K_t ≥ 1/α) ≤ α, so p = 1 / K_n, the wealth
    after all n values, is valid at every look of a sequential design (it is the wealth at a
    time fixed in advance, not its running maximum, so it says what the data say now). Half the
    capital follows aGRAPA's bets (λ = (μ̂ − m) / (σ̂² + (μ̂ − m)²), clipped to [0, ``cap``/m],
    from the earlier values and a prior pseudo-observation at 1/2 with variance ``prior_var``),
    half the largest constant bet ``cap``/m, which loses nothing on ties and sees a rare one-sided
    effect sooner (a 2-point loss on 300 pairs: power 0.15 against aGRAPA's 0.08 alone, in
    simulation); the mean of two test supermartingales is one. The bets order the values only,
    never the validity.

    ``group`` > 1 (several families pooled, their values interleaved: one of each family per
    round, in a fixed order): one bet per round, from the rounds before it. Then the null is the
    families' average, not each family's: a round's factors multiply to at most
    (1 + λ·mean gap)^group ≤ 1 by the inequality of arithmetic and geometric means, whatever each
    family's own mean. Values past the last whole round are left out.

    The plug-in bootstrap it replaces rejected a true boundary null 7–15% of the time at a
    nominal 5% on differences tied at 0 with a few large losses, and returned 0 on a sample
    with no spread. No valid test can do much better on ties: n differences all 0 are as likely
    as (1 − margin)^n under a null that loses the whole score now and then.

    Example:
        >>> round(bounded_mean_p([0.0] * 60, -0.1, alternative="greater"), 4)  # 60 tied pairs
        0.0034
    """
    if alternative not in ("greater", "less"):
        raise ValueError(f"alternative {alternative!r}: expected 'greater' or 'less'")
    if not high > low:
        raise ValueError(f"bounds [{low}, {high}]: expected low < high")
    a = np.asarray(list(x), dtype=float)
    if len(a) and (np.any(~np.isfinite(a)) or a.min() < low - 1e-9 or a.max() > high + 1e-9):
        raise ValueError(f"values outside [{low:g}, {high:g}] (min {a.min():g}, max {a.max():g})")
    u = np.clip((a - low) / (high - low), 0.0, 1.0)
    m = (threshold - low) / (high - low)
    if alternative == "less":
        u, m = 1.0 - u, 1.0 - m
    if m <= 0.0:
        return 1.0  # H0: mean ≤ a value at or below the lower bound holds only at that bound: nothing to bet on
    if group < 1:
        raise ValueError(f"group {group}: expected at least 1")
    u = u[:len(u) // group * group]
    if m >= 1.0 or len(u) == 0:
        return 1.0
    t = np.arange(len(u), dtype=float)
    before = np.concatenate([[0.0], np.cumsum(u)[:-1]])
    mu = (0.5 + before) / (t + 1)  # the predictable mean of the values before u_t
    sq = np.concatenate([[0.0], np.cumsum((u - mu) ** 2)[:-1]])
    var = (prior_var + sq) / (t + 1)
    start = (np.arange(len(u)) // group) * group  # each value bets what the first value of its round bet
    gap = (mu - m)[start]
    lam = np.clip(gap / (var[start] + gap * gap), 0.0, cap / m)
    # half the capital on these bets, half on the largest constant one (which loses nothing on ties
    # and gains on every step past the threshold: a rare, one-sided effect is seen sooner); a mean
    # of test supermartingales is one
    adaptive = float(np.log1p(lam * (u - m)).sum())
    constant = float(np.log1p((cap / m) * (u - m)).sum())
    top = max(adaptive, constant)
    log_wealth = top + math.log(0.5 * math.exp(adaptive - top) + 0.5 * math.exp(constant - top))
    return float(min(1.0, math.exp(-max(0.0, log_wealth))))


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


def mde_success(n: int, win_rate: float, margin: float, level: float, power: float = 0.8) -> float:
    """The minimum detectable effect of the paired success test's rejection side: the smallest
    regression d (the candidate d worse, absolute) that H0: Δ ≥ −margin is rejected for with
    probability ``power`` at ``level``, on ``n`` pairs (``math.inf``: none up to a total loss).

    The regression keeps the candidate's wins (``win_rate``, its observed share of pairs) and adds
    losses: p_win = w, p_loss = w + d. Power is that of Tango's statistic under the normal
    approximation, the null variance at the boundary from the restricted estimate on the
    expected counts (Nam, 1997); :func:`paired_success_p` is exact, so this approximates the
    test the gate runs (a test of this module checks it against a simulation of the exact test).

    Example:
        >>> round(mde_success(300, 0.0, 0.02, 0.05), 3)  # 300 pairs, failures nested
        0.045
    """
    if n <= 0:
        return math.inf
    za, zb = stats.norm.ppf(1 - level), stats.norm.ppf(power)

    def detected(d: float) -> bool:
        if 2 * win_rate + d > 1:
            return False
        v1 = n * ((2 * win_rate + d) - d * d)  # Var(W − L) under the regression
        v0 = float(null_variance(n * win_rate, n * (win_rate + d), n, -margin))  # at the boundary Δ = −margin
        # rejected when Z = (W − L + n·margin) / √v0 ≤ −z_a, and E[W − L] = −n·d
        return n * (d - margin) - za * math.sqrt(max(v0, 0.0)) >= zb * math.sqrt(max(v1, 1e-300))

    hi = 1.0 - 2 * win_rate
    if hi <= margin or not detected(hi):
        return math.inf
    lo = margin
    for _ in range(50):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if detected(mid) else (mid, hi)
    return hi


def mde_mean(candidate: Sequence[float], baseline: Sequence[float], margin: float, level: float, *,
             power: float = 0.8, fail_score: float | None = None, draws: int = 400, seed: int = 0) -> float:
    """The minimum detectable effect of the driving-score test's rejection side
    (:func:`bounded_mean_p`, H0: Δ ≥ −margin), by simulation on the cell's own pairs: the pairs
    resampled, and a regression of size d made by failing the candidate on a random share of
    them (its score lowered to ``fail_score``, by default the mean score of the failed
    episodes in the pairs, 0.4 with none), the share chosen so that the mean falls by d.
    ``math.inf`` when even failing every pair does not reach the power."""
    c, b = np.asarray(candidate, dtype=float), np.asarray(baseline, dtype=float)
    n = len(c)
    if n == 0:
        return math.inf
    fail = 0.4 if fail_score is None else fail_score
    room = np.maximum(c - fail, 0.0)  # what failing each pair takes off the candidate's score
    if room.mean() <= margin:
        return math.inf
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(draws, n))
    u = rng.random((draws, n))

    def power_at(d: float) -> float:
        share = min(1.0, d / room.mean())
        cand = np.where(u < share, np.minimum(c[idx], fail), c[idx])
        diffs = cand - b[idx]
        return float(np.mean([bounded_mean_p(x, -margin, alternative="less") <= level for x in diffs]))

    if power_at(float(room.mean())) < power:
        return math.inf
    lo, hi = margin, float(room.mean())
    for _ in range(12):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if power_at(mid) >= power else (mid, hi)
    return hi

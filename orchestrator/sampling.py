"""Variance-reduced estimates for the gate: importance sampling and stratification.

Pure functions of outcomes and weights:

- :func:`effective_sample_size`: Kish's (Σw)² / Σw² of likelihood-ratio weights; below a floor
  the importance-sampled estimate is not to be trusted and the gate falls back to plain seeds.
- :func:`weighted_mean`: the unbiased importance-sampling estimate of a mean under the nominal
  distribution, E_p[y] = E_q[w·y], from draws of a proposal q with weights w = p/q, and its
  standard error; for a paired difference pass y = candidate − baseline on the same draws.
- :func:`stratified_mean`: the stratified estimate Σ W_h ȳ_h over strata of known weight W_h
  (for example the seeds where the champion's census failed, and the rest), and its standard error.
- :func:`neyman_allocation`: how many draws each stratum gets for the least variance at a total
  (n_h ∝ W_h σ_h; Neyman, 1934), with a floor per stratum.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from scipy import stats


def effective_sample_size(weights: Sequence[float]) -> float:
    """Kish's effective sample size (Σw)² / Σw² (n for equal weights, 1 when one weight dominates)."""
    w = np.asarray(weights, dtype=float)
    if len(w) == 0 or not np.any(w > 0):
        return 0.0
    return float(w.sum() ** 2 / (w * w).sum())


def weighted_mean(y: Sequence[float], weights: Sequence[float], confidence: float = 0.95) -> tuple[float, float, float, float]:
    """(estimate, standard error, low, high) of E_p[y] from draws of q with weights w = p/q:
    the mean of w·y (unbiased, not self-normalised) and a normal interval."""
    a, w = np.asarray(y, dtype=float), np.asarray(weights, dtype=float)
    if len(a) != len(w):
        raise ValueError(f"{len(a)} outcomes and {len(w)} weights: expected one weight per outcome")
    if len(a) == 0:
        return math.nan, math.nan, math.nan, math.nan
    if np.any(w < 0) or np.any(~np.isfinite(w)):
        raise ValueError("likelihood-ratio weights must be finite and non-negative")
    z = a * w
    est = float(z.mean())
    se = float(z.std(ddof=1) / math.sqrt(len(z))) if len(z) > 1 else math.inf
    half = float(stats.norm.ppf(0.5 + confidence / 2)) * se
    return est, se, est - half, est + half


def stratified_mean(strata: Sequence[tuple[float, Sequence[float]]],
                    confidence: float = 0.95) -> tuple[float, float, float, float]:
    """(estimate, standard error, low, high) of a mean from strata of known weight: ``strata`` is
    (W_h, outcomes of the stratum's draws), the W_h summing to 1. Σ W_h ȳ_h is unbiased whatever
    the allocation; its variance is Σ W_h² s_h² / n_h (a stratum with one draw has no spread
    estimate: its variance is taken as the largest a value in [0, 1] can have, 1/4)."""
    total = sum(W for W, _ in strata)
    if not math.isclose(total, 1.0, abs_tol=1e-9):
        raise ValueError(f"stratum weights sum to {total:g}: expected 1")
    est, var = 0.0, 0.0
    for W, ys in strata:
        if W == 0:
            continue
        a = np.asarray(ys, dtype=float)
        if len(a) == 0:
            raise ValueError(f"a stratum of weight {W:g} has no draw: it cannot be estimated")
        est += W * float(a.mean())
        s2 = float(a.var(ddof=1)) if len(a) > 1 else 0.25
        var += W * W * s2 / len(a)
    se = math.sqrt(var)
    half = float(stats.norm.ppf(0.5 + confidence / 2)) * se
    return est, se, est - half, est + half


def neyman_allocation(weights: Sequence[float], sds: Sequence[float], n: int, floor: int = 2) -> list[int]:
    """Draws per stratum for a total of ``n``: proportional to W_h σ_h (the least variance of the
    stratified mean), at least ``floor`` each, summing to ``n`` exactly."""
    W, s = np.asarray(weights, dtype=float), np.asarray(sds, dtype=float)
    if len(W) != len(s) or n < floor * len(W):
        raise ValueError(f"{n} draws cannot give {len(W)} strata {floor} each")
    raw = W * s
    if raw.sum() <= 0:
        raw = W.copy()
    alloc = np.full(len(W), floor, dtype=int)
    rest = n - alloc.sum()
    share = raw / raw.sum() * rest
    alloc += np.floor(share).astype(int)
    for i in np.argsort(-(share - np.floor(share)))[: n - alloc.sum()]:  # largest remainders
        alloc[i] += 1
    return [int(x) for x in alloc]

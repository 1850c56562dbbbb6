"""The gate's census cells: a nominal family judged against a champion whose every seed is known.

The champion only changes on promotion, so its episodes need driving once, not at every gate.
The **census** is the baseline's episode on each of the first ``gate.census.seeds`` seeds of a
nominal family's seed set (and the lineage root's, when the gate checks drift), cached under
``<workdir>/census`` by the policy's content hash. On that finite population, the seeds split
into two strata of exactly known size:

- **enumerated** (U): every seed where a reference (the baseline, or the root) failed, was
  flagged by a detector, or scored below ``gate.census.score_below``. The candidate drives all of
  them, at the first look, so this stratum's part of the difference is known without error;
- **sampled** (A): the rest, where every reference passed cleanly. The candidate drives seeds
  drawn uniformly, with replacement, ``gate.census.sample_seeds`` per family over the looks, in
  an order drawn afresh each round from the gate's seed offset.

With N seeds, N_A of them sampled, Δ = candidate − reference over the population is
(Σ_U d + N_A · m_A) / N, where m_A is the candidate's mean difference on A. The enumerated sum is
a constant, so each hypothesis about Δ is one about m_A alone with a shifted threshold, tested on
the n draws from A as a one-sample problem:

- success: on A the reference always passed, so m_A = −f_A, f_A the candidate's failure rate
  there, and the draws' failures are Binomial(n, f_A) exactly. Non-inferior when H0:
  f_A ≥ (Σ_U d + δN) / N_A is rejected (the binomial's lower tail), inferior when H0:
  f_A ≤ (Σ_U d + δ_r N) / N_A is (its upper tail). A threshold outside [0, 1] decides exactly;
- driving score: the differences lie in [−1, 1] and the test by betting
  (:func:`orchestrator.stats.bounded_mean_p`) takes the shifted threshold.

Why it sees more: the paired design spends two episodes per pair and most pairs are ties; here
the baseline is never driven again, the seeds it failed are enumerated instead of sampled, and a
failure of the candidate on A is a loss with certainty, so the exact binomial test against a
near-zero failure rate needs a few episodes where the Tango statistic over pairs needs hundreds.

What it claims: the cells are about the census population (the first N seeds of the seed set),
not the whole distribution; its difference from the whole has a standard error of about
sqrt(q / N) for a discordance q (about a point at N = 300, q = 0.03), which is why N should be large and
the census is cached. The p-values are valid at every look (the binomial's at a look fixed in
advance, the bet's at any), so the gate's spending over looks and Holm within a look apply
unchanged: the cells are :class:`orchestrator.gate.Cell` objects like the paired ones.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from corevla.episode.evaluate import PolicyRef
from orchestrator.stats import bounded_mean_p

CENSUS_FORMAT = 1


def policy_hash(ref: PolicyRef) -> str:
    """The content hash of what a policy reference drives: its name, spec, weights and perturbation."""
    h = hashlib.sha256()
    h.update(json.dumps([ref.name, ref.spec, ref.faster], sort_keys=True, default=str).encode())
    h.update(ref.weights or b"")
    return h.hexdigest()


@dataclass
class Census:
    """One reference's episodes on one family's census seeds (in seed order)."""

    family: str
    seeds: list[int]
    success: list[bool]
    score: list[float]
    flagged: list[bool]

    def clean(self, score_below: float) -> np.ndarray:
        """Where this reference passed, unflagged, at a score of at least ``score_below``."""
        return (np.asarray(self.success, bool) & ~np.asarray(self.flagged, bool)
                & (np.asarray(self.score, float) >= score_below))

    @classmethod
    def of_rows(cls, family: str, rows: list[dict]) -> Census:
        return cls(family, [int(r["seed"]) for r in rows], [bool(r["success"]) for r in rows],
                   [float(r["metrics"]["driving_score"]) for r in rows], [bool(r["flagged"]) for r in rows])


def census_key(ref: PolicyRef, family: str, seeds: list[int], detectors: dict, extra: Any = None) -> str:
    """The cache key of a census: the policy's content hash, the family, its seeds, the detectors."""
    doc = [CENSUS_FORMAT, policy_hash(ref), family, seeds, detectors, extra]
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:32]


class CensusCache:
    """Censuses on disk, one JSON file per (policy, family, seeds, detectors); a file that does not
    read back whole is driven again, never trusted."""

    def __init__(self, root: Path | None) -> None:
        self.root = None if root is None else Path(root)

    def get(self, key: str) -> Census | None:
        if self.root is None:
            return None
        path = self.root / f"{key}.json"
        try:
            doc = json.loads(path.read_text())
            return Census(doc["family"], doc["seeds"], doc["success"], doc["score"], doc["flagged"])
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def put(self, key: str, census: Census) -> None:
        if self.root is None:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.root / f".{key}.tmp"
        tmp.write_text(json.dumps(census.__dict__))
        tmp.replace(self.root / f"{key}.json")


@dataclass
class Strata:
    """One family's split of its census seeds: the enumerated ones and the sampled ones' draws."""

    family: str
    seeds: list[int]  # the census population, in seed order
    enumerated: list[int]  # indexes into seeds
    sampled: list[int]  # indexes into seeds (the stratum A)
    draws: list[int]  # indexes into seeds, the sampling order (with replacement), sample_seeds long

    @property
    def weight_enumerated(self) -> float:
        return len(self.enumerated) / len(self.seeds)


def stratify(family: str, references: list[Census], score_below: float, sample_seeds: int, offset: int) -> Strata:
    """Split the census population by every reference's outcome; draw A's order from ``offset``."""
    seeds = references[0].seeds
    for r in references[1:]:
        if r.seeds != seeds:
            raise ValueError(f"{family}: censuses of different seeds cannot be stratified together")
    clean = np.ones(len(seeds), bool)
    for r in references:
        clean &= r.clean(score_below)
    sampled = [int(i) for i in np.flatnonzero(clean)]
    enumerated = [int(i) for i in np.flatnonzero(~clean)]
    salt = int.from_bytes(hashlib.sha256(f"census/{family}".encode()).digest()[:4], "little")
    rng = np.random.default_rng([salt, int(offset)])
    draws = [sampled[int(i)] for i in rng.integers(0, len(sampled), size=sample_seeds)] if sampled else []
    return Strata(family, seeds, enumerated, sampled, draws)


def _success_p(fails: int, n: int, threshold: float, alternative: str) -> float:
    """p of H0 on the failure rate f of n Bernoulli draws with ``fails`` failures: ``"less"``
    (non-inferior) H0: f ≥ threshold; ``"greater"`` (inferior) H0: f ≤ threshold."""
    if alternative == "less":
        if threshold > 1.0:
            return 0.0
        if threshold <= 0.0:
            return 1.0
        return float(stats.binom.cdf(fails, n, threshold)) if n else 1.0
    if threshold < 0.0:
        return 0.0
    if threshold >= 1.0:
        return 1.0
    return float(stats.binom.sf(fails - 1, n, threshold)) if n else 1.0


def _mean_p(diffs: list[float], threshold: float, alternative: str) -> float:
    """p of H0 on the mean m of differences in [−1, 1]: ``"greater"`` H0: m ≤ threshold;
    ``"less"`` H0: m ≥ threshold (a threshold outside the bounds decides exactly)."""
    if alternative == "greater":
        if threshold < -1.0:
            return 0.0
        if threshold >= 1.0:
            return 1.0
    else:
        if threshold > 1.0:
            return 0.0
        if threshold <= -1.0:
            return 1.0
    return bounded_mean_p(diffs, threshold, alternative=alternative) if diffs else 1.0


def update_census_cell(cell: Any, strata: Strata, reference: Census, candidate: dict[int, dict], draws: int,
                       alpha: float) -> None:
    """Means, effect, interval and the two p-values of a census cell (an
    :class:`orchestrator.gate.Cell`) from the candidate's rows by seed index: every enumerated
    seed and the first ``draws`` draws of A."""
    n_all, n_a = len(strata.seeds), len(strata.sampled)
    metric = cell.metric
    ref = np.asarray(reference.success if metric == "success" else reference.score, float)

    def value(i: int) -> float:
        row = candidate[i]
        return float(row["success"]) if metric == "success" else float(row["metrics"][metric])

    sum_u = sum(value(i) - ref[i] for i in strata.enumerated)
    d_a = [value(i) - ref[i] for i in strata.draws[:draws]]
    n = len(d_a)
    mean_a = float(np.mean(d_a)) if n else 0.0
    cell.n = len(strata.enumerated) + n
    cell.baseline = float(ref.mean())
    cell.delta = (sum_u + n_a * mean_a) / n_all
    cell.candidate = cell.baseline + cell.delta
    se = (n_a / n_all) * (float(np.std(d_a, ddof=1)) / math.sqrt(n) if n > 1 else 0.0)
    z = float(stats.norm.ppf(1 - alpha))
    cell.low, cell.high = cell.delta - z * se, cell.delta + z * se
    if n_a == 0:  # everything enumerated: the difference is known
        cell.p_noninferior = 0.0 if cell.delta > -cell.margin else 1.0
        cell.p_inferior = 0.0 if cell.delta < -cell.reject_at else 1.0
        return
    ni = (-cell.margin * n_all - sum_u) / n_a  # H0 of non-inferiority: m_A ≤ ni
    inf = (-cell.reject_at * n_all - sum_u) / n_a  # H0 of the rejection side: m_A ≥ inf
    if metric == "success":  # m_A = −f_A: the candidate's failures on A
        fails = sum(v < 0 for v in d_a)
        cell.p_noninferior = _success_p(fails, n, -ni, "less")
        cell.p_inferior = _success_p(fails, n, -inf, "greater")
    else:
        cell.p_noninferior = _mean_p(d_a, ni, "greater")
        cell.p_inferior = _mean_p(d_a, inf, "less")


def census_mde(cell: Any, strata: Strata, reference: Census, candidate: dict[int, dict], draws: int,
               level: float, power: float = 0.8) -> float:
    """The smallest regression (population units) the census cell's rejection test sees with
    ``power`` at ``level`` on ``draws`` draws of A, the enumerated stratum as observed: exact for
    success (the binomial's critical count and its power), the A-share of a failure-rate rise
    through the binomial for the driving score too (a lost episode costs its score), so both
    read in points of the population."""
    n_all, n_a = len(strata.seeds), len(strata.sampled)
    if n_a == 0 or draws == 0:
        return math.inf
    ref = np.asarray(reference.success if cell.metric == "success" else reference.score, float)
    val = (lambda i: float(candidate[i]["success"])) if cell.metric == "success" else (
        lambda i: float(candidate[i]["metrics"][cell.metric]))
    sum_u = sum(val(i) - ref[i] for i in strata.enumerated)
    f0 = (cell.reject_at * n_all + sum_u) / n_a  # the largest failure rate on A the null allows
    if cell.metric != "success":
        # a failure on A costs the reference's mean clean score there (what a lost episode loses)
        cost = float(np.mean(ref[strata.sampled])) or 1.0
        f0 = f0 / cost
    if f0 >= 1.0:
        return math.inf
    f0 = max(f0, 0.0)
    crit = int(stats.binom.isf(level, draws, f0)) + 1 if f0 > 0 else 1  # smallest count with sf ≤ level
    while crit > 0 and stats.binom.sf(crit - 2, draws, f0) <= level:
        crit -= 1
    if crit > draws:
        return math.inf
    lo, hi = f0, 1.0
    if stats.binom.sf(crit - 1, draws, hi) < power:
        return math.inf
    for _ in range(40):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if stats.binom.sf(crit - 1, draws, mid) >= power else (mid, hi)
    cost = 1.0 if cell.metric == "success" else float(np.mean(ref[strata.sampled])) or 1.0
    return hi * cost * n_a / n_all - sum_u / n_all


def prepare(pool: Any, families: list[str], seeds_of: dict[str, list[int]], references: dict[str, PolicyRef],
            cache: CensusCache, detectors: dict, *, score_below: float, sample_seeds: int, offset: int,
            extra: Any = None, say: Any = None, progress: Any = None
            ) -> tuple[dict[str, dict[str, Census]], dict[str, Strata], list[tuple[str, dict]], int]:
    """Each reference's census of each family (from the cache, else driven now and cached) and the
    families' strata. ``references`` maps the pool's policy names (baseline, root) to their refs.
    Returns (censuses by family and name, strata by family, the (name, row) of every episode
    driven, their count)."""
    found: dict[str, dict[str, Census]] = {f: {} for f in families}
    keys: dict[tuple[str, str], str] = {}
    tasks: list[tuple[str, str, int]] = []
    for f in families:
        for name, ref in references.items():
            keys[f, name] = key = census_key(ref, f, seeds_of[f], detectors, extra)
            hit = cache.get(key)
            if hit is not None and hit.seeds == seeds_of[f]:
                found[f][name] = hit
            else:
                tasks += [(name, f, s) for s in seeds_of[f]]
    driven: list[tuple[str, dict]] = []
    if tasks:
        if say:
            say(f"census: {len(tasks)} episodes ({', '.join(sorted({n for n, _, _ in tasks}))} on "
                f"{', '.join(sorted({f for _, f, _ in tasks}))}; cached for the next gate)")
        rows = pool.run(tasks, progress=(lambda d, t: progress("census", d, t)) if progress else None)
        by: dict[tuple[str, str], list[dict]] = {}
        for (name, f, _), row in zip(tasks, rows):
            by.setdefault((name, f), []).append(row)
            driven.append((name, row))
        for (name, f), rs in by.items():
            found[f][name] = c = Census.of_rows(f, rs)
            cache.put(keys[f, name], c)
    strata = {f: stratify(f, [found[f][n] for n in references], score_below, sample_seeds, offset) for f in families}
    return found, strata, driven, len(tasks)


def look_indexes(strata: Strata, look: int, per_look: int, total: int, driven: dict[int, dict]) -> list[int]:
    """The seed indexes the candidate drives at ``look`` (1-based): the enumerated stratum at the
    first, then this look's share of the draws, less those already driven."""
    want = (list(strata.enumerated) if look == 1 else []) + strata.draws[(look - 1) * per_look:min(look * per_look, total)]
    return sorted({i for i in want if i not in driven})


def describe(strata: Strata, draws: int) -> dict[str, Any]:
    """What the report says of one family's census design."""
    return {"seeds": len(strata.seeds), "enumerated": len(strata.enumerated), "sampled": len(strata.sampled),
            "draws": draws, "distinct_draws": len(set(strata.draws[:draws]))}

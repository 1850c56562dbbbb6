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
from typing import Any, Callable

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
        self._write(f"{key}.json", census.__dict__)
        if self.root is not None:
            (self.root / f"{key}.partial").unlink(missing_ok=True)

    def put_partial(self, key: str, seeds: list[int], rows: dict[int, dict]) -> None:
        """Keep a policy's episodes on some census seeds (by index; a candidate's at its gate), so
        that its census, if it is promoted, drives only the rest."""
        if self.root is None or not rows or (self.root / f"{key}.json").is_file():
            return
        known = self.partial(key, seeds)
        known.update({int(i): (bool(r["success"]), float(r["metrics"]["driving_score"]), bool(r["flagged"]))
                      for i, r in rows.items()})
        self._write(f"{key}.partial", {"seeds": seeds, "rows": {str(i): list(v) for i, v in known.items()}})

    def partial(self, key: str, seeds: list[int]) -> dict[int, tuple[bool, float, bool]]:
        """The episodes :meth:`put_partial` kept for ``key`` (none when they are of other seeds or unreadable)."""
        if self.root is None:
            return {}
        try:
            doc = json.loads((self.root / f"{key}.partial").read_text())
            if doc["seeds"] != seeds:
                return {}
            out = {int(i): (bool(v[0]), float(v[1]), bool(v[2])) for i, v in doc["rows"].items()}
            return {i: v for i, v in out.items() if 0 <= i < len(seeds)}
        except (OSError, ValueError, KeyError, TypeError, IndexError):
            return {}

    def get_importance(self, key: str) -> Importance | None:
        """The importance design fitted on a set of censuses (None: not fitted, or unreadable)."""
        if self.root is None:
            return None
        try:
            return Importance(**json.loads((self.root / f"{key}.importance").read_text()))
        except (OSError, ValueError, TypeError):
            return None

    def put_importance(self, key: str, imp: Importance) -> None:
        self._write(f"{key}.importance", imp.__dict__)

    def _write(self, name: str, doc: Any) -> None:
        if self.root is None:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.root / f".{name}.tmp"
        tmp.write_text(json.dumps(doc))
        tmp.replace(self.root / name)


@dataclass
class Importance:
    """The importance design of one family's sampled stratum A (see :func:`fit_importance`).

    ``probs`` are the selection probabilities of A's seeds (in the order of ``Strata.sampled``):
    π_i = ε/N_A + (1 − ε)·r_i/Σr, with r_i = g(θ_i)/p(θ_i) the proposal's density ratio at the
    seed's declared parameters θ_i. A draw of seed i weighs w_i = 1/(N_A·π_i) ≤ 1/ε, and
    E_π[w·d] = Σ π_i d_i/(N_A π_i) = m_A: the weighted mean of the draws is unbiased for A's mean
    (Hansen and Hurwitz, 1943), whatever the proposal."""

    family: str
    used: bool
    why: str
    fitted_on: int = 0
    gain: float = 0.0  # held-out concentration of the references' failures against uniform draws
    ess_fraction: float = 0.0  # the draws' effective sample size per draw, 1 / E_π[w²]
    epsilon: float = 1.0
    probs: list[float] | None = None
    proposal: list[dict] | None = None

    def describe(self) -> dict[str, Any]:
        return {"used": self.used, "why": self.why, "fitted_on": self.fitted_on, "gain": round(self.gain, 4),
                "ess_fraction": round(self.ess_fraction, 4), "epsilon": self.epsilon}


def selection_probs(ratios: np.ndarray, epsilon: float) -> np.ndarray:
    """π_i = ε/N + (1 − ε)·r_i/Σr over a finite population (uniform where every ratio is 0)."""
    r = np.asarray(ratios, float)
    n = len(r)
    if n == 0:
        return r
    if not np.all(np.isfinite(r)) or np.any(r < 0):
        raise ValueError("density ratios must be finite and non-negative")
    share = r / r.sum() if r.sum() > 0 else np.full(n, 1.0 / n)
    return epsilon / n + (1.0 - epsilon) * share


def fit_importance(family: str, params: list | None, values: list[dict] | None, references: list[Census],
                   sampled: list[int], settings: Any) -> Importance:
    """The proposal of A's draws: the cross-entropy fit (:func:`corevla.scenarios.proposal.fit_cem`)
    of the declared parameters of the census seeds where a reference failed, mixed with the
    nominal (``settings.epsilon``). Used only where it is expected to pay: its **gain**, the
    concentration of the failures it was not fitted on (two halves, each fitted on the other),
    Σ_{held-out} π / (|held-out| / N) over the whole census, at least ``settings.min_gain``
    (a failure rate's variance shrinks about that much), and its effective sample size at least
    ``settings.min_ess`` of the draws. Otherwise A is drawn uniformly, and ``why`` says why."""
    from corevla.scenarios.params import log_density
    from corevla.scenarios.proposal import fit_cem

    eps = float(settings.epsilon)
    if not settings.enabled:
        return Importance(family, False, "off (gate.census.importance.enabled)")
    if not params or values is None:
        return Importance(family, False, "the family declares no parameters to fit a proposal on")
    failed = np.zeros(len(values), bool)
    for r in references:
        failed |= ~np.asarray(r.success, bool)
    fi = [int(i) for i in np.flatnonzero(failed)]
    if len(fi) < settings.min_failures:
        return Importance(family, False, f"{len(fi)} census failure(s): fewer than the {settings.min_failures} a "
                                         "proposal is fitted on", fitted_on=len(fi), epsilon=eps)

    def fit(on: list[int]) -> tuple[Any, np.ndarray]:  # the proposal g and r = g/p at every census seed
        g = fit_cem(params, [values[i] for i in on])
        return g, np.array([math.exp(g.log_density(v) - log_density(params, v)) for v in values])

    halves = (fi[0::2], fi[1::2])
    gains = []
    for fit_on, held in (halves, halves[::-1]):
        pi = selection_probs(fit(fit_on)[1], eps)
        gains.append(float(pi[held].sum() / (len(held) / len(values))))
    gain = float(np.mean(gains))
    q, r_all = fit(fi)
    probs = selection_probs(r_all[sampled], eps) if sampled else np.array([])
    n_a = len(sampled)
    ess = float(1.0 / np.sum(1.0 / (n_a * n_a * probs))) if n_a else 0.0
    used = gain >= settings.min_gain and ess >= settings.min_ess
    why = (f"gain ×{gain:.2f} (held-out failures), effective sample size {ess:.0%} of the draws"
           + ("" if used else f": below gate.census.importance.{'min_gain' if gain < settings.min_gain else 'min_ess'}"
              "; drawn uniformly"))
    return Importance(family, used, why, fitted_on=len(fi), gain=gain, ess_fraction=ess, epsilon=eps,
                      probs=[float(x) for x in probs] if used else None, proposal=q.to_json())


@dataclass
class Strata:
    """One family's split of its census seeds: the enumerated ones and the sampled ones' draws."""

    family: str
    seeds: list[int]  # the census population, in seed order
    enumerated: list[int]  # indexes into seeds
    sampled: list[int]  # indexes into seeds (the stratum A)
    draws: list[int]  # indexes into seeds, the sampling order (with replacement), sample_seeds long
    weights: dict[int, float] | None = None  # importance: a draw's weight by seed index (None: uniform draws)
    importance: Importance | None = None

    @property
    def weight_enumerated(self) -> float:
        return len(self.enumerated) / len(self.seeds)


def stratify(family: str, references: list[Census], score_below: float, sample_seeds: int, offset: int,
             importance: Callable[[list[int]], Importance] | None = None) -> Strata:
    """Split the census population by every reference's outcome; draw A's order from ``offset``
    (uniformly, or from the importance design ``importance(sampled)`` returns when it is used)."""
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
    imp = importance(sampled) if importance is not None and sampled else None
    if imp is not None and imp.used:
        probs = np.asarray(imp.probs, float)
        picks = rng.choice(len(sampled), size=sample_seeds, p=probs / probs.sum())
        draws = [sampled[int(i)] for i in picks]
        weights = {sampled[j]: float(1.0 / (len(sampled) * probs[j])) for j in range(len(sampled))}
        return Strata(family, seeds, enumerated, sampled, draws, weights, imp)
    draws = [sampled[int(i)] for i in rng.integers(0, len(sampled), size=sample_seeds)] if sampled else []
    return Strata(family, seeds, enumerated, sampled, draws, None, imp)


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


def _mean_p(diffs: list[float], threshold: float, alternative: str, low: float = -1.0, high: float = 1.0) -> float:
    """p of H0 on the mean m of differences in [low, high]: ``"greater"`` H0: m ≤ threshold;
    ``"less"`` H0: m ≥ threshold (a threshold at or outside the bounds decides exactly)."""
    if alternative == "greater":
        if threshold < low:
            return 0.0
        if threshold >= high:
            return 1.0
    else:
        if threshold > high:
            return 0.0
        if threshold <= low:
            return 1.0
    return bounded_mean_p(diffs, threshold, alternative=alternative, low=low, high=high) if diffs else 1.0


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
    w = strata.weights
    # importance draws: each difference times its weight 1/(N_A π_i), whose mean is unbiased for m_A
    d_a = [(value(i) - ref[i]) * (w[i] if w is not None else 1.0) for i in strata.draws[:draws]]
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
    if w is not None:  # the bet, on bounds known before drawing: w_i·(0 − ref_i) ≤ w·d ≤ w_i·(1 − ref_i)
        low = -max(w[i] * ref[i] for i in strata.sampled)
        high = max(w[i] * (1.0 - ref[i]) for i in strata.sampled)
        if high - low <= 0:  # nothing can differ
            high = low + 1e-12
        cell.p_noninferior = _mean_p(d_a, ni, "greater", low, high)
        cell.p_inferior = _mean_p(d_a, inf, "less", low, high)
    elif metric == "success":  # m_A = −f_A: the candidate's failures on A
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
    cost = 1.0 if cell.metric == "success" else float(np.mean(ref[strata.sampled])) or 1.0
    if strata.weights is not None:  # importance draws: a normal approximation, the rise spread evenly over A
        ess = strata.importance.ess_fraction if strata.importance else 1.0
        z = float(stats.norm.isf(level) + stats.norm.ppf(power))
        lo, hi = f0, 1.0
        if (hi - f0) < z * math.sqrt(max(hi / ess - hi * hi, 0.0) / draws):
            return math.inf
        for _ in range(40):
            mid = (lo + hi) / 2
            seen = (mid - f0) >= z * math.sqrt(max(mid / ess - mid * mid, 1e-12) / draws)
            lo, hi = (lo, mid) if seen else (mid, hi)
        return hi * cost * n_a / n_all - sum_u / n_all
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
    return hi * cost * n_a / n_all - sum_u / n_all


def prepare(pool: Any, families: list[str], seeds_of: dict[str, list[int]], references: dict[str, PolicyRef],
            cache: CensusCache, detectors: dict, *, score_below: float, sample_seeds: int, offset: int,
            extra: Any = None, say: Any = None, progress: Any = None, importance: Any = None,
            scenarios: Any = None
            ) -> tuple[dict[str, dict[str, Census]], dict[str, Strata], list[tuple[str, dict]], int]:
    """Each reference's census of each family (from the cache, else driven now and cached) and the
    families' strata. ``references`` maps the pool's policy names (baseline, root) to their refs.
    With ``importance`` (:class:`~orchestrator.bench.ImportanceSettings`) and ``scenarios`` (the
    scenario suite), each family's sampled stratum gets its importance design
    (:func:`fit_importance`, stored beside the censuses it was fitted on).
    Returns (censuses by family and name, strata by family, the (name, row) of every episode
    driven, their count)."""
    found: dict[str, dict[str, Census]] = {f: {} for f in families}
    keys: dict[tuple[str, str], str] = {}
    tasks: list[tuple[str, str, int]] = []
    known: dict[tuple[str, str], dict[int, tuple[bool, float, bool]]] = {}
    for f in families:
        for name, ref in references.items():
            keys[f, name] = key = census_key(ref, f, seeds_of[f], detectors, extra)
            hit = cache.get(key)
            if hit is not None and hit.seeds == seeds_of[f]:
                found[f][name] = hit
            else:  # what its gate as a candidate drove is known; the rest is driven now
                known[f, name] = part = cache.partial(key, seeds_of[f])
                tasks += [(name, f, s) for i, s in enumerate(seeds_of[f]) if i not in part]
    driven: list[tuple[str, dict]] = []
    if known:
        if say and tasks:
            reused = sum(len(v) for v in known.values())
            say(f"census: {len(tasks)} episodes ({', '.join(sorted({n for n, _, _ in tasks}))} on "
                f"{', '.join(sorted({f for _, f, _ in tasks}))}"
                + (f"; {reused} known from the policy's own gate" if reused else "") + "; cached for the next gate)")
        rows = pool.run(tasks, progress=(lambda d, t: progress("census", d, t)) if progress else None) if tasks else []
        by: dict[tuple[str, str], dict[int, tuple[bool, float, bool]]] = {k: dict(v) for k, v in known.items()}
        index = {(f, s): i for f in families for i, s in enumerate(seeds_of[f])}
        for (name, f, s), row in zip(tasks, rows):
            by[f, name][index[f, s]] = (bool(row["success"]), float(row["metrics"]["driving_score"]),
                                        bool(row["flagged"]))
            driven.append((name, row))
        for (f, name), got in by.items():
            order = [got[i] for i in range(len(seeds_of[f]))]
            found[f][name] = c = Census(f, list(seeds_of[f]), [o[0] for o in order], [o[1] for o in order],
                                        [o[2] for o in order])
            cache.put(keys[f, name], c)
    def design(f: str) -> Callable[[list[int]], Importance] | None:
        if importance is None or scenarios is None:
            return None
        key = hashlib.sha256(json.dumps([sorted(keys[f, n] for n in references), importance.model_dump(mode="json"),
                                         score_below]).encode()).hexdigest()[:32]

        def fitted(sampled: list[int]) -> Importance:
            hit = cache.get_importance(key)
            if hit is not None:
                return hit
            fam = scenarios.get(f)
            params = fam.parameters()
            values = None
            if params:
                from corevla.scenarios.params import draw

                values = [draw(params, fam._rng(int(s))) for s in seeds_of[f]]
            imp = fit_importance(f, params, values, [found[f][n] for n in references], sampled, importance)
            cache.put_importance(key, imp)
            return imp

        return fitted

    strata = {f: stratify(f, [found[f][n] for n in references], score_below, sample_seeds, offset, design(f))
              for f in families}
    return found, strata, driven, len(tasks)


def look_indexes(strata: Strata, look: int, per_look: int, total: int, driven: dict[int, dict]) -> list[int]:
    """The seed indexes the candidate drives at ``look`` (1-based): the enumerated stratum at the
    first, then this look's share of the draws, less those already driven."""
    want = (list(strata.enumerated) if look == 1 else []) + strata.draws[(look - 1) * per_look:min(look * per_look, total)]
    return sorted({i for i in want if i not in driven})


def describe(strata: Strata, draws: int) -> dict[str, Any]:
    """What the report says of one family's census design."""
    return {"seeds": len(strata.seeds), "enumerated": len(strata.enumerated), "sampled": len(strata.sampled),
            "draws": draws, "distinct_draws": len(set(strata.draws[:draws])),
            **({"importance": strata.importance.describe()} if strata.importance is not None else {})}

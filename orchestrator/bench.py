"""The closed-loop benchmark: a suite of (family, seed) episodes, scored as Bench2Drive does.

A **suite** (:class:`Suite`, a YAML file; the default is ``configs/suite.yaml``, whose values
are the defaults of the model) names the families, the seed set, the seeds per family, and the
gate's settings (margins, error rate, looks, budget). Unknown families, seed sets and budgets
larger than a seed set are refused before any episode runs.

Every episode is scored by :mod:`corevla.episode.metrics` (success, route completion,
infractions and their penalties, driving score, efficiency, comfort, minimum time to
collision); :func:`aggregate` sums them up per family, per kind of family and overall, with
Wilson intervals for rates and bootstrap intervals for means.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import pydantic
import yaml
from pydantic import BaseModel, ConfigDict, Field

from corevla.config import CorevlaConfig
from corevla.episode.evaluate import EpisodePool, PolicyRef
from corevla.errors import BadInputError, ConfigError
from corevla.policy.builtin import BUILTIN_POLICIES, REGISTRY_PREFIX
from corevla.registry_api import Registry, VersionRecord, load_policy
from corevla.scenarios.suite import FamilyKind, ScenarioSuite
from orchestrator.stats import bootstrap_mean, wilson

METRICS_MEAN = ("driving_score", "route_completion", "efficiency", "comfort", "min_ttc")


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Margins(_Frozen):
    """Non-inferiority margins: how much worse than the baseline a candidate may be, absolute."""

    success: float = Field(0.05, ge=0, lt=1, description="success-rate points (0.05: five points)")
    driving_score: float = Field(0.05, ge=0, lt=1, description="driving-score points (scores are in [0, 1])")


class ImportanceSettings(_Frozen):
    """Importance sampling of the census's sampled stratum (orchestrator.gate_census): its seeds
    drawn with probabilities from a proposal over the family's declared parameters, fitted on where
    the references failed, and weighted back."""

    enabled: bool = Field(True, description="fit a proposal for each censused family and use it where it is expected to pay (min_gain, min_ess); off: the sampled stratum is drawn uniformly")
    epsilon: float = Field(0.3, gt=0, le=1, description="the defensive mixture's nominal share: every weight is at most 1/epsilon")
    min_failures: int = Field(20, ge=2, description="fit a proposal only on at least this many census seeds where a reference failed")
    min_gain: float = Field(2.0, ge=0, description="use the proposal only when it concentrates held-out failures at least this much against uniform draws (the variance it saves on a failure rate, cross-validated on the references' failures)")
    min_ess: float = Field(0.3, gt=0, le=1, description="use the proposal only when its effective sample size is at least this share of the draws (else plain uniform draws)")


class CensusSettings(_Frozen):
    """The census design of the nominal families (orchestrator.gate_census): the baseline driven
    once on every census seed, the candidate on the seeds it failed and on a sample of the rest."""

    seeds: int = Field(1000, ge=0, description="census seeds per nominal family: the population the census cells judge (the first of the seed set; the baseline's and the root's episodes on them are cached by content hash under <workdir>/census); 0: no census, nominal families are paired like the others")
    sample_seeds: int = Field(500, ge=1, description="the candidate's draws per nominal family from the seeds every reference passed cleanly, over the looks (with replacement; a fresh order each round)")
    score_below: float = Field(1.0, ge=0, le=1, description="a census seed where a reference scored below this (or failed, or was flagged) is enumerated: the candidate drives it at the first look")
    importance: ImportanceSettings = ImportanceSettings()


class GateSettings(_Frozen):
    alpha: float = Field(0.05, gt=0, lt=0.5, description="error rate of each decision: promoting a worse candidate, rejecting one that is not worse")
    spending: Literal["pocock", "obrien-fleming"] = Field("pocock", description="how alpha is spent over the looks: pocock (more early: clear cases stop sooner) or obrien-fleming (more at the end)")
    margins: Margins = Margins()
    reject_margins: Margins | None = Field(None, description="rejection side: how much worse than the baseline a candidate must be shown to be to reject it (0: shown worse at all); null: the margins")
    nominal_margins: Margins | None = Field(Margins(success=0.02, driving_score=0.02), description="the margins of the nominal families (where a policy drives well and a point is a lot); null: margins")
    nominal_reject_margins: Margins | None = Field(Margins(success=0.0, driving_score=0.02), description="the rejection margins of the nominal families (success 0: a candidate shown worse at all on a nominal family is rejected); null: nominal_margins when set, else reject_margins")
    look_seeds: int = Field(20, ge=1, description="seeds per family added at each look of the sequential gate")
    max_seeds: int = Field(60, ge=1, description="the gate's budget: seeds per family at most")
    targets: list[str] = Field(default_factory=list, description="families the candidate must improve (empty: those its takeovers came from, else all)")
    bootstrap: int = Field(2000, ge=200, description="bootstrap resamples")
    pool_nominal: bool = Field(True, description="promotion side: the nominal families may also be shown non-inferior together, as one pooled cell per metric (each nominal family still rejects on its own)")
    pooled_alpha_share: float = Field(0.5, ge=0, lt=1, description="rejection side: the share of each look's alpha given in advance to the pooled cells' own inferiority tests (the rest goes to every family × metric); used only where the suite has pooled cells")
    pool_long_tail: bool = Field(False, description="promotion side: the long-tail families may also be shown non-inferior together, as one pooled cell per metric (each still rejects on its own)")
    root_margin: float | None = Field(0.10, ge=0, lt=1, description="promotion side: the candidate must also be shown within this of the first champion of the baseline's lineage (its root), on the nominal families pooled, success and driving score, so that losses cannot add up over promotions; null: no such check")
    bank_cases: int = Field(200, ge=0, description="the regression bank: the candidate drives at most this many of the bank's cases per family (the most recent), before the random seeds; 0: no bank")
    bank_margin: float = Field(0.10, ge=0, lt=1, description="the regression bank: a family rejects when the candidate is shown to fail more than this share of the cases the baseline passes (the fixes its lineage made)")
    bank_alpha_share: float = Field(0.25, gt=0, lt=1, description="the regression bank: the share of the rejection side's alpha its tests get, once, before the random seeds spend the rest (only where the bank has cases)")
    nominal_floor: float = Field(0.0, ge=0, lt=1, description="promotion side: the candidate's success on the nominal families, pooled, must also be shown at least this (an exact binomial test at alpha, once, on floor_seeds seeds of each nominal family, driven when every other claim of the promotion holds); 0: no floor")
    census: CensusSettings = CensusSettings()
    floor_seeds: int = Field(300, ge=1, description="the nominal floor's seeds per nominal family (the candidate only; the gate's own nominal episodes count among them)")

    def margins_of(self, nominal: bool) -> tuple[Margins, Margins | None]:
        """(promotion margins, rejection margins, None for the same) of a nominal or long-tail family."""
        if nominal and self.nominal_margins is not None:
            return self.nominal_margins, self.nominal_reject_margins
        if nominal and self.nominal_reject_margins is not None:
            return self.margins, self.nominal_reject_margins
        return self.margins, self.reject_margins


class Suite(_Frozen):
    """Which episodes a benchmark or a gate drives, and the gate's settings."""

    name: str = "default"
    seed_set: Literal["collection", "gate", "report"] = "gate"
    families: list[str] = Field(default_factory=list, description="families to drive (empty: every family)")
    seeds: int = Field(30, ge=1, description="corevla bench: seeds per family")
    gate: GateSettings = GateSettings()

    def family_names(self, suite: ScenarioSuite) -> list[str]:
        return list(self.families) or suite.names()

    def tasks(self, suite: ScenarioSuite, seeds: int, offset: int = 0) -> list[tuple[str, int]]:
        """(family, seed): the seeds ``offset`` … ``offset + seeds`` of each family's seed set."""
        out = []
        for name in self.family_names(suite):
            pool = list(suite.get(name).seeds.of(self.seed_set))
            out += [(name, int(s)) for s in pool[offset:offset + seeds]]
        return out


def load_suite(path: str | Path | None, scenarios: ScenarioSuite, sets: Sequence[str] = ()) -> Suite:
    """A suite from YAML (None: the default), checked against the scenario suite: every problem
    (unknown keys or families, a seed set, budgets beyond a seed set) reported at once."""
    from corevla.config import describe_error, read_yaml

    data, problems = read_yaml(path, sets, "--suite")
    try:
        suite = Suite.model_validate(data)
    except pydantic.ValidationError as exc:
        raise ConfigError(problems + [f"suite {describe_error(e, Suite)}" for e in exc.errors()]) from None
    known = scenarios.names()
    for name in suite.families:
        if name not in known:
            problems.append(f"suite families: unknown scenario family {name!r}; known: {', '.join(known)}")
    for name in suite.gate.targets:
        if name not in suite.family_names(scenarios) and name in known:
            problems.append(f"suite gate.targets: {name!r} is not one of the suite's families")
        elif name not in known:
            problems.append(f"suite gate.targets: unknown scenario family {name!r}; known: {', '.join(known)}")
    for name in suite.family_names(scenarios):
        if name not in known:
            continue
        have = len(scenarios.get(name).seeds.of(suite.seed_set))
        for what, n in (("seeds", suite.seeds), ("gate.max_seeds", suite.gate.max_seeds)):
            if n > have:
                problems.append(f"suite {what}: {n} seeds of family {name!r}, its {suite.seed_set} set has {have}")
    problems += floor_problems(suite, scenarios)
    if problems:
        raise ConfigError(problems)
    return suite


def floor_problems(suite: Suite, scenarios: ScenarioSuite) -> list[str]:
    """What keeps the suite's nominal floor from ever being shown: no nominal family to drive,
    too few seeds in a nominal family's seed set, or too few episodes even if none fails."""
    from orchestrator.stats import floor_min_episodes

    g = suite.gate
    if g.nominal_floor <= 0:
        return []
    known = set(scenarios.names())
    nominal = [n for n in suite.family_names(scenarios) if n in known and scenarios.get(n).kind is FamilyKind.NOMINAL]
    if not nominal:
        return [f"suite gate.nominal_floor: {g.nominal_floor:g} needs a nominal family among the suite's families "
                f"({', '.join(suite.family_names(scenarios))}); the nominal ones: "
                f"{', '.join(f.name for f in scenarios.by_kind(FamilyKind.NOMINAL))}"]
    out = []
    for name in nominal:
        have = len(scenarios.get(name).seeds.of(suite.seed_set))
        if g.floor_seeds > have:
            out.append(f"suite gate.floor_seeds: {g.floor_seeds} seeds of family {name!r}, its {suite.seed_set} set "
                       f"has {have}")
    need = floor_min_episodes(g.nominal_floor, g.alpha)
    if g.floor_seeds * len(nominal) < need:
        out.append(f"suite gate.floor_seeds: {g.floor_seeds} seeds × {len(nominal)} nominal family(ies) = "
                   f"{g.floor_seeds * len(nominal)} episodes cannot show a success floor of {g.nominal_floor:g} at "
                   f"alpha {g.alpha:g} even with none failed: {need} are needed (gate.floor_seeds ≥ "
                   f"{-(-need // len(nominal))})")
    return out


def dump_suite(suite: Suite) -> str:
    return yaml.safe_dump(suite.model_dump(mode="json"), sort_keys=False)


# -- policies by reference --------------------------------------------------------------------
@dataclass(frozen=True)
class ResolvedPolicy:
    """A policy to drive: what crosses to the workers, its label, and its registry record if any."""

    ref: PolicyRef
    label: str
    record: VersionRecord | None = None

    @property
    def observation(self) -> tuple | None:
        """The observation a network policy expects (None for the built-ins)."""
        spec = self.ref.spec
        if spec is None:
            return None
        return (spec.get("frames"), spec.get("vehicles"), tuple(sorted((spec.get("observation") or {}).items())))


def resolve_policy(text: str, registry: Registry | None) -> ResolvedPolicy:
    """``idm`` / ``constant`` / ``random``, a checkpoint directory, or a registry reference
    (``@champion``, ``v3``, ``registry:@champion``)."""
    if text in BUILTIN_POLICIES:
        return ResolvedPolicy(PolicyRef.builtin(text), text)
    if Path(text).exists():
        from corevla.policy.checkpoint import load_checkpoint

        net, _ = load_checkpoint(text)
        return ResolvedPolicy(PolicyRef.of_network(net, f"file:{text}"), f"file:{text}")
    if registry is None:
        raise BadInputError(f"policy {text!r} is not a built-in ({', '.join(BUILTIN_POLICIES)}) nor a checkpoint "
                            "folder, and there is no registry to resolve it in")
    ref = text[len(REGISTRY_PREFIX):] if text.startswith(REGISTRY_PREFIX) else text
    net, record = load_policy(registry, ref)  # a NotFoundError names the known references
    return ResolvedPolicy(PolicyRef.of_network(net, record.label), record.label, record)


# -- aggregation --------------------------------------------------------------------------------
def summarize(rows: Sequence[dict], *, confidence: float = 0.95, resamples: int = 2000) -> dict[str, Any]:
    """Success with its Wilson interval, the means of the scores with bootstrap intervals, the
    infractions counted and the collisions per km, over the episode ``rows`` of :func:`evaluate`."""
    n = len(rows)
    k = sum(bool(r["success"]) for r in rows)
    lo, hi = wilson(k, n, confidence)
    out: dict[str, Any] = {"episodes": n, "successes": k, "success": {"rate": k / n if n else math.nan,
                                                                     "low": lo, "high": hi}}
    for key in METRICS_MEAN:
        values = [r["metrics"].get(key) for r in rows if r["metrics"].get(key) is not None]
        mean, mlo, mhi = bootstrap_mean(values, confidence, resamples=resamples)
        out[key] = {"mean": mean, "low": mlo, "high": mhi, "n": len(values)}
    counts = Counter(i for r in rows for i in r["metrics"].get("infractions", []))
    km = sum(max(r["metrics"].get("route_progress_m", 0.0), 0.0) for r in rows) / 1000.0
    collisions = counts.get("vehicle", 0) + counts.get("obstacle", 0)
    out["infractions"] = dict(sorted(counts.items()))
    out["km"] = km
    out["collisions_per_km"] = collisions / km if km > 0 else None
    out["failures"] = dict(Counter(r["failure_reason"] or "unknown" for r in rows if not r["success"]))
    return out


def aggregate(rows: Sequence[dict], scenarios: ScenarioSuite, *, confidence: float = 0.95,
              resamples: int = 2000) -> dict[str, dict]:
    """:func:`summarize` per family, per kind of family (``all nominal``, ``all long-tail``) and
    ``overall`` (names no family can have: family names have no spaces)."""
    by_family: dict[str, list[dict]] = {}
    for r in rows:
        by_family.setdefault(r["family"], []).append(r)
    out = {name: summarize(group, confidence=confidence, resamples=resamples) for name, group in by_family.items()}
    for kind in FamilyKind:
        group = [r for r in rows if scenarios.get(r["family"]).kind is kind]
        if group and len({r["family"] for r in group}) > 1:
            out[f"all {kind.value}"] = summarize(group, confidence=confidence, resamples=resamples)
    out["overall"] = summarize(rows, confidence=confidence, resamples=resamples)
    return out


@dataclass
class BenchResult:
    policy: str
    suite: Suite
    rows: list[dict]
    table: dict[str, dict]
    wall_s: float

    @property
    def episodes(self) -> int:
        return len(self.rows)

    def to_json(self, episodes: bool = False) -> dict[str, Any]:
        doc = {"policy": self.policy, "suite": self.suite.model_dump(mode="json"), "episodes": self.episodes,
               "wall_s": self.wall_s, "table": self.table}
        if episodes:
            doc["rows"] = self.rows
        return doc


def run_bench(cfg: CorevlaConfig, policy: ResolvedPolicy, suite: Suite, *, seeds: int | None = None,
              progress: Callable[[int, int], None] | None = None) -> BenchResult:
    """Drive ``policy`` on the suite's episodes (``seeds`` per family, default ``suite.seeds``)
    in ``learner.processes`` processes and aggregate the scores."""
    scenarios = ScenarioSuite.default(cfg.scenarios.extra)
    n = seeds if seeds is not None else suite.seeds
    tasks = suite.tasks(scenarios, n)
    t0 = time.perf_counter()
    with EpisodePool({"policy": policy.ref}, processes=cfg.learner.processes, extra_families=cfg.scenarios.extra,
                     detectors=cfg.detectors.model_dump(mode="json")) as pool:
        rows = pool.run([("policy", f, s) for f, s in tasks], progress=progress)
    table = aggregate(rows, scenarios, resamples=suite.gate.bootstrap)
    return BenchResult(policy=policy.label, suite=suite, rows=rows, table=table, wall_s=time.perf_counter() - t0)

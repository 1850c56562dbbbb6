"""The regression gate: is a candidate no worse than the baseline (the champion), and better
where it should be? A sequential, paired, closed-loop test that fails closed.

Candidate and baseline drive the same (family, seed) episodes of the suite, a batch of
``look_seeds`` seeds per family at each **look**, up to ``max_seeds`` per family. At every look,
per family and per metric (success, driving score), with Δ = candidate − baseline and the
metric's margin δ:

- **non-inferior** when H0: Δ ≤ −δ is rejected (success: the exact unconditional test on the
  discordant pairs ordered by Tango's score, :func:`orchestrator.stats.paired_success_p`;
  driving score: the test by betting on the bounded differences, valid at every look,
  :func:`orchestrator.stats.bounded_mean_p`);
- **inferior** when H0: Δ ≥ −δ is rejected (worse than the margin allows);
- **superior** (one hypothesis, success pooled over the target families: those the candidate's
  takeovers came from, else every family) when H0: Δ ≤ 0 is rejected.

Error control. Each side (promotion: non-inferiority and superiority; rejection: inferiority)
gets ``alpha``. Across looks it is spent by a Lan–DeMets spending function (``gate.spending``:
Pocock-type by default, or O'Brien–Fleming-type; :data:`orchestrator.stats.SPENDING`): look k
may spend α(t_k) − α(t_{k−1}), t_k the share of the budget driven, and the union bound over
looks adds the increments up to ``alpha``. Within a look:

- rejection needs only one inferior family × metric or pooled cell (a union of tests): the
  look's increment is split in advance (``gate.pooled_alpha_share`` to the pooled cells, the
  rest to the family × metric cells) and Holm's procedure runs within each part, which keeps the
  family-wise error of the look at the increment whatever the dependence between the tests. So
  a candidate that is not worse is rejected with probability at most ``alpha``;
- promotion needs every family × metric non-inferior *and* the candidate better (an
  intersection-union test, Berger 1982): the promotion is wrong only if one of those claims is,
  and each is tested at the increment, so a worse candidate is promoted with probability at most
  ``alpha`` without any adjustment (Holm here would only cost power).

Pooled nominal cells (``gate.pool_nominal``, on by default). Near the ceiling a single family
cannot show non-inferiority: 38/40 against 39/40 on one nominal family is p = 0.08 at the 0.10
margin, so one lost nominal episode blocked a candidate for the whole budget. With two or more
nominal families in the suite, the promotion side may instead claim non-inferiority of the
nominal families *together* (one cell per metric over their pooled pairs); a nominal family's
own cell is then marked non-inferior ``via`` the pooled cell. The promotion's claim is then
"no worse on nominal driving as a whole, and on each long-tail family". A cell non-inferior only
via a pooled cell is not settled: its family keeps driving and its cell stays in the rejection
side's Holm procedure, so a nominal family worse than the margin still rejects alone.

Pooled long-tail cells (``gate.pool_long_tail``, off by default; ``loop.gate_pool_long_tail``
for the loop's gate). The same for the long-tail families: the promotion side may claim "no
worse on the long tail as a whole" (one cell per metric over their pooled pairs) in place of
each long-tail family's own non-inferiority. A refined policy moves outcomes both ways on a
family it already drives half the time: 70% against 70% with 12 discordant pairs in 40 cannot be
shown within 0.10 at a look's share of alpha, so a candidate 20 points better
on the long tail as a whole was held back by such ties in every round after the first. The claim
it buys is weaker: a long-tail family may lose up to what its own rejection test cannot see at
the budget. The rejection side is unchanged: every family is tested alone and rejects alone.

The nominal floor (``gate.nominal_floor``, off at 0). Non-inferiority to the champion holds
nominal driving where the champion leaves it, within the margin; the floor holds it at an
absolute level. When every other claim of the promotion holds, the gate drives the candidate
alone on the first ``floor_seeds`` seeds of each nominal family (its nominal episodes of the
pairs count among them: the same seeds drive the same episodes) and tests H0: nominal success <
floor with the exact binomial test (:func:`orchestrator.stats.floor_p`), once, at ``alpha``. It
is one more claim of the intersection-union test, tested once, so it needs no share of the
spending: a candidate below the floor is promoted with probability at most ``alpha``. It stops
driving as soon as more episodes have failed than the test allows. A candidate that is not shown
at the floor is not promoted (inconclusive: the floor is not a comparison with the champion, so
the rejection side is unchanged). Showing 0.99 at alpha 0.05 takes 299 episodes with none failed
(:func:`orchestrator.stats.floor_min_episodes`); 473 allow one failure.

Drift (``gate.root_margin``). With a root (the first champion of the baseline's lineage), the
promotion side also claims the candidate within ``root_margin`` of it on the nominal families
pooled: one more claim of the intersection-union test, so losses cannot add up over promotions.

Census (``gate.census.seeds``, on by default). The nominal families are judged against the
baseline's known episodes on a census of their first seeds instead of in pairs
(:mod:`orchestrator.gate_census`): the candidate drives the seeds a reference failed and a
sample of the rest, and the cells' tests take the known part of the difference as a constant.
They are cells like the others (spending, Holm, the intersection-union argument); the pooled
nominal cells are not used with them. The nominal families have their own margins
(``gate.nominal_margins``, ``gate.nominal_reject_margins``).

Seeds. ``seed_offset`` moves the gate along each family's seed set; the loop gives round n the
offset (n − 1) × budget (:func:`round_seed_offset`), so no decision reuses an earlier one's
episodes. Each cell reports the smallest regression its rejection test would have seen with 80%
power (:func:`detectable`).

A decision on a cell's own test, once made, stands.

Verdict: **reject** as soon as any family × metric is inferior (the report names each, with
the effect and its interval); **promote** when every one is non-inferior, the candidate is
superior on the target families and, with a floor, shown at it; **inconclusive** otherwise, at the budget: never promoted.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

from corevla.bank import Bank, BankOutcome, BankSource
from corevla.config import CorevlaConfig
from corevla.episode.evaluate import EpisodePool
from corevla.errors import BadInputError, ExitCode
from corevla.registry_api import CHAMPION, GateAnnotation, GateVerdict, Registry
from corevla.scenarios.suite import FamilyKind, ScenarioSuite
from orchestrator.bench import ResolvedPolicy, Suite, resolve_policy
from orchestrator import gate_census
from orchestrator.gate_bank import BankCell, bank_cells, bank_plan
from orchestrator.stats import (SPENDING, bootstrap_mean, bounded_mean_p, floor_failures_allowed, floor_p, holm,
                                mde_mean, mde_success, paired_success_p, wilson)

METRICS = ("success", "driving_score")
EXIT_CODES = {GateVerdict.PROMOTE: ExitCode.OK, GateVerdict.REJECT: ExitCode.FAILED,
              GateVerdict.INCONCLUSIVE: ExitCode.GATE_INCONCLUSIVE}
Say = Callable[[str], None]


@dataclass
class Cell:
    """One family × metric of the gate, as it stands."""

    family: str
    metric: str
    margin: float  # the promotion side's: non-inferior when shown better than −margin
    decision: str = "open"  # non-inferior | inferior | open
    look: int | None = None  # the look that decided it
    n: int = 0  # pairs
    candidate: float = math.nan  # mean of the metric
    baseline: float = math.nan
    delta: float = math.nan
    low: float = math.nan  # interval of delta (two-sided 1 − 2·alpha)
    high: float = math.nan
    p_noninferior: float = 1.0
    p_inferior: float = 1.0
    level: float = math.nan  # the share of alpha the last look that tested it spent: decided when p ≤ level
    mde: float = math.nan  # the smallest regression the rejection test would have seen, 80% power
    mde_level: float = math.nan  # the level that power is at: the last look's first Holm step
    via: str | None = None  # non-inferior through a pooled cell (its name), not on its own pairs
    members: list[str] = field(default_factory=list)  # a pooled cell: the families it pools
    reject_margin: float | None = None  # the rejection side's: inferior when shown worse than −this (None: margin)
    census: str | None = None  # a census cell (orchestrator.gate_census): the family whose census it judges

    @property
    def reject_at(self) -> float:
        return self.margin if self.reject_margin is None else self.reject_margin

    @property
    def name(self) -> str:
        if self.census is not None and self.census != self.family:  # a drift cell of one family's census
            return f"{self.family}/{self.census}/{self.metric}"
        return f"{self.family}/{self.metric}"

    @property
    def settled(self) -> bool:
        """Decided on its own test (inferior, or non-inferior on its own pairs): no longer tested.
        A cell non-inferior only ``via`` a pooled cell is not settled: it is still tested for
        inferiority, and its family still drives."""
        return self.decision == "inferior" or (self.decision == "non-inferior" and self.via is None)

    def describe(self) -> str:
        mde = "" if math.isnan(self.mde) else f"; detects {_mde_text(self.mde)} at 80% power"
        what = "pairs" if self.census is None else "census episodes"
        return (f"{self.name.replace('/', ' ')}: Δ {self.delta:+.3f} [{self.low:+.3f}, {self.high:+.3f}] over {self.n} "
                f"{what} (candidate {self.candidate:.3f}, baseline {self.baseline:.3f}; margin {self.margin:g}"
                f"{'' if self.reject_margin is None else f', rejected past {self.reject_margin:g}'}; "
                f"p non-inferior {self.p_noninferior:.4f}, p inferior {self.p_inferior:.4f}, level {self.level:.4f}"
                f"{mde})")


def _mde_text(mde: float) -> str:
    return "no regression" if math.isinf(mde) else f"a loss of {mde:.3f}"


@dataclass
class Superiority:
    families: list[str]
    decided: bool = False
    look: int | None = None
    n: int = 0
    delta: float = math.nan
    low: float = math.nan
    high: float = math.nan
    p: float = 1.0
    level: float = math.nan


@dataclass
class Floor:
    """The nominal floor: the candidate's success on the nominal families, pooled, against an
    absolute level."""

    floor: float
    families: list[str]
    seeds: int  # per family, planned
    allowed: int = -1  # failures in the planned episodes with which the floor is still shown
    n: int = 0  # episodes counted (driven for the floor, or by the pairs on the same seeds)
    successes: int = 0
    p: float = 1.0
    low: float = math.nan  # Wilson interval of the success rate (two-sided 1 − 2·alpha)
    high: float = math.nan
    shown: bool = False
    tested: bool = False  # False: the promotion failed before the floor was driven
    stopped_early: bool = False  # more failures than allowed before every planned episode
    episodes: int = 0  # the candidate's episodes driven for the floor alone
    failed: list[str] = field(default_factory=list)  # family/seed: reason, of each failed episode

    @property
    def failures(self) -> int:
        return self.n - self.successes

    def describe(self) -> str:
        if not self.tested:
            return f"nominal floor {self.floor:g}: not driven (the promotion failed before it)"
        rate = self.successes / self.n if self.n else math.nan
        tail = ("; stopped early" if self.stopped_early else "")
        return (f"nominal floor {self.floor:g}: {self.successes}/{self.n} ({rate:.1%}, interval [{self.low:.1%}, "
                f"{self.high:.1%}]) on {', '.join(self.families)}, p {self.p:.4f} (H0: success < {self.floor:g}); "
                f"at most {self.allowed} failure(s) in {self.seeds * len(self.families)} episodes show it{tail}")


@dataclass
class GateResult:
    verdict: GateVerdict
    candidate: str
    baseline: str
    suite: Suite
    cells: list[Cell]
    superiority: Superiority
    pooled: list[Cell] = field(default_factory=list)  # promotion-side cells over several families
    looks: list[dict] = field(default_factory=list)
    episodes: int = 0  # episodes driven, both policies
    wall_s: float = 0.0
    reasons: list[str] = field(default_factory=list)
    report: str | None = None  # where the Markdown report was written
    promoted: str | None = None  # the alias move, when --promote moved champion
    floor: Floor | None = None  # the nominal floor, when the suite sets one
    seeds: dict[str, Any] = field(default_factory=dict)  # which seeds the pairs drove: set, offset, per family
    drift: list[Cell] = field(default_factory=list)  # the candidate against the lineage's root, nominal pooled
    root: str | None = None  # the root those cells compare with
    outcomes: list[BankOutcome] = field(default_factory=list, repr=False)  # for the regression bank
    bank: list[BankCell] = field(default_factory=list)  # the bank's cases, per family
    census: dict[str, Any] = field(default_factory=dict)  # the census design, per family: strata and draws

    @property
    def exit_code(self) -> int:
        return int(EXIT_CODES[self.verdict])

    def to_json(self) -> dict[str, Any]:
        return {"verdict": self.verdict.value, "exit_code": self.exit_code, "candidate": self.candidate,
                "baseline": self.baseline, "episodes": self.episodes, "wall_s": self.wall_s,
                "reasons": self.reasons, "cells": [asdict(c) for c in self.cells],
                "pooled": [asdict(c) for c in self.pooled],
                "superiority": asdict(self.superiority), "looks": self.looks,
                "floor": asdict(self.floor) if self.floor else None, "seeds": self.seeds,
                "root": self.root, "drift": [asdict(c) for c in self.drift], "bank": [asdict(c) for c in self.bank],
                "census": self.census,
                "suite": self.suite.model_dump(mode="json"), "report": self.report, "promoted": self.promoted}


def _metric(row: dict, metric: str) -> float:
    return float(row["success"]) if metric == "success" else float(row["metrics"][metric])


def _update_cell(cell: Cell, pairs: list[tuple[dict, dict]], alpha: float, resamples: int,
                 blocks: list[list[tuple[dict, dict]]] | None = None) -> None:
    """Means, effect, interval and the two p-values of ``cell`` on ``pairs`` (candidate, baseline).

    ``blocks`` (a pooled cell: its pairs by family, in seed order): the driving-score test takes
    one pair of each family per round and bets once per round (``bounded_mean_p``'s ``group``),
    so that its null is the families' average, not each family's (a bet fitted on one family and
    spent on another would not be)."""
    cand = [_metric(c, cell.metric) for c, _ in pairs]
    base = [_metric(b, cell.metric) for _, b in pairs]
    diffs = [a - b for a, b in zip(cand, base)]
    cell.n = len(pairs)
    cell.candidate, cell.baseline = sum(cand) / len(cand), sum(base) / len(base)
    cell.delta, cell.low, cell.high = bootstrap_mean(diffs, 1 - 2 * alpha, resamples=resamples)
    if cell.metric == "success":
        wins = sum(a > b for a, b in zip(cand, base))
        losses = sum(a < b for a, b in zip(cand, base))
        cell.p_noninferior = paired_success_p(wins, losses, cell.n, cell.margin, alternative="greater")
        cell.p_inferior = paired_success_p(wins, losses, cell.n, cell.reject_at, alternative="less")
    else:  # scores in [0, 1]: their paired differences lie in [−1, 1]
        group = 1
        if blocks is not None:
            diffs, group = _interleaved(blocks, cell.metric), len(blocks)
        cell.p_noninferior = bounded_mean_p(diffs, -cell.margin, alternative="greater", group=group)
        cell.p_inferior = bounded_mean_p(diffs, -cell.reject_at, alternative="less", group=group)


def _interleaved(blocks: list[list[tuple[dict, dict]]], metric: str, side: int | None = None) -> list[float]:
    """One value of each family per round, rounds in seed order, up to the shortest family: the
    paired differences (``side`` None), or the candidate's (0) or the baseline's (1) values."""
    depth = min(len(b) for b in blocks)
    pick = (lambda p: _metric(p[0], metric) - _metric(p[1], metric)) if side is None else (
        lambda p: _metric(p[side], metric))
    return [pick(b[i]) for i in range(depth) for b in blocks]


def _update_superiority(sup: Superiority, pairs: list[tuple[dict, dict]], alpha: float, resamples: int) -> None:
    wins = sum(c["success"] and not b["success"] for c, b in pairs)
    losses = sum(b["success"] and not c["success"] for c, b in pairs)
    sup.n = len(pairs)
    sup.delta, sup.low, sup.high = bootstrap_mean([float(c["success"]) - float(b["success"]) for c, b in pairs],
                                                  1 - 2 * alpha, resamples=resamples)
    sup.p = paired_success_p(wins, losses, sup.n, 0.0, alternative="greater")


def decide_look(cells: list[Cell], pooled: list[Cell], sup: Superiority, increment: float, look: int,
                pooled_share: float = 0.0, drift: list[Cell] = (), reject_scale: float = 1.0) -> None:
    """One look's decisions, in place, from the cells' current p-values.

    Rejection side (a union of tests: any one inferior cell rejects), at the look's increment,
    split in advance: ``pooled_share`` of it goes to the pooled cells' inferiority tests (Holm
    among them), the rest to every family × metric (Holm among them). Promotion side: each cell,
    each pooled cell and the superiority claim at the increment, unadjusted (an
    intersection-union test). A family's cell is non-inferior on its own test, or ``via`` a pooled
    cell shown non-inferior at this look or before; a cell non-inferior only ``via`` a pooled cell
    is still tested for inferiority at every look, and rejects alone. The ``drift`` cells (the
    candidate against the lineage's root) are promotion-side claims only, at the increment. The
    rejection side spends ``reject_scale`` of each increment (the regression bank took the rest of
    its alpha up front). A decision on a cell's own test, once made, stands."""
    for c in drift:
        if not c.settled:
            c.level = increment
            if c.p_noninferior <= increment:
                c.decision, c.look = "non-inferior", look
    for c in (*cells, *pooled):
        if not c.settled:
            c.level = increment
    if not sup.decided:
        sup.level = increment
    share = pooled_share if pooled else 0.0
    reject = increment * reject_scale  # the rejection side's part of the increment (the bank took the rest)
    fam_inferior = holm([_p_inferior(c) for c in cells], reject * (1.0 - share))
    pool_inferior = holm([_p_inferior(c) for c in pooled], reject * share) if pooled else []
    for c, yes_inf in zip(pooled, pool_inferior):
        if c.decision == "open" and yes_inf:
            c.decision, c.look = "inferior", look
        elif c.decision == "open" and c.p_noninferior <= increment:
            c.decision, c.look = "non-inferior", look
    for c, yes_inf in zip(cells, fam_inferior):
        if c.settled:
            continue
        if yes_inf:
            c.decision, c.look, c.via = "inferior", look, None
        elif c.p_noninferior <= increment:
            c.decision, c.look, c.via = "non-inferior", look, None
        elif c.via is None:
            by = next((p for p in pooled if p.decision == "non-inferior" and p.metric == c.metric
                       and c.family in p.members), None)
            if by is not None:
                c.decision, c.look, c.via = "non-inferior", look, by.name
    if not sup.decided and sup.p <= increment:
        sup.decided, sup.look = True, look


def _p_inferior(c: Cell) -> float:
    """The p-value a cell brings to the rejection side's Holm procedure: 0 once inferior, 1 once
    non-inferior on its own test (it can no longer be rejected), its own while still under test."""
    if c.decision == "inferior":
        return 0.0
    return 1.0 if c.settled else c.p_inferior


def detectable(c: Cell, pairs: list[tuple[dict, dict]], level: float,
               blocks: list[list[tuple[dict, dict]]] | None = None) -> None:
    """``c.mde``: the smallest regression its rejection test sees with 80% power at ``level`` on the
    pairs it had (:func:`orchestrator.stats.mde_success`, :func:`orchestrator.stats.mde_mean`)."""
    c.mde_level = level
    if not pairs:
        return
    if c.metric == "success":
        wins = sum(_metric(a, "success") > _metric(b, "success") for a, b in pairs)
        c.mde = mde_success(len(pairs), wins / len(pairs), c.reject_at, level)
        return
    if blocks is not None:  # the pooled test bets on the families' pairs interleaved
        cand, base = _interleaved(blocks, c.metric, 0), _interleaved(blocks, c.metric, 1)
    else:
        cand, base = [_metric(a, c.metric) for a, _ in pairs], [_metric(b, c.metric) for _, b in pairs]
    failed = [_metric(r, c.metric) for pair in pairs for r in pair if not r["success"]]
    c.mde = mde_mean(cand, base, c.reject_at, level, fail_score=sum(failed) / len(failed) if failed else None,
                     draws=200)


def pooled_cells(families: list[str], scenarios: ScenarioSuite, g: Any, enabled: bool,
                 long_tail: bool = False) -> list[Cell]:
    """The promotion side's pooled cells (one per metric): the nominal families' when ``enabled``,
    the long-tail families' when ``long_tail``, each where the suite has two or more of them."""
    nominal = [f for f in families if scenarios.get(f).kind is FamilyKind.NOMINAL]
    tail = [f for f in families if scenarios.get(f).kind is not FamilyKind.NOMINAL]
    out = []
    for name, members, on in (("nominal", nominal, enabled), ("long-tail", tail, long_tail)):
        if on and len(members) >= 2:
            margins, reject = g.margins_of(name == "nominal")
            out += [Cell(name, m, getattr(margins, m), members=members,
                         reject_margin=getattr(reject, m) if reject is not None else None) for m in METRICS]
    return out


def target_families(candidate: ResolvedPolicy, suite: Suite, scenarios: ScenarioSuite) -> list[str]:
    """The families the candidate must improve: the suite's ``gate.targets``, else those its
    takeovers came from (its lineage), else every family of the suite."""
    names = suite.family_names(scenarios)
    if suite.gate.targets:
        return list(suite.gate.targets)
    if candidate.record is not None:
        taken = {t.get("family") for t in candidate.record.data_manifest.get("takeovers", []) if isinstance(t, dict)}
        found = [n for n in names if n in taken]
        if found:
            return found
    return names


def bank_outcomes(rows: list[tuple[str, dict]], source: BankSource) -> list[BankOutcome]:
    """What each version did on each episode, as the regression bank records it (a failed one
    enters its case; a passed one is kept where the bank has the case)."""
    return [BankOutcome(family=r["family"], seed=int(r["seed"]), version=version, success=bool(r["success"]),
                        driving_score=min(max(float(r["metrics"]["driving_score"]), 0.0), 1.0)
                        if r["metrics"].get("driving_score") is not None else None,
                        reason=None if r["success"] else (r.get("failure_reason") or "unknown"), source=source)
            for version, r in rows]


def lineage_root(baseline: ResolvedPolicy, registry: Registry | None) -> ResolvedPolicy | None:
    """The first champion of the baseline's lineage (its oldest ancestor; the baseline itself when it
    has none), or None when the baseline is not a registry version."""
    if baseline.record is None or registry is None:
        return None
    ancestors = registry.lineage(baseline.record.label).ancestors
    return resolve_policy(ancestors[-1], registry) if ancestors else baseline


def round_seed_offset(number: int, suite: Suite) -> int:
    """Where round ``number``'s gate starts in each family's seed set: past every seed the earlier
    rounds' gates could have driven (the pairs' budget, or the nominal floor's seeds when larger),
    so that no decision reuses the episodes a champion was selected on."""
    g = suite.gate
    return (number - 1) * max(g.max_seeds, g.floor_seeds if g.nominal_floor > 0 else 0)


def check_comparable(candidate: ResolvedPolicy, baseline: ResolvedPolicy, scenarios: ScenarioSuite) -> None:
    """Refuse, before any episode, policies that do not observe alike or do not fit the scenarios."""
    from corevla.policy.network import PolicySpec, check_spec

    if candidate.observation and baseline.observation and candidate.observation != baseline.observation:
        raise BadInputError(f"the candidate {candidate.label} observes {candidate.observation}, the baseline "
                            f"{baseline.label} {baseline.observation}: their episodes would not be comparable")
    for p in (candidate, baseline):
        if p.ref.spec is not None:
            check_spec(PolicySpec.model_validate(p.ref.spec), scenarios)


def drive_floor(floor: Floor, pool: EpisodePool, scenarios: ScenarioSuite, suite: Suite, driven: dict[tuple, dict],
                *, seed_offset: int = 0, say: Say | None = None,
                progress: Callable[[str, int, int], None] | None = None) -> None:
    """Drive ``floor`` to its decision, in place: the candidate on the first ``floor.seeds`` seeds
    of each nominal family (``driven``: its rows already at hand, by (family, seed)), in batches,
    stopping once more episodes have failed than the test allows."""
    say = say or (lambda m: None)
    g = suite.gate
    planned = [(f, int(seeds[(seed_offset + i) % len(seeds)])) for f in floor.families
               for seeds in [list(scenarios.get(f).seeds.of(suite.seed_set))] for i in range(floor.seeds)]
    floor.allowed = floor_failures_allowed(len(planned), floor.floor, g.alpha)
    rows = [driven[t] for t in planned if t in driven]
    todo = [t for t in planned if t not in driven]
    say(f"nominal floor {floor.floor:g}: {len(planned)} episodes of {', '.join(floor.families)} "
        f"({len(rows)} driven by the pairs), at most {floor.allowed} failure(s)")
    batch = max(1, g.look_seeds * len(floor.families))
    for k in range(0, len(todo), batch):
        if sum(not r["success"] for r in rows) > floor.allowed:
            break  # the floor cannot be shown any more
        part = todo[k:k + batch]
        rows += pool.run([("candidate", f, s) for f, s in part],
                         progress=(lambda d, t, k=k: progress("nominal floor", k + d, len(todo))) if progress else None)
        floor.episodes += len(part)
    floor.tested, floor.stopped_early = True, len(rows) < len(planned)
    floor.n = len(rows)
    floor.successes = sum(bool(r["success"]) for r in rows)
    floor.failed = [f"{r['family']}/{r['seed']}: {r['failure_reason']}" for r in rows if not r["success"]]
    # the test is of the planned episodes; stopped early, its p-value is the best the rest could give
    floor.p = floor_p(floor.successes + len(planned) - len(rows), len(planned), floor.floor)
    floor.low, floor.high = wilson(floor.successes, floor.n, 1 - 2 * g.alpha)
    floor.shown = not floor.stopped_early and floor.p <= g.alpha


def run_gate(cfg: CorevlaConfig, candidate: ResolvedPolicy, baseline: ResolvedPolicy, suite: Suite, *,
             say: Say | None = None, progress: Callable[[str, int, int], None] | None = None,
             seed_offset: int = 0, baseline_seed_offset: int = 0, root: ResolvedPolicy | None = None,
             bank: Bank | None = None, pool: Any = None) -> GateResult:
    """Drive the gate to a verdict (see the module docstring).

    Args:
        progress: called with (look label, episodes done, episodes of the look).
        root: the first champion of the baseline's lineage (:func:`lineage_root`): with
            ``gate.root_margin`` set, the candidate must also be shown within that margin of it on
            the nominal families, pooled, so that losses cannot add up over promotions. It drives
            the nominal seeds beside the pairs unless it is the baseline itself.
        bank: the regression bank (the queue, its store or its client): the candidate drives the
            bank's cases of the suite's families first, and a family whose fixes it forgets
            rejects (:mod:`orchestrator.gate_bank`); its share of alpha is taken off the rejection
            side's before the random seeds spend theirs.
        seed_offset: start this far into each family's seed set (0: its first seeds).
        baseline_seed_offset: drive the baseline on seeds this far along the seed set from the
            candidate's (the pairing is then broken: for measuring the gate's error rates with a
            policy against itself on independent episodes, never for a real decision; no census).
        pool: drive the episodes here (anything with :class:`EpisodePool`'s ``run``, holding the
            policies named candidate, baseline and root) instead of in a pool of this gate's own.

    With ``gate.census.seeds`` set, the nominal families are judged by census cells
    (:mod:`orchestrator.gate_census`) instead of pairs.
    """
    say = say or (lambda m: None)
    scenarios = ScenarioSuite.default(cfg.scenarios.extra)
    check_comparable(candidate, baseline, scenarios)
    g = suite.gate
    families = suite.family_names(scenarios)
    targets = target_families(candidate, suite, scenarios)
    cells = []
    for f in families:
        mg, rm = g.margins_of(scenarios.get(f).kind is FamilyKind.NOMINAL)
        cells += [Cell(f, m, getattr(mg, m), reject_margin=getattr(rm, m) if rm is not None else None) for m in METRICS]
    nominal = [f for f in families if scenarios.get(f).kind is FamilyKind.NOMINAL]
    censused = nominal if g.census.seeds and baseline_seed_offset == 0 else []
    for c in cells:
        c.census = c.family if c.family in censused else None
    pooled = pooled_cells([f for f in families if f not in censused], scenarios, g, g.pool_nominal, g.pool_long_tail)
    sup = Superiority(families=targets)
    # superiority on a censused target family: its census success cell against margin 0 (better on
    # at least one of them, Bonferroni), when no paired target family is left to pool
    sup_paired = [f for f in targets if f not in censused]
    sup_cells = [] if sup_paired else [Cell(f, "success", 0.0, census=f) for f in targets if f in censused]
    floor = Floor(g.nominal_floor, nominal, g.floor_seeds) if g.nominal_floor > 0 else None
    pairs: dict[str, list[tuple[dict, dict]]] = {f: [] for f in families}
    rest = [f for f in nominal if f not in censused]  # the nominal families the root is paired on
    checks_root = root is not None and g.root_margin is not None and bool(nominal) and candidate.ref != root.ref
    drift = [Cell("root", m, g.root_margin, members=rest) for m in METRICS] if checks_root and rest else []
    drift += [Cell("root", m, g.root_margin, members=[f], census=f) for f in censused for m in METRICS] if (
        checks_root) else []
    drives_root = any(c.census is None for c in drift) and root.ref != baseline.ref
    root_census = any(c.census is not None for c in drift) and root.ref != baseline.ref
    if drives_root or root_census:
        check_comparable(candidate, root, scenarios)
    # (candidate, root) pairs: the baseline's own rows when the root is the baseline
    root_pairs: dict[str, list[tuple[dict, dict]]] = {f: [] if drives_root else pairs[f] for f in rest}
    policies = {"candidate": candidate.ref, "baseline": baseline.ref,
                **({"root": root.ref} if drives_root or root_census else {})}
    labels = {"candidate": candidate.label, "baseline": baseline.label, "root": root.label if root else ""}
    seen: list[tuple[str, dict]] = []  # (version, row) of every episode the pairs drove: for the bank
    looks: list[dict] = []
    t0 = time.perf_counter()
    looks_n = math.ceil(g.max_seeds / g.look_seeds)
    spent = 0.0
    verdict = None
    plan = bank_plan(bank, families, baseline.label, g.bank_cases) if bank is not None and g.bank_cases else {}
    reject_scale = 1.0 - g.bank_alpha_share if plan else 1.0
    banked: list[BankCell] = []
    bank_tasks: list[tuple[str, str, int]] = []
    bank_rows: list[dict] = []
    strata: dict[str, gate_census.Strata] = {}
    censuses: dict[str, dict[str, gate_census.Census]] = {}
    cand_census: dict[str, dict[int, dict]] = {f: {} for f in censused}
    per_look = math.ceil(g.census.sample_seeds / looks_n)
    draws = 0
    drawn: dict[str, int] = {}  # the draws each censused family drove, through its last look
    own = pool is None
    if own:
        pool = EpisodePool(policies, processes=cfg.learner.processes, extra_families=cfg.scenarios.extra,
                           detectors=cfg.detectors.model_dump(mode="json"))
    with (pool if own else contextlib.nullcontext(pool)):
        if plan:  # the bank first: a candidate that forgets its lineage's fixes stops here
            tasks = [("candidate", f, c.seed) for f, (cases, _) in plan.items() for c in cases]
            tasks += [("baseline", f, s) for f, (_, unknown) in plan.items() for s in unknown]
            say(f"bank: {len(tasks)} episodes on {sum(len(c) for c, _ in plan.values())} case(s) of "
                f"{', '.join(plan)}")
            rows = pool.run(tasks, progress=(lambda d, t: progress("bank", d, t)) if progress else None)
            bank_tasks, bank_rows = tasks, rows
            seen += [(labels[who], row) for (who, _, _), row in zip(tasks, rows)]
            banked = bank_cells(plan, {t: row for t, row in zip(tasks, rows)}, baseline.label, g.bank_margin,
                                g.alpha * g.bank_alpha_share)
            looks.append({"look": 0, "seeds": 0, "families": list(plan), "episodes": len(tasks), "alpha_spent": 0.0,
                          "alpha_increment": g.alpha * g.bank_alpha_share, "decided": 0, "superior": False,
                          "bank": True})
            if any(c.decision == "forgets" for c in banked):
                verdict = GateVerdict.REJECT
        if censused and verdict is None:  # the references' censuses (cached by content hash) and the strata
            refs = {"baseline": baseline.ref, **({"root": root.ref} if root_census else {})}
            seeds_of = {f: [int(x) for x in list(scenarios.get(f).seeds.of(suite.seed_set))[:g.census.seeds]]
                        for f in censused}
            censuses, strata, rows, n = gate_census.prepare(
                pool, censused, seeds_of, refs, gate_census.CensusCache(cfg.run.workdir / "census"),
                cfg.detectors.model_dump(mode="json"), score_below=g.census.score_below,
                sample_seeds=g.census.sample_seeds, offset=seed_offset, extra=cfg.scenarios.extra, say=say,
                progress=progress, importance=g.census.importance, scenarios=scenarios)
            for f, st in strata.items():
                if st.importance is not None:
                    say(f"census: {f}: importance {'on' if st.importance.used else 'off'}, {st.importance.why}")
            seen += [(labels[who], row) for who, row in rows]
            if n:
                looks.append({"look": 0, "seeds": 0, "families": censused, "episodes": n, "alpha_spent": 0.0,
                              "alpha_increment": 0.0, "decided": 0, "superior": False, "census": True})
            for f in censused:  # the drift cells judge the root's census (the baseline's, when it is the root)
                censuses[f].setdefault("root", censuses[f]["baseline"])
            # a bank case on a census seed was driven by the candidate already: its census row
            at = {(f, s): i for f in censused for i, s in enumerate(strata[f].seeds)}
            for (who, f, seed), row in zip(bank_tasks, bank_rows):
                if who == "candidate" and (f, seed) in at:
                    cand_census[f][at[f, seed]] = row
        for k in range(1, looks_n + 1 if verdict is None else 1):
            drift_open = not all(c.settled for c in drift if c.census is None)
            # the pairs drive while a family's own cells or the superiority claim need them; the root
            # drives the nominal families while the drift claim is open (through the pairs, when
            # the root is the baseline)
            paired = [f for f in families if f not in censused and (
                any(not c.settled for c in cells if c.family == f) or (not sup.decided and f in sup_paired)
                or (drift_open and not drives_root and f in rest))]
            rooted = [f for f in rest if drift_open and drives_root]
            censusing = [f for f in censused if any(not c.settled for c in (*cells, *drift) if c.census == f)
                         or (not sup.decided and any(c.census == f for c in sup_cells))]
            open_families = [f for f in families if f in paired or f in rooted or f in censusing]
            if not open_families:
                break
            lo, hi = (k - 1) * g.look_seeds, min(k * g.look_seeds, g.max_seeds)
            tasks = []
            for f in (f for f in open_families if f in paired or f in rooted):
                seeds = list(scenarios.get(f).seeds.of(suite.seed_set))
                for i in range(seed_offset + lo, seed_offset + hi):
                    tasks.append(("candidate", f, int(seeds[i % len(seeds)])))
                    if f in paired:
                        tasks.append(("baseline", f, int(seeds[(i + baseline_seed_offset) % len(seeds)])))
                    if f in rooted:
                        tasks.append(("root", f, int(seeds[i % len(seeds)])))
            draws = min(k * per_look, g.census.sample_seeds)
            drawn.update({f: draws for f in censusing})
            census_idx = [(f, i) for f in censusing
                          for i in gate_census.look_indexes(strata[f], k, per_look, draws, cand_census[f])]
            paired_n = len(tasks)
            tasks += [("candidate", f, strata[f].seeds[i]) for f, i in census_idx]
            say(f"look {k}/{looks_n}: seeds {lo}–{hi - 1} of {len(open_families)} family(ies), {len(tasks)} episodes"
                + (f" ({len(census_idx)} census)" if census_idx else ""))
            rows = pool.run(tasks, progress=(lambda d, t, k=k: progress(f"look {k}", d, t)) if progress else None)
            for (f, i), row in zip(census_idx, rows[paired_n:]):
                cand_census[f][i] = row
                seen.append((labels["candidate"], row))
            for (who, f, _), row in zip(tasks[:paired_n], rows[:paired_n]):  # each candidate row comes first, then who it is paired with
                seen.append((labels[who], row))
                if who == "candidate":
                    cand_row = row
                else:
                    (pairs if who == "baseline" else root_pairs)[f].append((cand_row, row))
            t = hi / g.max_seeds
            increment = SPENDING[g.spending](t, g.alpha) - spent
            spent += increment
            for c in (*cells, *drift, *sup_cells):  # a family that drove no census this look keeps its cells
                if c.census is not None and not c.settled and c.census in censusing:
                    who = "root" if c.family == "root" else "baseline"
                    gate_census.update_census_cell(c, strata[c.census], censuses[c.census][who], cand_census[c.census],
                                                   draws, g.alpha)
            if sup_cells and not sup.decided:
                best = min(sup_cells, key=lambda c: c.p_noninferior)
                sup.n, sup.delta, sup.low, sup.high = best.n, best.delta, best.low, best.high
                sup.p = min(1.0, len(sup_cells) * best.p_noninferior)
            for c in cells:
                if not c.settled and c.census is None:
                    _update_cell(c, pairs[c.family], g.alpha, g.bootstrap)
            for c in pooled:
                if not c.settled:
                    _update_cell(c, [p for f in c.members for p in pairs[f]], g.alpha, g.bootstrap,
                                 blocks=[pairs[f] for f in c.members])
            for c in drift:
                if not c.settled and c.census is None:
                    _update_cell(c, [p for f in rest for p in root_pairs[f]], g.alpha, g.bootstrap,
                                 blocks=[root_pairs[f] for f in rest])
            if not sup.decided and sup_paired:
                _update_superiority(sup, [p for f in sup_paired for p in pairs[f]], g.alpha, g.bootstrap)
            decide_look(cells, pooled, sup, increment, k, g.pooled_alpha_share, drift, reject_scale)
            looks.append({"look": k, "seeds": hi, "families": open_families, "episodes": len(tasks),
                          "alpha_spent": spent, "alpha_increment": increment,
                          "decided": sum(c.decision != "open" for c in cells), "superior": sup.decided})
            if any(c.decision == "inferior" for c in (*cells, *pooled)):
                verdict = GateVerdict.REJECT
                break
        if (verdict is None and floor is not None and all(c.decision == "non-inferior" for c in (*cells, *drift))
                and sup.decided):
            driven = {(c["family"], c["seed"]): c for f in floor.families for c, _ in pairs[f]}
            drive_floor(floor, pool, scenarios, suite, driven, seed_offset=seed_offset, say=say, progress=progress)
    census_cache = gate_census.CensusCache(cfg.run.workdir / "census")
    for f, rows in ((f, r) for f, r in cand_census.items() if f in strata):  # promoted, its census drives the rest
        census_cache.put_partial(gate_census.census_key(candidate.ref, f, strata[f].seeds,
                                                        cfg.detectors.model_dump(mode="json"), cfg.scenarios.extra),
                                 strata[f].seeds, rows)
    if any(x["look"] >= 1 for x in looks):  # what each rejection test could see, at the last look's first Holm step
        last = looks[-1]["alpha_increment"] * reject_scale
        share = g.pooled_alpha_share if pooled else 0.0
        for c in cells:
            if c.census is not None:
                c.mde_level = last * (1 - share) / len(cells)
                c.mde = gate_census.census_mde(c, strata[c.census], censuses[c.census]["baseline"],
                                               cand_census[c.census], drawn.get(c.census, 0), c.mde_level)
            else:
                detectable(c, pairs[c.family], last * (1 - share) / len(cells))
        for c in pooled:
            detectable(c, [p for f in c.members for p in pairs[f]], last * share / len(pooled),
                       blocks=[pairs[f] for f in c.members])
    episodes = sum(look["episodes"] for look in looks) + (floor.episodes if floor else 0)
    reasons: list[str] = []
    drifted = [c for c in drift if c.decision != "non-inferior"]
    if verdict is None:
        if all(c.decision == "non-inferior" for c in cells) and sup.decided and not drifted and (
                floor is None or floor.shown):
            verdict = GateVerdict.PROMOTE
            reasons.append(f"non-inferior on every family and metric, and better on {', '.join(targets)} "
                           f"(success Δ {sup.delta:+.3f} [{sup.low:+.3f}, {sup.high:+.3f}])"
                           + (f"; within {g.root_margin:g} of the lineage's root {root.label} on "
                              f"{', '.join(nominal)}" if drift else "")
                           + (f"; at the {floor.describe()}" if floor else ""))
        elif floor is not None and floor.tested:
            verdict = GateVerdict.INCONCLUSIVE
            reasons.append(f"non-inferior on every family and metric and better on {', '.join(targets)}, but not "
                           f"shown at the {floor.describe()}")
        else:
            verdict = GateVerdict.INCONCLUSIVE
            open_cells = [c.name for c in cells if c.decision != "non-inferior"]
            if open_cells:
                reasons.append(f"not shown non-inferior within the budget of {g.max_seeds} seeds: "
                               + ", ".join(open_cells))
            if not sup.decided:
                reasons.append(f"not shown better on {', '.join(targets)} (success Δ {sup.delta:+.3f} "
                               f"[{sup.low:+.3f}, {sup.high:+.3f}] over {sup.n} pairs)")
            reasons += [f"not shown within {c.margin:g} of the lineage's root {root.label} (gate.root_margin): "
                        f"{c.describe()}" for c in drifted]
    else:
        reasons += [f"forgets fixes its lineage made: {c.describe()}" for c in banked if c.decision == "forgets"]
        reasons += [f"worse than the margin: {c.describe()}" for c in cells if c.decision == "inferior"]
        reasons += [f"worse than the margin, {' + '.join(c.members)} together: {c.describe()}" for c in pooled
                    if c.decision == "inferior"]
    extent = {f: max(g.max_seeds, floor.seeds if floor is not None and f in floor.families else 0) for f in families}
    used = {"set": suite.seed_set, "offset": seed_offset, "families": {f: len(pairs[f]) for f in families},
            "wrapped": [f for f in families if seed_offset + extent[f] > len(scenarios.get(f).seeds.of(suite.seed_set))]}
    return GateResult(verdict=verdict, candidate=candidate.label, baseline=baseline.label, suite=suite, cells=cells,
                      superiority=sup, pooled=pooled, looks=looks, episodes=episodes, wall_s=time.perf_counter() - t0,
                      reasons=reasons, floor=floor, seeds=used, drift=drift,
                      root=root.label if drift else None, outcomes=bank_outcomes(seen, BankSource.GATE),
                      bank=banked, census={f: gate_census.describe(strata[f], drawn.get(f, 0)) for f in strata})


def drive_census(cfg: CorevlaConfig, policy: ResolvedPolicy, suite: Suite, *, say: Say | None = None,
                 progress: Callable[[str, int, int], None] | None = None) -> tuple[int, list[BankOutcome]]:
    """Drive ``policy``'s census of the suite's nominal families now (what its first gate as the
    baseline would drive), reusing what its own gate as a candidate drove; cached under
    ``<workdir>/census``. The loop calls it on a promotion, so that the next gate drives only the
    candidate. Returns (episodes driven, the bank outcomes of those episodes)."""
    scenarios = ScenarioSuite.default(cfg.scenarios.extra)
    g = suite.gate
    nominal = [f for f in suite.family_names(scenarios) if scenarios.get(f).kind is FamilyKind.NOMINAL]
    if not g.census.seeds or not nominal:
        return 0, []
    seeds_of = {f: [int(x) for x in list(scenarios.get(f).seeds.of(suite.seed_set))[:g.census.seeds]] for f in nominal}
    with EpisodePool({"baseline": policy.ref}, processes=cfg.learner.processes, extra_families=cfg.scenarios.extra,
                     detectors=cfg.detectors.model_dump(mode="json")) as pool:
        _, _, rows, n = gate_census.prepare(
            pool, nominal, seeds_of, {"baseline": policy.ref}, gate_census.CensusCache(cfg.run.workdir / "census"),
            cfg.detectors.model_dump(mode="json"), score_below=g.census.score_below,
            sample_seeds=g.census.sample_seeds, offset=0, extra=cfg.scenarios.extra, say=say, progress=progress)
    return n, bank_outcomes([(policy.label, row) for _, row in rows], BankSource.GATE)


def record_verdict(res: GateResult, registry: Registry, candidate: ResolvedPolicy, baseline: ResolvedPolicy, *,
                   promote: bool, expect: str | None) -> None:
    """Attach the verdict to the candidate's version; with ``promote``, move ``champion`` to it
    through the promotion path (compare-and-set against ``expect``, its target when the gate began)."""
    if candidate.record is None:
        return
    detail = {"baseline": res.baseline, "episodes": res.episodes, "reasons": res.reasons,
              "cells": {c.name: c.decision for c in res.cells}, "superior": res.superiority.decided,
              "seeds": res.seeds,
              **({"root": res.root, "drift": {c.name: c.decision for c in res.drift}} if res.drift else {}),
              **({"floor": {"floor": res.floor.floor, "shown": res.floor.shown, "n": res.floor.n,
                            "successes": res.floor.successes, "p": res.floor.p}} if res.floor else {})}
    registry.annotate_gate(candidate.record.label, GateAnnotation(verdict=res.verdict, report=res.report or "",
                                                                  at=time.time(), detail=detail))
    if promote and res.verdict == GateVerdict.PROMOTE:
        move = registry.set_alias(CHAMPION, candidate.record.label, expect=expect or "none", via_promotion=True,
                                  by="corevla gate", why=f"gate: promote over {res.baseline} ({res.episodes} episodes)")
        res.promoted = f"{move.name}@{move.alias}: {move.from_version} → {move.to_version}"

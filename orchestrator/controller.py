"""The loop's controller: Collect → Learn → Gate → promote or reject, round after round, unattended.

A round, as phases of a durable record (``<workdir>/loop/state.json``, written atomically at
every transition, so a controller killed at any point resumes where it stopped):

1. **bootstrap** (once, when the registry has no champion): the learner runs the pre-stage
   (``P/learner/rpc/pretrain``); its v1 becomes the champion, and its census is driven.
2. **collect**: actors drive ``registry:@champion``; the oracle workers answer what they flag;
   the phase ends when ``loop.takeovers`` takeovers are answered, or after ``loop.collect_s``
   with at least one. The answered takeovers are then fixed in the record (their ids).
3. **learn**: the learner runs a round on exactly those ids against the champion
   (``P/learner/rpc/round`` with a request id). Asking again after a restart is harmless: the
   request id finds the job, and the learner's round id (base, method, hyper-parameters,
   takeovers) finds a candidate already published; consuming is idempotent. So no takeover is
   lost or consumed twice.
4. **gate**: :func:`orchestrator.gate.run_gate`, the candidate against the champion, on the
   round's takeover families and the nominal ones; the verdict goes on the candidate's version,
   and a promote moves ``champion`` through the promotion path (compare-and-set against the
   champion the round began with: a repeat after a restart is a no-op). Actors swap to the new
   champion between episodes.
5. **census** (after a promotion): the new champion's census of the nominal families
   (:func:`orchestrator.gate.drive_census`), so that the next round's gate drives only its
   candidate; what the champion drove in its own gate is reused.
6. **done**: the round report (Markdown and JSON under ``<workdir>/loop/round-<n>/``).

The controller speaks only zenoh (the registry and queue clients, the learner's RPC); the
embedded launcher hosts it beside the roles it starts (:mod:`orchestrator.launch`), and
``corevla run --connect ENDPOINT`` runs it alone against a router.
"""

from __future__ import annotations

import enum
import hashlib
import json
import logging
import threading
import time
from pathlib import Path
from typing import Any, Callable

from pydantic import BaseModel, ConfigDict, Field

from corevla.config import CorevlaConfig
from corevla.durable import write_file_atomic
from corevla.errors import CorevlaError, NotFoundError, ServiceUnavailable
from corevla.learner_api import LearnerClient, PretrainRequest, RoundRequest
from corevla.registry_api import CHAMPION, AliasConflictError, Registry
from corevla.scenarios.suite import FamilyKind, ScenarioSuite
from corevla.takeover import ItemState, TakeoverQueue, all_answered

log = logging.getLogger(__name__)

Say = Callable[[str], None]


class Phase(enum.StrEnum):
    BOOTSTRAP = "bootstrap"
    COLLECT = "collect"
    LEARN = "learn"
    GATE = "gate"
    CENSUS = "census"
    DONE = "done"


class RoundState(BaseModel):
    """One round of the loop, as it stands (persisted at every transition)."""

    model_config = ConfigDict(extra="forbid")

    number: int
    phase: Phase = Phase.COLLECT
    champion: str = ""  # the champion the round started from
    started_at: float = Field(default_factory=time.time)
    phase_started_at: float = Field(default_factory=time.time)
    timings: dict[str, float] = {}  # phase -> seconds
    takeovers: list[str] = []  # fixed when collection ends
    families: dict[str, int] = {}  # takeovers per family
    episodes: int = 0  # episodes the actors reported while the round collected (where the launcher counts them)
    flagged: int = 0  # of which flagged a failure
    request_id: str = ""
    candidate: str | None = None
    learner: dict[str, Any] = {}  # the learner's job entry (metrics come from the candidate's record)
    verdict: str | None = None  # promote | reject | inconclusive | failed
    reasons: list[str] = []
    promoted: str | None = None
    report: str | None = None
    gate_seeds: dict[str, Any] = {}  # the seeds the gate drove: set, offset, pairs per family
    bank: dict[str, int] = {}  # what the gate added to the regression bank
    census_episodes: int = 0  # what the new champion's census drove after a promotion
    error: str | None = None


class LoopState(BaseModel):
    model_config = ConfigDict(extra="forbid")

    schema_: str = Field("corevla.loop/1", alias="schema")
    bootstrapped: str | None = None  # the version the pre-stage published, when the loop ran it
    bootstrap_s: float | None = None  # how long the pre-stage took [s]
    bootstrap_census_s: float | None = None  # how long the first champion's census took after it [s]
    rounds: list[RoundState] = []


class Controller:
    """The loop (see the module docstring).

    Args:
        cfg: the run config (``loop``, ``learner``, ``scenarios``).
        registry, queue: the registry and the takeover queue (zenoh clients in a run).
        learner: the learner worker's client.
        say: a line per transition.
        on_status: called with the current status dict whenever it changes (for the live view).
        collect_step: the serial loop's collection (one actor episode and the answers to what it
            flagged), called in the collect phase instead of waiting a poll for actors elsewhere.
    """

    def __init__(self, cfg: CorevlaConfig, registry: Registry, queue: TakeoverQueue, learner: LearnerClient, *,
                 say: Say | None = None, on_status: Callable[[dict], None] | None = None,
                 poll_s: float = 1.0, collect_step: Callable[[], None] | None = None) -> None:
        self.cfg, self.registry, self.queue, self.learner = cfg, registry, queue, learner
        self.say = say or log.info
        self.on_status = on_status
        self.poll_s = poll_s
        self.collect_step = collect_step
        self.dir = Path(cfg.run.workdir) / "loop"
        self.path = self.dir / "state.json"
        self.state = self.load()
        self.status: dict[str, Any] = {}
        self.scenarios = ScenarioSuite.default(cfg.scenarios.extra)

    # -- the durable record -----------------------------------------------------------------
    @staticmethod
    def load_state(cfg: CorevlaConfig) -> LoopState:
        """The loop record of ``cfg``'s workdir (empty when there is none)."""
        path = Path(cfg.run.workdir) / "loop" / "state.json"
        if not path.is_file():
            return LoopState()
        try:
            return LoopState.model_validate_json(path.read_bytes())
        except ValueError as exc:
            raise CorevlaError(f"{path}: not a loop record this version can read ({exc}); move it aside to "
                               "start the loop afresh") from exc

    def load(self) -> LoopState:
        return self.load_state(self.cfg)

    def save(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        write_file_atomic(self.path, self.state.model_dump_json(by_alias=True, indent=1).encode())

    def _enter(self, r: RoundState, phase: Phase) -> None:
        now = time.time()
        r.timings[r.phase.value] = r.timings.get(r.phase.value, 0.0) + now - r.phase_started_at
        r.phase, r.phase_started_at = phase, now
        self.save()
        self.say(f"round {r.number}: {phase.value}")
        self._status(r)

    def _status(self, r: RoundState | None, **extra) -> None:
        self.status = {"round": r.number if r else None, "phase": r.phase.value if r else "idle",
                       "champion": r.champion if r else None, "candidate": r.candidate if r else None,
                       "verdicts": [(x.number, x.candidate, x.verdict) for x in self.state.rounds if x.verdict][-5:],
                       **extra}
        if self.on_status:
            self.on_status(self.status)

    # -- the loop -------------------------------------------------------------------------------
    def run(self, rounds: int | None = None, stop: threading.Event | None = None) -> list[RoundState]:
        """Run rounds until ``rounds`` more are done (``loop.rounds``; 0: until ``stop``)."""
        stop = stop or threading.Event()
        target = self.cfg.loop.rounds if rounds is None else rounds
        done_before = sum(r.phase == Phase.DONE for r in self.state.rounds)
        for r in self.state.rounds:  # a round that ended just before a crash gets its report
            if r.phase == Phase.DONE and not (self.dir / f"round-{r.number}" / "round.md").is_file():
                self.finish(r)
        self.bootstrap(stop)
        while not stop.is_set() and (target == 0 or sum(r.phase == Phase.DONE for r in self.state.rounds)
                                     - done_before < target):
            r = self.current() or self.new_round()
            self.step(r, stop)
        return self.state.rounds

    def note_episode(self, flagged: bool) -> None:
        """Count an actor's episode towards the collecting round's takeover rate (saved with the
        round's next transition; episodes outside collection are not counted)."""
        r = self.current()
        if r is not None and r.phase == Phase.COLLECT:
            r.episodes += 1
            r.flagged += int(bool(flagged))

    def current(self) -> RoundState | None:
        return self.state.rounds[-1] if self.state.rounds and self.state.rounds[-1].phase != Phase.DONE else None

    def new_round(self) -> RoundState:
        champion = self.registry.resolve(f"@{CHAMPION}").label
        r = RoundState(number=len(self.state.rounds) + 1, champion=champion)
        self.state.rounds.append(r)
        self.save()
        self.say(f"round {r.number}: collect, champion {champion}")
        self._status(r)
        return r

    def bootstrap(self, stop: threading.Event) -> None:
        """Ask the learner for the pre-stage when the registry has no champion (and wait for it)."""
        try:
            self.registry.resolve(f"@{CHAMPION}")
            return
        except NotFoundError:
            if not self.cfg.loop.bootstrap:
                raise CorevlaError("the registry has no champion and loop.bootstrap is off: run `corevla pretrain` "
                                   "first, or set loop.bootstrap=true") from None
        t0 = time.time()
        self.say("bootstrap: the registry has no champion; the learner runs the pre-stage")
        self._status(None, phase=Phase.BOOTSTRAP.value)
        rid = "bootstrap"
        while not stop.is_set():
            self.learner.pretrain(PretrainRequest(request_id=rid))
            try:
                entry = self.learner.wait_job(rid, stop=stop, poll_s=self.poll_s,
                                              on_wait=lambda running: self._status(None, phase=Phase.BOOTSTRAP.value,
                                                                                   learner=running))
            except CorevlaError as exc:  # the learner restarted and lost the job: ask again
                self.say(f"bootstrap: {exc}; asking again")
                continue
            if not entry.get("ok"):
                raise CorevlaError(f"the pre-stage failed: {entry.get('error')}")
            try:  # the learner publishes; only the controller moves champion
                self.registry.set_alias(CHAMPION, entry["version"], expect="none", by="controller",
                                        why="first version: the pre-stage clone")
            except AliasConflictError:  # set meanwhile (a restart after the move): theirs stands
                pass
            self.state.bootstrapped = entry.get("version")
            self.state.bootstrap_s = time.time() - t0
            self.save()
            self.say(f"bootstrap: {entry.get('version')} is the champion ({time.time() - t0:.0f} s)")
            if self.cfg.loop.gate_census_seeds and not stop.is_set():
                t1 = time.time()
                self._census(entry["version"], None)
                self.state.bootstrap_census_s = time.time() - t1
                self.save()
            return

    def step(self, r: RoundState, stop: threading.Event) -> None:
        """Advance ``r`` by one phase (or wait a poll in collect)."""
        if r.phase == Phase.COLLECT:
            self.collect(r, stop)
        elif r.phase == Phase.LEARN:
            self.learn(r, stop)
        elif r.phase == Phase.GATE:
            self.gate(r)
        elif r.phase == Phase.CENSUS:
            self.census(r)
        if r.phase == Phase.DONE:
            self.finish(r)

    # -- the phases -----------------------------------------------------------------------------
    def collect(self, r: RoundState, stop: threading.Event) -> None:
        lc = self.cfg.loop
        while not stop.is_set():
            try:
                stats = self.queue.stats()
            except ServiceUnavailable as exc:
                self.say(f"queue unavailable: {exc}")
                stop.wait(self.poll_s)
                continue
            answered = stats.depth.get(ItemState.ANSWERED, 0)
            waited = time.time() - r.phase_started_at
            self._status(r, answered=answered, wanted=lc.takeovers, depth=stats.depth, collect_s=waited,
                         done=min(answered, lc.takeovers), total=lc.takeovers)
            if answered >= lc.takeovers or (waited >= lc.collect_s and answered >= 1):
                taken = all_answered(self.queue, limit=lc.takeovers if answered >= lc.takeovers else None)
                r.takeovers = [t.episode_id for t in taken]
                r.families = {}
                for t in taken:
                    fam = t.report.replay_key.family
                    r.families[fam] = r.families.get(fam, 0) + 1
                digest = hashlib.sha256(json.dumps([r.champion, sorted(r.takeovers)]).encode()).hexdigest()[:12]
                r.request_id = f"round-{r.number}-{digest}"
                self.say(f"round {r.number}: {len(r.takeovers)} takeovers "
                         f"({', '.join(f'{k} {v}' for k, v in sorted(r.families.items()))})")
                self._enter(r, Phase.LEARN)
                return
            if self.collect_step is not None:
                self.collect_step()
            else:
                stop.wait(self.poll_s)

    def refine_base(self, champion: str) -> str:
        """What the round's candidate is trained from (``loop.refine_from``): the champion, or the
        root of the champion's lineage (with ``learner.aggregate`` it learns from every takeover
        of the rounds on that lineage)."""
        if self.cfg.loop.refine_from == "champion":
            return champion
        ancestors = self.registry.lineage(champion).ancestors
        return ancestors[-1] if ancestors else champion

    def learn(self, r: RoundState, stop: threading.Event) -> None:
        req = RoundRequest(base=self.refine_base(r.champion), ids=r.takeovers, request_id=r.request_id)
        while not stop.is_set():
            try:
                self.learner.round(req)  # idempotent by request id
                entry = self.learner.wait_job(r.request_id, stop=stop, poll_s=self.poll_s,
                                              on_wait=lambda running: self._status(r, learner=running))
            except ServiceUnavailable as exc:
                self.say(f"learner unavailable: {exc}")
                stop.wait(self.poll_s)
                continue
            except CorevlaError as exc:
                if stop.is_set():
                    return
                self.say(f"round {r.number}: {exc}; asking again")
                continue
            r.learner = {k: v for k, v in entry.items() if k in ("ok", "version", "round", "consumed", "error",
                                                                 "round_dir")}
            if not entry.get("ok"):
                r.verdict, r.error = "failed", str(entry.get("error"))
                self.say(f"round {r.number}: the learner published nothing: {r.error}")
                self._enter(r, Phase.DONE)
                return
            r.candidate = entry["version"]
            self.say(f"round {r.number}: candidate {r.candidate}")
            self._enter(r, Phase.GATE)
            return

    def gate_suite(self, r: RoundState | None):
        """The suite round ``r``'s gate runs (None: the nominal families the gates judge, for a
        census; None back when there are none)."""
        from orchestrator.bench import load_suite

        lc = self.cfg.loop
        nominal = {f.name for f in self.scenarios.by_kind(FamilyKind.NOMINAL)}
        order = self.scenarios.names().index
        if r is None:  # the nominal families the rounds' gates judge
            families = sorted(nominal & set(lc.gate_families) if lc.gate_families else nominal, key=order)
        else:
            families = list(lc.gate_families) or sorted(set(r.families) | nominal, key=order)
        if not families:  # a census of no family
            return None
        name = "loop-census" if r is None else f"loop-round-{r.number}"
        return load_suite(None, self.scenarios, [f"name={name}", f"families={families}",
                                                 f"gate.look_seeds={lc.gate_look_seeds}",
                                                 f"gate.max_seeds={lc.gate_max_seeds}",
                                                 f"gate.pool_long_tail={str(lc.gate_pool_long_tail).lower()}",
                                                 f"gate.nominal_floor={lc.gate_nominal_floor}",
                                                 f"gate.floor_seeds={lc.gate_floor_seeds}",
                                                 f"gate.census.seeds={lc.gate_census_seeds}"])

    def gate(self, r: RoundState) -> None:
        from orchestrator.bench import resolve_policy
        from orchestrator.gate import lineage_root, record_verdict, round_seed_offset, run_gate
        from orchestrator.gate_report import write_reports

        suite = self.gate_suite(r)
        cand, base = resolve_policy(r.candidate, self.registry), resolve_policy(r.champion, self.registry)
        report = self.dir / f"round-{r.number}"
        report.mkdir(parents=True, exist_ok=True)
        self.say(f"round {r.number}: gate {cand.label} against {base.label} on {', '.join(suite.families)}")
        res = run_gate(self.cfg, cand, base, suite, say=self.say, seed_offset=round_seed_offset(r.number, suite),
                       root=lineage_root(base, self.registry), bank=self.queue,
                       progress=lambda label, d, t: self._status(r, gate=f"{label}: {d}/{t} episodes", done=d,
                                                                  total=t))
        write_reports(res, report, None)
        try:  # every episode the gate saw fail becomes a bank case; what versions passed is kept on them
            ack = self.queue.bank_record(res.outcomes)
            r.bank = {"cases_added": ack.cases_added, "outcomes_added": ack.outcomes_added}
        except CorevlaError as exc:  # the gate's verdict stands without it; the next gate records its own
            self.say(f"round {r.number}: the bank did not take the gate's outcomes: {exc}")
        t0 = time.time()
        try:
            record_verdict(res, self.registry, cand, base, promote=True, expect=r.champion)
        except AliasConflictError as exc:  # someone moved champion during the round: theirs stands
            res.reasons.append(f"not promoted: {exc}")
        r.timings["promote"] = time.time() - t0
        r.verdict, r.reasons, r.promoted = res.verdict.value, res.reasons, res.promoted
        r.report, r.gate_seeds = res.report, res.seeds
        self.say(f"round {r.number}: {res.verdict.value}" + (f" — {res.promoted}" if res.promoted else ""))
        self._enter(r, Phase.CENSUS if res.promoted and self.cfg.loop.gate_census_seeds else Phase.DONE)

    def census(self, r: RoundState) -> None:
        """The new champion's census (cached by content hash: a repeat after a restart drives nothing)."""
        r.census_episodes = self._census(r.candidate, r)
        self._enter(r, Phase.DONE)

    def _census(self, version: str, r: RoundState | None) -> int:
        """Drive ``version``'s census of the nominal families (what its first gate as the champion
        would drive) and bank what failed; a failure leaves it to that gate. Returns the episodes."""
        from orchestrator.bench import resolve_policy
        from orchestrator.gate import drive_census

        suite = self.gate_suite(None)
        if suite is None:  # the rounds' gates judge no nominal family
            return 0
        try:
            n, outcomes = drive_census(self.cfg, resolve_policy(version, self.registry), suite,
                                       say=self.say, progress=lambda label, d, t: self._status(
                                           r, **({} if r else {"phase": "census"}),
                                           gate=f"{label}: {d}/{t} episodes", done=d, total=t))
            if outcomes:
                self.queue.bank_record(outcomes)
            return n
        except CorevlaError as exc:  # the next gate drives it instead
            self.say(f"census of {version}: left to the next gate ({exc})")
            return 0

    def finish(self, r: RoundState) -> None:
        """The round report: takeovers per family, the learner's metrics, the gate, time per phase."""
        metrics = {}
        if r.candidate:
            try:
                metrics = self.registry.resolve(r.candidate).metrics
            except CorevlaError:
                pass
        doc = r.model_dump(mode="json") | {"learner_metrics": metrics}
        folder = self.dir / f"round-{r.number}"
        folder.mkdir(parents=True, exist_ok=True)
        write_file_atomic(folder / "round.json", json.dumps(doc, indent=1, default=str).encode())
        from corevla.viz.plots import load_rounds, round_history

        plot = round_history(load_rounds(self.dir, upto=r.number), folder / "rounds.png")
        gate_md = (folder / "gate.md").read_text() if (folder / "gate.md").is_file() else "(no gate: nothing to judge)\n"
        lines = [f"# Round {r.number}: {r.verdict or '-'}", "",
                 f"- champion at the start: {r.champion}; candidate: {r.candidate or '-'}"
                 + (f"; {r.promoted}" if r.promoted else ""),
                 f"- takeovers: {len(r.takeovers)} ("
                 + ", ".join(f"{k} {v}" for k, v in sorted(r.families.items())) + ")",
                 "- time per phase: " + ", ".join(f"{k} {v:.0f} s" for k, v in r.timings.items()),
                 *([f"- collection: {r.flagged} flagged in {r.episodes} episodes (takeover rate "
                    f"{r.flagged / r.episodes:.2f})"] if r.episodes else []),
                 *(["", "![success and driving score per family per round, the takeover rate per round](rounds.png)"]
                   if plot is not None else []),
                 *([f"- error: {r.error}"] if r.error else []), "",
                 "## Learner", "",
                 *[f"- {k}: {v:.4g}" if isinstance(v, float) else f"- {k}: {v}" for k, v in sorted(metrics.items())
                   if k.split("/")[0] in ("data", "pairs", "retention", "time") or k in ("train/loss",)], "",
                 "## Gate", "", gate_md]
        write_file_atomic(folder / "round.md", "\n".join(lines).encode())
        self._status(r)

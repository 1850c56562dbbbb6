"""One refinement round, end to end: takeovers → pairs → training → a published candidate.

A round is identified by its **data manifest**: the base version, the method, the
hyper-parameters and the takeovers (id and content hash). Before any training the manifest and
the answered takeovers (report and record) are written to
``<workdir>/learner/rounds/<round id>/``; the candidate is published with the tag ``round_id``
and only then are the takeovers marked consumed in the queue and the round marked done. So a
crash at any point leaves either nothing published (the round reruns from its manifest:
:func:`pending_rounds`, ``corevla learn --resume``, the learner worker at start) or the
published candidate, which a rerun finds by its tag instead of publishing twice. The registry
publishes atomically: there is never a half-written checkpoint.

:func:`run_round` runs the steps in order, each a plain function returning a typed result:
:func:`prepare_round` (base, hyper-parameters, round id, manifest) → :func:`round_data` (pairs
by replay, the retention set) → :func:`train_round` → :func:`measure_round` →
:func:`publish_round` → :func:`finish_round` (consume the takeovers, mark the round done).

Methods (same data, same learner; :class:`corevla.config.Method`):

- ``dpo``: preference loss + ``anchor`` x NLL of the takeover actions + ``kl`` x KL(pi || ref)
  on nominal retention states;
- ``dpo-no-anchor``: the preference loss alone (anchor = kl = 0), the ablation;
- ``bc``: HG-DAgger, supervised: the takeover states with the takeover actions, aggregated with
  the demonstrations.

Aggregation (``learner.aggregate``, on by default). A round learns from its own takeovers and
from those of every earlier round of this workdir whose base is on its base's lineage (the
base or an ancestor), promoted or not: DAgger's aggregated dataset. Without it a round saw only
its own 20 takeovers and forgot what the round before had fixed (a measured case: one family's
success fell from 0.70 to 0.18 in the next round). The earlier takeovers are replayed against
the round's base, so their pairs contrast the current policy with the takeover; they are listed
in the manifest (``aggregated``, saved in ``aggregated.jsonl``) and are part of the round id,
but only the round's own takeovers are marked consumed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import pydantic
import torch
from tensordict import TensorDict

from corevla.config import CorevlaConfig, Method
from corevla.durable import write_file_atomic
from corevla.errors import BadInputError, IntegrityError
from corevla import numerics
from corevla.policy.checkpoint import weights_bytes
from corevla.registry_api import Registry, SearchQuery, VersionDraft, VersionRecord, code_version, load_policy
from corevla.rpc import validation_problems
from corevla.scenarios import ScenarioSuite
from corevla.scenarios.suite import FamilyKind
from corevla.takeover import AnsweredTakeover, QueueItem, TakeoverQueue, all_answered
from corevla.curves import CURVES_DIR, Curves
from learner.data import load_dataset, save_dataset
from learner.demos import collect, nominal_tasks
from learner.pairs import NoPairsError, PairSet, build_pairs, record_sha256
from corevla.policy.network import check_spec
from learner.pretrain import demos_dir, save_demos
from learner.train import RoundParams, check_device, clone, dpo_round, drift, finite_metrics, fit_bc, pair_accuracy

log = logging.getLogger(__name__)

RETENTION_STATES = 4096  # at most this many nominal states in the retention set
TAKEOVERS_FILE = "takeovers.jsonl"
MAX_TAKEOVERS_FILE_BYTES = 256 << 20  # a --takeovers file beyond this is refused before it is read
AGGREGATED_FILE = "aggregated.jsonl"
Say = Callable[[str], None]


def round_params(cfg: CorevlaConfig, method: Method | str) -> RoundParams:
    """The hyper-parameters of ``method`` from the ``learner`` config section."""
    return RoundParams.from_config(cfg, method)


def rounds_dir(cfg: CorevlaConfig) -> Path:
    return Path(cfg.run.workdir) / "learner" / "rounds"


def read_takeovers(path: Path) -> list[AnsweredTakeover]:
    """Answered takeovers from a JSONL file (one per line), a JSON list, ``corevla queue show
    --json`` output (a queue item with its report and record), or a round folder (its
    ``takeovers.jsonl``)."""
    path = Path(path)
    if path.is_dir():
        path = path / TAKEOVERS_FILE
    if not path.is_file():
        raise BadInputError(f"--takeovers {path}: no such file")
    size = path.stat().st_size
    if size > MAX_TAKEOVERS_FILE_BYTES:
        raise BadInputError(f"--takeovers {path}: {size} bytes is over the {MAX_TAKEOVERS_FILE_BYTES}-byte limit")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise BadInputError(f"--takeovers {path}: not UTF-8 text ({exc})") from None
    docs: list = []
    try:
        whole = json.loads(text)
        docs = whole if isinstance(whole, list) else [whole]
    except RecursionError:  # the C parser refuses, cleanly, beyond the interpreter's recursion limit
        raise BadInputError(f"--takeovers {path}: JSON nested too deeply to parse") from None
    except ValueError:
        for n, line in enumerate(text.splitlines(), 1):
            if line.strip():
                try:
                    docs.append(json.loads(line))
                except ValueError as exc:
                    raise BadInputError(f"{path}:{n}: not JSON ({exc})") from None
                except RecursionError:
                    raise BadInputError(f"{path}:{n}: JSON nested too deeply to parse") from None
    out = []
    for n, doc in enumerate(docs, 1):
        try:
            if isinstance(doc, dict) and "state" in doc and "record" in doc:  # a queue item
                item = QueueItem.model_validate(doc)
                if item.record is None or item.report is None:
                    raise ValueError(f"queue item {item.id} is {item.state.value}, not answered")
                doc = {"report": item.report, "record": item.record}
            out.append(AnsweredTakeover.model_validate(doc))
        except pydantic.ValidationError as exc:  # its first line only says how many problems
            raise BadInputError(f"{path}: entry {n} is not an answered takeover (report and record): "
                                f"{validation_problems(exc)}") from None
        except ValueError as exc:
            raise BadInputError(f"{path}: entry {n} is not an answered takeover (report and record): {exc}") from None
    return out


def takeovers_from_queue(queue: TakeoverQueue, limit: int | None = None) -> list[AnsweredTakeover]:
    """The answered takeovers waiting in the queue (highest priority first), read a page at a time."""
    return all_answered(queue, limit)


def round_id(base: str, method: Method, hp: RoundParams, takeovers: Sequence[AnsweredTakeover]) -> str:
    doc = {"base": base, "method": Method(method).value, "hyperparams": hp.as_dict(),
           "takeovers": sorted((t.episode_id, record_sha256(t.record)) for t in takeovers)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def retention_set(cfg: CorevlaConfig, suite: ScenarioSuite, say: Say) -> TensorDict:
    """Nominal states: the pre-stage's demonstrations when this workdir has them, else a fresh
    ``retention_episodes`` idm episodes on nominal collection seeds (kept for the next round)."""
    where = demos_dir(cfg)
    try:
        demos, _ = load_dataset(where)
    except IntegrityError:
        nominal = suite.by_kind(FamilyKind.NOMINAL)
        n = cfg.learner.retention_episodes
        say(f"no demonstrations in {where}: collecting {n} idm episodes on nominal collection seeds")
        demos, summaries = collect(nominal_tasks(nominal, n), processes=cfg.learner.processes,
                                   extra_families=cfg.scenarios.extra)
        save_demos(cfg, demos, summaries, nominal)
    n = int(demos.batch_size[0])
    if n > RETENTION_STATES:
        g = torch.Generator().manual_seed(cfg.learner.seed)
        demos = demos[torch.randperm(n, generator=g)[:RETENTION_STATES]]
    return demos


def pending_rounds(cfg: CorevlaConfig) -> list[Path]:
    """Round folders with a manifest but not done (a crash, or a refused publish)."""
    root = rounds_dir(cfg)
    if not root.is_dir():
        return []
    return sorted(d for d in root.iterdir() if (d / "manifest.json").is_file() and not (d / "done.json").is_file())


def lineage(registry: Registry, record: VersionRecord) -> list[str]:
    """``record``'s label and every ancestor's, nearest first (through the first parent)."""
    out, seen = [record.label], {record.label}
    while record.parents and record.parents[0] not in seen:
        record = registry.resolve(record.parents[0])
        out.append(record.label)
        seen.add(record.label)
    return out


def earlier_takeovers(cfg: CorevlaConfig, registry: Registry, base: VersionRecord,
                      exclude: Sequence[str] = ()) -> list[AnsweredTakeover]:
    """The takeovers of the finished rounds of this workdir whose base is on ``base``'s lineage,
    oldest round first, each once, without those whose episode id is in ``exclude``."""
    root = rounds_dir(cfg)
    if not root.is_dir():
        return []
    on_lineage = set(lineage(registry, base))
    found = []
    for d in root.iterdir():
        try:
            manifest = json.loads((d / "manifest.json").read_text())
        except (OSError, ValueError):
            continue
        if (d / "done.json").is_file() and manifest.get("base") in on_lineage:
            found.append((float(manifest.get("created_at", 0.0)), d.name, d))
    out, seen = [], set(exclude)
    for _, _, d in sorted(found):
        for t in read_takeovers(d):
            if t.episode_id not in seen:
                seen.add(t.episode_id)
                out.append(t)
    return out


def round_source(directory: Path) -> str:
    """Where a round folder's takeovers came from (``queue``, a file, ``resume``)."""
    try:
        return str(json.loads((Path(directory) / "manifest.json").read_text()).get("source", ""))
    except (OSError, ValueError):
        return ""


# -- the steps ------------------------------------------------------------------------------
@dataclass(frozen=True)
class PreparedRound:
    """A round about to run: what it starts from, with which data and parameters, and where it lives."""

    round_id: str
    directory: Path
    base: VersionRecord
    reference: Any  # the frozen reference network (the base's weights)
    method: Method
    hp: RoundParams
    number: int  # the learner round (the base's round + 1)
    device: str
    source: str
    takeovers: tuple[AnsweredTakeover, ...]  # the round's own (consumed when it finishes)
    published: VersionRecord | None = None  # a rerun of a round that was already published
    earlier: tuple[AnsweredTakeover, ...] = ()  # aggregated from the lineage's earlier rounds

    @property
    def learned_from(self) -> tuple[AnsweredTakeover, ...]:
        return self.takeovers + self.earlier


@dataclass(frozen=True)
class RoundData:
    pairs: PairSet
    retention: TensorDict


@dataclass(frozen=True)
class TrainedRound:
    policy: Any  # the trained candidate network (CPU, eval mode)
    history: list[dict]  # one log row per epoch
    train_s: float


@dataclass(frozen=True)
class RoundResult:
    """What a round did: the version it published and what it consumed."""

    version: str
    parent: str
    round: int
    round_id: str
    method: Method
    metrics: dict[str, Any]
    consumed: list[str]
    round_dir: str
    resumed: bool = False
    takeovers: list[str] = field(default_factory=list)  # the round's own
    skipped: list[dict] = field(default_factory=list)
    history: list[dict] = field(default_factory=list)
    wall_s: float = 0.0
    aggregated: list[str] = field(default_factory=list)  # earlier rounds' takeovers it also learned from

    def to_json(self, history: bool = True) -> dict[str, Any]:
        doc = {"version": self.version, "parent": self.parent, "round": self.round, "round_id": self.round_id,
               "method": self.method.value, "metrics": self.metrics, "consumed": self.consumed,
               "round_dir": self.round_dir, "resumed": self.resumed, "takeovers": self.takeovers,
               "aggregated": self.aggregated, "skipped": self.skipped, "wall_s": self.wall_s}
        return doc | ({"history": self.history} if history else {})


def prepare_round(cfg: CorevlaConfig, registry: Registry, takeovers: Sequence[AnsweredTakeover], *,
                  base: str = "@champion", method: Method | str = Method.DPO, device: str | None = None,
                  hp: RoundParams | None = None, source: str = "file",
                  earlier: Sequence[AnsweredTakeover] | None = None) -> PreparedRound:
    """Resolve the base, fix the hyper-parameters and the round id, write the manifest and the
    takeovers before anything trains; find an earlier publish of the same round by its tag.

    ``earlier``: the aggregated takeovers (a resumed round passes its own list); None: the
    lineage's, found by :func:`earlier_takeovers` when ``learner.aggregate`` is on.

    Raises:
        BadInputError: no takeovers, a bad base or method, or a spec that does not fit.
    """
    device = device or cfg.learner.device
    check_device(device)
    method = Method(method)
    hp = hp or round_params(cfg, method)
    if not takeovers:
        raise BadInputError("no takeovers to learn from: the set is empty (answer some first: corevla takeover, "
                            "or give --takeovers FILE); nothing published")
    suite = ScenarioSuite.default(cfg.scenarios.extra)
    base_record = registry.resolve(base)  # a NotFoundError names the known versions
    reference, base_record = load_policy(registry, base_record.label)
    check_spec(reference.spec, suite)
    if earlier is None:
        earlier = (earlier_takeovers(cfg, registry, base_record, exclude=[t.episode_id for t in takeovers])
                   if cfg.learner.aggregate else [])
    rid = round_id(base_record.label, method, hp, [*takeovers, *earlier])
    rdir = rounds_dir(cfg) / rid
    number = (base_record.round or 0) + 1
    if not (rdir / "manifest.json").is_file():
        rdir.mkdir(parents=True, exist_ok=True)
        for name, items in ((TAKEOVERS_FILE, takeovers), (AGGREGATED_FILE, earlier)):
            write_file_atomic(rdir / name, "".join(t.model_dump_json(by_alias=True) + "\n" for t in items).encode())
        write_file_atomic(rdir / "manifest.json", json.dumps({
            "round_id": rid, "base": base_record.label, "method": method.value, "round": number, "source": source,
            "hyperparams": hp.as_dict(), "device": device, "created_at": time.time(),
            "takeovers": [{"id": t.episode_id, "sha256": record_sha256(t.record)} for t in takeovers],
            "aggregated": [{"id": t.episode_id, "sha256": record_sha256(t.record)} for t in earlier]},
            indent=1).encode())
    existing = registry.search(SearchQuery(name=base_record.name, tags={"round_id": rid}, limit=1))
    return PreparedRound(round_id=rid, directory=rdir, base=base_record, reference=reference, method=method, hp=hp,
                         number=number, device=device, source=source, takeovers=tuple(takeovers),
                         earlier=tuple(earlier), published=existing[0] if existing else None)


def round_data(cfg: CorevlaConfig, prep: PreparedRound, say: Say) -> RoundData:
    """Preference pairs regenerated by replaying the takeovers, and the nominal retention set.

    Raises:
        BadInputError: the takeovers give no pairs (the round is marked done, nothing published).
    """
    try:
        pairs = build_pairs(prep.learned_from, prep.reference, failure_window=cfg.learner.failure_window,
                            failure_window_weight=cfg.learner.failure_window_weight,
                            trajectory_pairs=cfg.learner.trajectory_pairs and prep.method != Method.BC,
                            processes=cfg.learner.processes, extra_families=cfg.scenarios.extra)
    except NoPairsError as exc:
        write_file_atomic(prep.directory / "done.json", json.dumps({"published": None, "why": str(exc)}).encode())
        raise BadInputError(f"{exc}; nothing published") from None
    _save_pairs(prep.directory / "pairs", pairs)
    retention = retention_set(cfg, ScenarioSuite.default(cfg.scenarios.extra), say)
    return RoundData(pairs=pairs, retention=retention)


def train_round(prep: PreparedRound, data: RoundData, on_epoch=None, on_step=None) -> TrainedRound:
    """Train a copy of the reference on the round's data (``bc``: supervised; else DPO);
    ``on_step`` gets every optimiser step's metrics (:class:`corevla.curves.Curves`)."""
    hp, pairs, retention = prep.hp, data.pairs, data.retention
    policy = clone(prep.reference)
    t0 = time.perf_counter()
    if prep.method == Method.BC:
        agg = torch.cat([TensorDict({"observation": pairs.anchor["observation"], "action": pairs.anchor["action"],
                                     "weight": pairs.anchor["weight"]}, batch_size=pairs.anchor.batch_size),
                         TensorDict({"observation": retention["observation"], "action": retention["action"],
                                     "weight": torch.ones(retention.batch_size[0])}, batch_size=retention.batch_size)])
        history = fit_bc(policy, agg, epochs=hp.epochs, lr=hp.lr, batch_size=hp.batch_size, seed=hp.seed,
                         device=prep.device, on_epoch=on_epoch, on_step=on_step)
    else:
        history = dpo_round(policy, prep.reference, pairs, retention, hp, device=prep.device, on_epoch=on_epoch,
                            on_step=on_step)
    train_s = time.perf_counter() - t0
    prep.reference.cpu()
    return TrainedRound(policy=policy.cpu().eval(), history=history, train_s=train_s)


def measure_round(prep: PreparedRound, data: RoundData, trained: TrainedRound) -> dict[str, Any]:
    """The candidate's metrics: the last epoch's losses, drift from the reference on the
    retention states, agreement with the chosen actions, the data's size, the timings."""
    m, hp = data.pairs.manifest, prep.hp
    last = {k: v for k, v in trained.history[-1].items() if k not in ("epoch", "wall_s")}
    return finite_metrics({
        **{f"train/{k}": v for k, v in last.items()},
        **{f"retention/{k}": v for k, v in drift(trained.policy, prep.reference, data.retention).items()},
        **{f"pairs/{k}": v for k, v in pair_accuracy(trained.policy, data.pairs).items()},
        "data/state_pairs": m["state_pairs"], "data/trajectory_pairs": m["trajectory_pairs"],
        "data/anchor_states": m["anchor_states"], "data/takeovers": len(m["takeovers"]),
        "data/aggregated": len(prep.earlier),
        "data/skipped": len(m["skipped"]), "time/train_s": trained.train_s,
        "time/pairs_per_s": m["state_pairs"] * hp.epochs / max(trained.train_s, 1e-9)})


def publish_round(cfg: CorevlaConfig, registry: Registry, prep: PreparedRound, data: RoundData,
                  trained: TrainedRound, metrics: dict[str, Any]) -> VersionRecord:
    """Publish the candidate with its lineage: parent, takeovers, hyper-parameters, metrics, tags."""
    m = data.pairs.manifest
    draft = VersionDraft(
        name=prep.base.name, parents=[prep.base.label], producer="learner", round=prep.number,
        data_manifest={"round_id": prep.round_id, "source": prep.source, "method": prep.method.value,
                       "takeovers": [{"id": e["id"], "sha256": e["sha256"], "family": e["family"],
                                      "pairs": e["pairs"], "states": e["states"]} for e in m["takeovers"]],
                       "aggregated": [t.episode_id for t in prep.earlier],
                       "skipped": m["skipped"],
                       "pairs": {k: m[k] for k in ("state_pairs", "trajectory_pairs", "anchor_states",
                                                   "failure_window", "failure_window_weight")},
                       "retention_states": int(data.retention.batch_size[0])},
        hyperparams={**prep.hp.as_dict(), "device": prep.device, **numerics.record(cfg.learner.threads)},
        metrics=metrics,
        config={"learner": cfg.learner.model_dump(mode="json")}, code_version=code_version(),
        tags={"round_id": prep.round_id, "method": prep.method.value, "stage": "refine"})
    return registry.publish(weights_bytes(trained.policy), prep.reference.spec.model_dump(mode="json"), draft)


def finish_round(prep: PreparedRound, record: VersionRecord, queue: TakeoverQueue | None, say: Say) -> list[str]:
    """Mark the round's takeovers consumed in ``queue`` (one call) and the round done; returns the ids consumed."""
    consumed: list[str] = []
    if queue is not None:
        res = queue.consume([t.episode_id for t in prep.takeovers], prep.number)
        consumed = res.consumed
        for item_id, why in res.skipped.items():  # not in this queue (a file-fed round), or consumed before
            say(f"takeover {item_id} not marked consumed: {why}")
        if consumed:
            say(f"marked {len(consumed)} takeovers consumed by round {prep.number} in the queue")
    write_file_atomic(prep.directory / "done.json", json.dumps({"published": record.label, "consumed": consumed,
                                                                "at": time.time()}).encode())
    return consumed


def run_round(cfg: CorevlaConfig, registry: Registry, takeovers: Sequence[AnsweredTakeover], *,
              base: str = "@champion", method: Method | str = Method.DPO, queue: TakeoverQueue | None = None,
              device: str | None = None, say: Say | None = None, hp: RoundParams | None = None,
              source: str = "file", on_epoch=None,
              earlier: Sequence[AnsweredTakeover] | None = None) -> RoundResult:
    """Run one round on ``takeovers`` against ``base``; publish the candidate; consume the
    takeovers in ``queue`` when given.

    Raises:
        BadInputError: no takeovers, no usable pairs, a bad base, or a spec that does not fit;
            nothing is published.
        TrainingDiverged: a non-finite loss; nothing is published.
    """
    say = say or log.info
    t_start = time.perf_counter()
    prep = prepare_round(cfg, registry, takeovers, base=base, method=method, device=device, hp=hp, source=source,
                         earlier=earlier)
    if prep.published is not None:
        rec = prep.published
        say(f"round {prep.round_id} was already published as {rec.label}; finishing it")
        consumed = finish_round(prep, rec, queue, say)
        return RoundResult(version=rec.label, parent=prep.base.label, round=prep.number, round_id=prep.round_id,
                           method=prep.method, metrics=rec.metrics, consumed=consumed, round_dir=str(prep.directory),
                           resumed=True, wall_s=time.perf_counter() - t_start)
    also = f" and {len(prep.earlier)} of its lineage's earlier rounds" if prep.earlier else ""
    say(f"round {prep.round_id}: {prep.method.value} on {len(takeovers)} takeovers{also} against "
        f"{prep.base.label}; replaying them")
    with numerics.fit_threads(cfg.learner.threads):  # the same weights on every machine (corevla.numerics)
        data = round_data(cfg, prep, say)
        m = data.pairs.manifest
        say(f"{m['state_pairs']} per-state pairs, {m['trajectory_pairs']} trajectory pairs, {m['anchor_states']} "
            f"anchor states, {data.retention.batch_size[0]} retention states; training ({prep.device}, "
            f"{cfg.learner.threads} threads)")
        shutil.rmtree(prep.directory / CURVES_DIR, ignore_errors=True)  # a rerun's curves start afresh
        curves = Curves(prep.directory / CURVES_DIR, "round", cfg.learner.curves)
        try:
            trained = train_round(prep, data, on_epoch=on_epoch, on_step=curves)
        finally:
            curves.close()
        metrics = measure_round(prep, data, trained)
    record = publish_round(cfg, registry, prep, data, trained, metrics)
    say(f"published {record.label} (parent {prep.base.label}, round {prep.number})")
    consumed = finish_round(prep, record, queue, say)
    return RoundResult(version=record.label, parent=prep.base.label, round=prep.number, round_id=prep.round_id,
                       method=prep.method, metrics=metrics, consumed=consumed, round_dir=str(prep.directory),
                       takeovers=[t.episode_id for t in prep.takeovers], skipped=m["skipped"],
                       history=trained.history, wall_s=time.perf_counter() - t_start,
                       aggregated=[t.episode_id for t in prep.earlier])


def resume_round(cfg: CorevlaConfig, registry: Registry, directory: Path, *, queue: TakeoverQueue | None = None,
                 device: str | None = None, say: Say | None = None) -> RoundResult:
    """Rerun an unfinished round from its manifest (same base, method, hyper-parameters, takeovers)."""
    manifest = json.loads((Path(directory) / "manifest.json").read_text())
    hp = RoundParams.from_manifest(manifest["hyperparams"])
    agg = Path(directory) / AGGREGATED_FILE
    earlier = read_takeovers(agg) if agg.is_file() and agg.stat().st_size else []
    return run_round(cfg, registry, read_takeovers(directory), base=manifest["base"], method=manifest["method"],
                     queue=queue, device=device, say=say, hp=hp, source=manifest.get("source", "resume"),
                     earlier=earlier)


def _save_pairs(directory: Path, pairs: PairSet) -> None:
    """The round's pairs as memory-mapped TensorDicts (state, anchor, trajectory) with the manifest."""
    save_dataset(directory / "state", pairs.state, {"kind": "state_pairs", **pairs.manifest})
    save_dataset(directory / "anchor", pairs.anchor, {"kind": "anchor_states"})
    if pairs.trajectory is not None:
        save_dataset(directory / "trajectory", pairs.trajectory, {"kind": "trajectory_pairs"})

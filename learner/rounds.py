"""One refinement round, end to end: takeovers → pairs → training → a published candidate.

A round is identified by its **data manifest**: the base version, the method, the
hyper-parameters and the takeovers (id and content hash). Before any training the manifest and
the takeover records are written to ``<workdir>/learner/rounds/<round id>/``; the candidate is
published with the tag ``round_id`` and only then are the takeovers marked consumed in the
queue and the round marked done. So a crash at any point leaves either nothing published (the
round reruns from its manifest: :func:`pending_rounds`, ``corevla learn --resume``, the learner
worker at start) or the published candidate, which a rerun finds by its tag instead of
publishing twice. The registry publishes atomically: there is never a half-written checkpoint.

Methods (same data, same learner):

- ``dpo``: preference loss + ``anchor`` x NLL of the takeover actions + ``kl`` x KL(pi || ref)
  on nominal retention states;
- ``dpo-no-anchor``: the preference loss alone (anchor = kl = 0), the ablation;
- ``bc``: HG-DAgger, supervised: the takeover states with the takeover actions, aggregated with
  the demonstrations.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Sequence

import torch
from tensordict import TensorDict

from corevla.config import CorevlaConfig
from corevla.durable import write_file_atomic
from corevla.errors import CorevlaError
from corevla.policy.checkpoint import weights_bytes
from corevla.registry_api import Registry, SearchQuery, VersionDraft, code_version, load_policy
from corevla.scenarios import ScenarioSuite
from corevla.scenarios.suite import FamilyKind
from corevla.takeover import ItemState, QueueError, TakeoverRecord
from learner.data import DataError, load_dataset, save_dataset
from learner.demos import collect, nominal_tasks
from learner.pairs import NoPairsError, PairSet, build_pairs, record_sha256
from learner.pretrain import check_spec, demos_dir, save_demos
from learner.train import RoundParams, check_device, clone, dpo_round, drift, finite_metrics, fit_bc, pair_accuracy

log = logging.getLogger(__name__)

METHODS = ("dpo", "bc", "dpo-no-anchor")
RETENTION_STATES = 4096  # at most this many nominal states in the retention set
Say = Callable[[str], None]


class RoundError(CorevlaError):
    """A round that cannot run: no data to learn from, a bad base, a spec that does not fit."""

    exit_code = 2


def round_params(cfg: CorevlaConfig, method: str) -> RoundParams:
    """The hyper-parameters of ``method`` from the ``learner`` config section."""
    if method not in METHODS:
        raise RoundError(f"--method {method!r}: expected one of {', '.join(METHODS)}")
    lc = cfg.learner
    hp = RoundParams(method=method, loss=lc.loss, beta=lc.beta, label_smoothing=lc.label_smoothing,
                     anchor=lc.anchor, kl=lc.kl, epochs=lc.epochs, lr=lc.lr, batch_size=lc.batch_size,
                     max_grad_norm=lc.max_grad_norm, seed=lc.seed)
    if method == "dpo-no-anchor":
        hp = replace(hp, anchor=0.0, kl=0.0)
    return hp


def rounds_dir(cfg: CorevlaConfig) -> Path:
    return Path(cfg.run.workdir) / "learner" / "rounds"


def read_takeovers(path: Path) -> list[TakeoverRecord]:
    """Takeover records from a JSONL file (one record per line), a JSON list, ``corevla queue show
    --json`` output (its ``record``), or a round folder (its ``takeovers.jsonl``)."""
    path = Path(path)
    if path.is_dir():
        path = path / "takeovers.jsonl"
    if not path.is_file():
        raise RoundError(f"--takeovers {path}: no such file")
    text = path.read_text()
    docs: list = []
    try:
        whole = json.loads(text)
        docs = whole if isinstance(whole, list) else [whole]
    except ValueError:
        for n, line in enumerate(text.splitlines(), 1):
            if line.strip():
                try:
                    docs.append(json.loads(line))
                except ValueError as exc:
                    raise RoundError(f"{path}:{n}: not JSON ({exc})") from None
    out = []
    for n, doc in enumerate(docs, 1):
        if isinstance(doc, dict) and "record" in doc and "takeover_actions" not in doc:
            doc = doc["record"]  # a queue item
        try:
            out.append(TakeoverRecord.model_validate(doc))
        except Exception as exc:
            raise RoundError(f"{path}: entry {n} is not a takeover record: {str(exc).splitlines()[0]}") from None
    return out


def records_from_queue(queue, limit: int | None = None) -> list[TakeoverRecord]:
    """The answered takeovers waiting in the queue (highest priority first)."""
    items = queue.ls(ItemState.ANSWERED, limit=limit or 10000)
    records = []
    for it in items:
        full = queue.show(it.id)
        if full.record is not None:
            records.append(full.record)
    return records


def round_id(base: str, method: str, hp: RoundParams, records: Sequence[TakeoverRecord]) -> str:
    doc = {"base": base, "method": method, "hyperparams": hp.as_dict(),
           "takeovers": sorted((r.episode_id, record_sha256(r)) for r in records)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def retention_set(cfg: CorevlaConfig, suite: ScenarioSuite, say: Say) -> TensorDict:
    """Nominal states: the pre-stage's demonstrations when this workdir has them, else a fresh
    ``retention_episodes`` idm episodes on nominal collection seeds (kept for the next round)."""
    where = demos_dir(cfg)
    try:
        demos, _ = load_dataset(where)
    except DataError:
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


def resume_round(cfg: CorevlaConfig, registry: Registry, directory: Path, *, queue=None, device: str | None = None,
                 say: Say | None = None) -> dict[str, Any]:
    """Rerun an unfinished round from its manifest (same base, method, hyper-parameters, takeovers)."""
    manifest = json.loads((Path(directory) / "manifest.json").read_text())
    hp = RoundParams(**manifest["hyperparams"])
    return run_round(cfg, registry, read_takeovers(directory), base=manifest["base"], method=manifest["method"],
                     queue=queue, device=device, say=say, hp=hp, source=manifest.get("source", "resume"))


def run_round(cfg: CorevlaConfig, registry: Registry, records: Sequence[TakeoverRecord], *, base: str = "@champion",
              method: str = "dpo", queue=None, device: str | None = None, say: Say | None = None,
              hp: RoundParams | None = None, source: str = "file", on_epoch=None) -> dict[str, Any]:
    """Run one round on ``records`` against ``base``; publish the candidate; consume the takeovers
    in ``queue`` (a :class:`~corevla.queue_client.QueueClient`) when given.

    Raises:
        RoundError: no takeovers, no usable pairs, a bad base, or a spec that does not fit; nothing
            is published.
        TrainingDiverged: a non-finite loss; nothing is published.
    """
    say = say or log.info
    t_start = time.perf_counter()
    device = device or cfg.learner.device
    check_device(device)
    hp = hp or round_params(cfg, method)
    if not records:
        raise RoundError("no takeovers to learn from: the set is empty (answer some first: corevla takeover, "
                         "or give --takeovers FILE); nothing published")
    suite = ScenarioSuite.default(cfg.scenarios.extra)
    base_record = registry.resolve(base)  # UnknownReferenceError names the known versions
    reference, base_record = load_policy(registry, base_record.label)
    check_spec(reference.spec, suite)
    rid = round_id(base_record.label, method, hp, records)
    rdir = rounds_dir(cfg) / rid
    round_no = (base_record.round or 0) + 1
    if not (rdir / "manifest.json").is_file():
        rdir.mkdir(parents=True, exist_ok=True)
        write_file_atomic(rdir / "takeovers.jsonl",
                          "".join(r.model_dump_json(by_alias=True) + "\n" for r in records).encode())
        write_file_atomic(rdir / "manifest.json", json.dumps({
            "round_id": rid, "base": base_record.label, "method": method, "round": round_no, "source": source,
            "hyperparams": hp.as_dict(), "device": device, "created_at": time.time(),
            "takeovers": [{"id": r.episode_id, "sha256": record_sha256(r)} for r in records]}, indent=1).encode())
    existing = registry.search(SearchQuery(name=base_record.name, tags={"round_id": rid}, limit=1))
    if existing:
        say(f"round {rid} was already published as {existing[0].label}; finishing it")
        return _finish(cfg, rdir, existing[0], records, round_no, queue, say, resumed=True,
                       summary={"version": existing[0].label, "metrics": existing[0].metrics})
    say(f"round {rid}: {method} on {len(records)} takeovers against {base_record.label}; replaying them")
    try:
        pairs = build_pairs(records, reference, failure_window=cfg.learner.failure_window,
                            failure_window_weight=cfg.learner.failure_window_weight,
                            trajectory_pairs=cfg.learner.trajectory_pairs and method != "bc",
                            processes=cfg.learner.processes, extra_families=cfg.scenarios.extra)
    except NoPairsError as exc:
        write_file_atomic(rdir / "done.json", json.dumps({"published": None, "why": str(exc)}).encode())
        raise RoundError(f"{exc}; nothing published") from None
    _save_pairs(rdir / "pairs", pairs)
    retention = retention_set(cfg, suite, say)
    m = pairs.manifest
    say(f"{m['state_pairs']} per-state pairs, {m['trajectory_pairs']} trajectory pairs, {m['anchor_states']} "
        f"anchor states, {retention.batch_size[0]} retention states; training ({device})")
    policy = clone(reference)
    t0 = time.perf_counter()
    if method == "bc":
        agg = torch.cat([TensorDict({"observation": pairs.anchor["observation"], "action": pairs.anchor["action"],
                                     "weight": pairs.anchor["weight"]}, batch_size=pairs.anchor.batch_size),
                         TensorDict({"observation": retention["observation"], "action": retention["action"],
                                     "weight": torch.ones(retention.batch_size[0])}, batch_size=retention.batch_size)])
        history = fit_bc(policy, agg, epochs=hp.epochs, lr=hp.lr, batch_size=hp.batch_size, seed=hp.seed,
                         device=device, on_epoch=on_epoch)
    else:
        history = dpo_round(policy, reference, pairs, retention, hp, device=device, on_epoch=on_epoch)
    train_s = time.perf_counter() - t0
    policy = policy.cpu().eval()
    reference = reference.cpu()
    last = {k: v for k, v in history[-1].items() if k not in ("epoch", "wall_s")}
    metrics = finite_metrics({**{f"train/{k}": v for k, v in last.items()},
                              **{f"retention/{k}": v for k, v in drift(policy, reference, retention).items()},
                              **{f"pairs/{k}": v for k, v in pair_accuracy(policy, pairs).items()},
                              "data/state_pairs": m["state_pairs"], "data/trajectory_pairs": m["trajectory_pairs"],
                              "data/anchor_states": m["anchor_states"], "data/takeovers": len(m["takeovers"]),
                              "data/skipped": len(m["skipped"]), "time/train_s": train_s,
                              "time/pairs_per_s": m["state_pairs"] * hp.epochs / max(train_s, 1e-9)})
    draft = VersionDraft(
        name=base_record.name, parents=[base_record.label], producer="learner", round=round_no,
        data_manifest={"round_id": rid, "source": source, "method": method,
                       "takeovers": [{"id": e["id"], "sha256": e["sha256"], "family": e["family"],
                                      "pairs": e["pairs"], "states": e["states"]} for e in m["takeovers"]],
                       "skipped": m["skipped"],
                       "pairs": {k: m[k] for k in ("state_pairs", "trajectory_pairs", "anchor_states",
                                                   "failure_window", "failure_window_weight")},
                       "retention_states": int(retention.batch_size[0])},
        hyperparams={**hp.as_dict(), "device": device}, metrics=metrics,
        config={"learner": cfg.learner.model_dump(mode="json")}, code_version=code_version(),
        tags={"round_id": rid, "method": method, "stage": "refine"})
    record = registry.publish(weights_bytes(policy), reference.spec.model_dump(mode="json"), draft)
    say(f"published {record.label} (parent {base_record.label}, round {round_no})")
    summary = {"version": record.label, "parent": base_record.label, "round": round_no, "round_id": rid,
               "method": method, "metrics": metrics, "history": history,
               "takeovers": [e["id"] for e in m["takeovers"]], "skipped": m["skipped"],
               "wall_s": time.perf_counter() - t_start}
    return _finish(cfg, rdir, record, records, round_no, queue, say, resumed=False, summary=summary)


def _finish(cfg, rdir: Path, record, records, round_no: int, queue, say: Say, *, resumed: bool, summary: dict) -> dict:
    consumed: list[str] = []
    if queue is not None:
        waiting = []
        for r in records:
            try:
                if queue.show(r.episode_id).state == ItemState.ANSWERED:
                    waiting.append(r.episode_id)
            except QueueError as exc:  # not in this queue (a file-fed round): nothing to mark
                say(f"takeover {r.episode_id} not marked consumed: {exc}")
        if waiting:
            consumed = queue.consume(waiting, round_no)
            say(f"marked {len(consumed)} takeovers consumed by round {round_no} in the queue")
    write_file_atomic(rdir / "done.json", json.dumps({"published": record.label, "consumed": consumed,
                                                      "at": time.time()}).encode())
    return {**summary, "version": record.label, "consumed": consumed, "resumed": resumed, "round_dir": str(rdir)}


def _save_pairs(directory: Path, pairs: PairSet) -> None:
    """The round's pairs as memory-mapped TensorDicts (state, anchor, trajectory) with the manifest."""
    save_dataset(directory / "state", pairs.state, {"kind": "state_pairs", **pairs.manifest})
    save_dataset(directory / "anchor", pairs.anchor, {"kind": "anchor_states"})
    if pairs.trajectory is not None:
        save_dataset(directory / "trajectory", pairs.trajectory, {"kind": "trajectory_pairs"})

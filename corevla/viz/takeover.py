"""A takeover as a Rerun recording: the episode up to the takeover, then both futures.

The two futures are re-simulated from the report's replay key (bit-exact replay): the
policy's own actions to the end (its failing path) and the record's takeover actions from
``start_step`` (the takeover's path). Up to the takeover both share ``world/before``; from
the takeover step on they are ``world/policy`` and ``world/takeover``, each with its path
coloured by speed (the paper's before/after figure). The takeover's attention target is
outlined, and the step where the actions first differ is an event on the timeline.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np
import rerun as rr

from corevla.config import DetectorsSection
from corevla.episode.recording import read_episode
from corevla.episode.rollout import run_episode
from corevla.episode.takeover import ScriptedPolicy
from corevla.scenarios import ACTIONS
from corevla.schemas import FailureReport
from corevla.takeover import QueueItem, TakeoverRecord
from corevla.viz.episode import (APP_ID, TIMELINE, Branch, ViewError, episode_blueprint, episode_bounds, log_episode,
                                 log_lanes)

__all__ = ["divergence_step", "load_takeover_file", "view_takeover"]

_POLICY_TINT = (235, 90, 70)
_TARGET = (255, 160, 0)


def load_takeover_file(path: Path) -> tuple[FailureReport, TakeoverRecord]:
    """A takeover from a file: a queue item as ``corevla queue show ID --json`` prints it (an
    answered item carries its report and record), or ``{"report": ..., "record": ...}``."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ViewError(f"{path}: not a readable JSON takeover file ({exc})") from None
    if not isinstance(doc, dict) or "report" not in doc or "record" not in doc:
        raise ViewError(f"{path}: expected a JSON object with 'report' and 'record' (the output of "
                        f"`corevla queue show ID --json` for an answered item)")
    if doc.get("record") is None:
        raise ViewError(f"{path}: the item has no takeover record (state {doc.get('state', '?')}): only answered "
                        f"or consumed items can be viewed as takeovers")
    try:
        if "state" in doc:
            item = QueueItem.model_validate(doc)
            return item.report, item.record
        return FailureReport.model_validate(doc["report"]), TakeoverRecord.model_validate(doc["record"])
    except ValueError as exc:
        raise ViewError(f"{path}: not a valid takeover ({exc})") from None


def divergence_step(report: FailureReport, record: TakeoverRecord) -> int:
    """The first decision step where the takeover's action differs from the policy's."""
    own = report.replay_key.actions
    for k, a in enumerate(record.takeover_actions):
        i = record.start_step + k
        if i >= len(own) or own[i] != a:
            return i
    return record.start_step + len(record.takeover_actions)


def view_takeover(report: FailureReport, record: TakeoverRecord, suite, detectors: DetectorsSection | None = None,
                  work: Path | None = None) -> tuple[rr.RecordingStream, object, dict]:
    """Re-simulate both futures and build the recording; returns (recording, blueprint, facts)."""
    key = report.replay_key
    try:
        fam = suite.get(key.family)
    except Exception as exc:  # noqa: BLE001 - unknown family: the suite's own message names the choices
        raise ViewError(f"takeover {report.episode_id}: {exc}") from None
    detectors = detectors or DetectorsSection()
    start = int(record.start_step)
    with tempfile.TemporaryDirectory(prefix="corevla-view-", dir=work) as tmp:
        runs = {}
        for name, actions in (("policy", list(key.actions)), ("takeover", list(key.actions[:start]) + list(record.takeover_actions))):
            res = run_episode(fam, key.seed, ScriptedPolicy(actions, version=name), detectors,
                              config_overrides=key.config, record_dir=Path(tmp) / name)
            runs[name] = (res, read_episode(res.mcap_path))
    pol_res, pol_ep = runs["policy"]
    tk_res, tk_ep = runs["takeover"]
    if pol_res.digest != key.digest:
        raise ViewError(f"takeover {report.episode_id}: the replay does not reproduce the reported episode "
                        f"(digest {pol_res.digest[:12]}… against {key.digest[:12]}…): a different highway-env or "
                        f"scenario definition")
    rec = rr.RecordingStream(APP_ID, recording_id=f"takeover-{report.episode_id}")
    log_lanes(rec, pol_ep.lanes)
    before = [s for s in pol_ep.steps if s["step"] < start]
    prefix = dataclasses.replace(pol_ep, steps=before, failures=[], summary=None)
    log_episode(rec, prefix, Branch(root="world/before", plots="plots/policy", label="before takeover"))
    t_start = next((float(s["time"]) for s in pol_ep.steps if s["step"] >= start), 0.0)
    rec.set_time(TIMELINE, duration=t_start)
    rec.log("world/before", rr.Clear(recursive=True))
    failure_uid = None
    for d in report.detections:
        if (d.detail or {}).get("other_uid") is not None:
            failure_uid = str(d.detail["other_uid"])
            break
    drawn_p = log_episode(rec, pol_ep, Branch(root="world/policy", plots="plots/policy", label="policy",
                                               tint=_POLICY_TINT), from_step=start, failure_uid=failure_uid)
    drawn_t = log_episode(rec, tk_ep, Branch(root="world/takeover", plots="plots/takeover", label="takeover"),
                          from_step=start)
    target = record.attention_target
    if target is not None and target.uid is not None:
        at = next((s for s in tk_ep.steps if s["step"] >= start), None)
        veh = next((v for v in (at or {}).get("vehicles", []) if str(v["id"]) == str(target.uid)), None)
        if veh is not None:
            rec.set_time(TIMELINE, duration=t_start)
            rec.log("world/takeover/attention_target", rr.Boxes2D(
                centers=[[veh["x"], veh["y"]]], half_sizes=[[veh["length"] / 2 + 0.9, veh["width"] / 2 + 0.9]],
                colors=[_TARGET], radii=0.2, labels=[f"attention target {target.uid} ({target.kind}"
                                                     + (f", TTC {target.ttc:.1f} s" if target.ttc is not None else "")
                                                     + ")"], draw_order=28.0))
    div = divergence_step(report, record)
    t_div = next((float(s["time"]) for s in pol_ep.steps if s["step"] >= div), t_start)
    rec.set_time(TIMELINE, duration=t_div)
    own = key.actions[div] if div < len(key.actions) else None
    took = record.takeover_actions[div - start] if 0 <= div - start < len(record.takeover_actions) else None
    rec.log("log", rr.TextLog(f"divergence at step {div} (t={t_div:.1f} s): policy "
                              f"{ACTIONS[own] if own is not None else 'ended'}, takeover "
                              f"{ACTIONS[took] if took is not None else '-'}", level=rr.TextLogLevel.WARN))
    rec.set_time(TIMELINE, duration=0.0)
    rec.log("log", rr.TextLog(f"takeover {report.episode_id}: {key.family} seed {key.seed}, {report.reason.value} at "
                              f"step {report.step}; {record.worker_kind.value} {record.worker_id} takes over at step "
                              f"{start}: {record.outcome.value}", level=rr.TextLogLevel.INFO))
    title = f"takeover {report.episode_id[:12]}: {key.family} seed {key.seed}"
    x0 = next((float(s["ego"]["x"]) for s in pol_ep.steps if s["step"] >= start), float(drawn_p["path"][0][0]))
    x1 = drawn_p["failure_x"] if drawn_p["failure_x"] is not None else float(drawn_p["path"][-1][0])
    focus = (min(x0, x1) - 20.0, max(x0, x1) + 60.0)
    bp = episode_blueprint(episode_bounds([drawn_p["path"], drawn_t["path"]], pol_ep.lanes, focus),
                           ["plots/policy", "plots/takeover"], title, policy_outputs=False)
    facts = {"start_step": start, "divergence_step": div, "policy_success": pol_res.success,
             "takeover_success": tk_res.success, "policy_steps": pol_res.steps, "takeover_steps": tk_res.steps,
             "paths": {"policy": np.asarray(drawn_p["path"]).tolist(), "takeover": np.asarray(drawn_t["path"]).tolist()}}
    return rec, bp, facts

"""Valid documents of every wire message and every op's request, as JSON-ready dicts.

The hostile-input and fuzz tests start from these and break them; each is checked against its
model (``test_fuzz.test_the_valid_documents_are_valid``) so a schema change shows up here.
"""

from __future__ import annotations

import copy
from typing import Any

from corevla.registry_api import GateAnnotation
from corevla.schemas import Detection, EpisodeSummary, FailureReport, HeartbeatMessage, ReplayKey
from corevla.takeover import AnsweredTakeover, TakeoverRecord, report_sha256

SHA = "ab" * 32


def replay_key() -> dict[str, Any]:
    return {"schema": "corevla.replay_key/1", "family": "cut-in", "family_source": None, "env_id": "corevla-cut-in-v0",
            "config": {"duration": 20, "traffic": {"count": 3}}, "seed": 7, "actions": [1, 3, 1],
            "policy_version": "idm", "versions": {"corevla": "0.1", "highway-env": "1.10"}, "digest": SHA,
            "step_digests": [SHA, SHA, SHA, SHA]}


def detection() -> dict[str, Any]:
    return {"reason": "near_miss", "step": 2, "time": 1.0, "severity": 0.6, "score": 0.8, "detail": {"ttc": 0.8}}


def failure_report() -> dict[str, Any]:
    return {"schema": "corevla.failure_report/1", "episode_id": "0123456789abcdef01234567", "sender": "actor-0",
            "reason": "collision", "severity": 0.9, "step": 3, "time": 1.5, "policy_version": "idm",
            "trigger_score": 4.2, "detections": [detection()], "replay_key": replay_key(),
            "metrics": {"success": False, "min_ttc": None, "route_completion": 0.4}, "created_at": 1.7e9,
            "situation": {"ego": {"x": 10.0, "speed": 25.0}}}


def episode_summary() -> dict[str, Any]:
    return {"schema": "corevla.episode_summary/1", "episode_id": "0123456789abcdef01234567", "sender": "actor-0",
            "family": "cut-in", "seed": 7, "policy_version": "idm", "success": False, "failure_reason": "collision",
            "flagged": True, "steps": 3, "digest": SHA, "metrics": {"driving_score": 0.3}, "mcap_path": None,
            "wall_s": 0.25}


def heartbeat() -> dict[str, Any]:
    return {"role": "actor", "id": "actor-0", "seq": 12, "time": 1.7e9, "progress": {"state": "running"}}


def takeover_record(report: dict[str, Any] | None = None) -> dict[str, Any]:
    sha = report_sha256(FailureReport.model_validate(report)) if report is not None else SHA
    return {"schema": "corevla.takeover_record/2", "episode_id": "0123456789abcdef01234567", "report_sha256": sha,
            "worker_id": "oracle-0", "worker_kind": "oracle", "lease_id": "lease-1", "start_step": 1,
            "takeover_actions": [0, 4], "policy_actions": [1, None], "outcome": "recovered", "outcome_reason": None,
            "success": True, "failure_reason": None, "digest": SHA, "steps": 3,
            "attention_target": {"uid": 4, "kind": "vehicle", "ttc": 1.2, "gap": 6.5, "how": "lowest-ttc"},
            "tries": [{"start_step": 1, "success": True, "failure_reason": None, "steps": 3}],
            "timings": {"wall_s": 0.5}, "note": ""}


def answered_takeover() -> dict[str, Any]:
    report = failure_report()
    return {"schema": "corevla.answered_takeover/1", "report": report, "record": takeover_record(report)}


def gate_annotation() -> dict[str, Any]:
    return {"verdict": "promote", "report": "gate/round-1.json", "at": 1.7e9, "detail": {"looks": 2}}


#: model -> a valid document of it
MESSAGES: dict[type, Any] = {
    ReplayKey: replay_key, Detection: detection, FailureReport: failure_report, EpisodeSummary: episode_summary,
    HeartbeatMessage: heartbeat, TakeoverRecord: takeover_record, AnsweredTakeover: answered_takeover,
    GateAnnotation: gate_annotation,
}

_DRAFT = {"name": "policy", "parents": ["v1"], "producer": "dpo", "round": 1, "data_manifest": {"takeovers": []},
          "hyperparams": {"lr": 3e-4}, "metrics": {"success": 0.9}, "config": {}, "code_version": "abc",
          "tags": {"stage": "round"}}

#: service -> op -> a valid request document
REQUESTS: dict[str, dict[str, dict[str, Any]]] = {
    "queue": {
        "ping": {}, "submit": {"report": failure_report()},
        "claim": {"worker_id": "oracle-0", "kind": "oracle", "takeover_before_s": 3.0},
        "extend": {"lease_id": "lease-1"}, "release": {"lease_id": "lease-1", "reason": "busy"},
        "reject": {"lease_id": "lease-1", "reason": "bad report"}, "answer": {"record": takeover_record()},
        "answered": {"limit": 10, "after": None}, "consume": {"ids": ["a", "b"], "round": 2},
        "stats": {"window_s": 60.0}, "ls": {"state": "pending", "limit": 5}, "show": {"id": "a"},
        "bank_record": {"outcomes": [{"family": "cut-in", "seed": 7, "version": "policy@v2", "success": False,
                                      "driving_score": 0.4, "reason": "collision", "source": "gate", "at": 1.7e9}]},
        "bank_cases": {"family": "cut-in", "limit": 10}, "bank_case": {"family": "cut-in", "seed": 7},
        "bank_stats": {},
    },
    "registry": {
        "ping": {}, "resolve": {"ref": "@champion"}, "versions": {"name": "policy"}, "lineage": {"ref": "v2"},
        "search": {"name": "policy", "tags": {"stage": "round"}, "producer": "dpo", "since": 0.0, "until": None,
                   "metrics": ["success>=0.5"], "limit": 10},
        "diff": {"a": "v1", "b": "v2"}, "aliases": {"name": None},
        "set_alias": {"alias": "champion", "ref": "v2", "expect": "policy@v1", "force": False, "via_promotion": True,
                      "by": "gate", "why": "promoted"},
        "alias_history": {"alias": "champion", "name": "policy"},
        "alias_at": {"alias": "champion", "at": 1.7e9, "name": "policy"},
        "annotate_gate": {"ref": "v2", "gate": gate_annotation()}, "has_blob": {"sha256": SHA},
        "publish": {"sha256": SHA, "size": 10, "spec": {"arch": "ego-attention"}, "draft": _DRAFT},
        "verify": {}, "gc": {"dry_run": True, "keep_days": 30.0},
    },
    "learner": {
        "ping": {}, "status": {}, "round": {"method": "dpo", "base": "@champion", "ids": ["a"], "request_id": "r-1"},
        "pretrain": {"request_id": "p-1"},
    },
}


def doc(model: type) -> dict[str, Any]:
    """A fresh valid document of ``model``."""
    return MESSAGES[model]()


def request(service: str, name: str) -> dict[str, Any]:
    """A fresh valid request document of op ``name`` of ``service``."""
    return copy.deepcopy(REQUESTS[service][name])

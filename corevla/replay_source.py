"""Where ``corevla replay`` finds a replay key: an episode MCAP or a JSON document.

An MCAP file holds the key's header (family, config, seed, versions) as its first record, the
action and state digest of every step, and the full key in its summary. A truncated file
(an actor killed mid-episode) has no summary: the key is rebuilt from the header and the
steps that survived, and the replay checks those steps.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from corevla.errors import ReplayError
from corevla.schemas import ReplayKey, WireError, decode


@dataclass(frozen=True)
class ReplaySource:
    key: ReplayKey
    complete: bool
    problem: str | None


def _from_mcap(path: Path) -> ReplaySource:
    from corevla.episode.recording import RecordingError, read_episode

    try:
        ep = read_episode(path)
    except RecordingError as exc:
        raise ReplayError(f"cannot read {path}: {exc}") from None
    if ep.summary and "replay_key" in ep.summary:
        return ReplaySource(ReplayKey.model_validate(ep.summary["replay_key"]), ep.complete, ep.problem)
    if not ep.replay_key:
        raise ReplayError(f"{path}: no replay key could be recovered ({ep.problem or 'no corevla.replay_key record'})")
    steps = [s for s in ep.steps if "digest" in (s.get("ego") or {})]
    actions = [s["action"]["action_index"] for s in steps if s.get("action")]
    digests = [s["ego"]["digest"] for s in steps]
    if not digests:
        raise ReplayError(f"{path}: the replay key header survived but no step did ({ep.problem})")
    n = min(len(actions), len(digests))
    key = ReplayKey(**ep.replay_key, actions=actions[:n], digest="", step_digests=digests[: n + 1] if len(digests) > n else digests[:n])
    note = f"{ep.problem or 'incomplete recording'}; replaying the {n} recovered step(s)"
    return ReplaySource(key, False, note)


def _from_json(path: Path) -> ReplaySource:
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ReplayError(f"cannot read {path} as JSON: {exc}") from None
    if isinstance(doc, dict) and isinstance(doc.get("failure_report"), dict):
        doc = doc["failure_report"]
    if isinstance(doc, dict) and isinstance(doc.get("replay_key"), dict):
        doc = doc["replay_key"]
    try:
        return ReplaySource(decode(json.dumps(doc), ReplayKey), True, None)
    except WireError as exc:
        raise ReplayError(f"{path}: not a replay key, failure report or rollout output: {exc}") from None


def load_replay_source(path: Path) -> ReplaySource:
    """Read a replay key from ``path`` (``.mcap`` or JSON)."""
    if not path.exists():
        raise ReplayError(f"{path}: no such file")
    with open(path, "rb") as f:
        magic = f.read(8)
    if path.suffix == ".mcap" or magic.startswith(b"\x89MCAP"):
        return _from_mcap(path)
    return _from_json(path)

"""Where ``corevla replay`` finds a replay key: an episode MCAP or a JSON document.

An MCAP file holds the key's header (family, config, seed, versions) as its first record, the
action and state digest of every step, and the full key in its summary. A truncated file
(an actor killed mid-episode) has no summary: the key is rebuilt from the header and the
steps that survived, and the replay checks those steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pydantic

from corevla.errors import ReplayError
from corevla.schemas import ReplayKey, WireError, parse_json

MAX_KEY_FILE_BYTES = 16 << 20  # a JSON replay-key file (key, failure report, rollout output) beyond this is refused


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
    if isinstance(ep.summary, dict) and "replay_key" in ep.summary:
        key = _key(ep.summary["replay_key"], f"{path}: the summary holds no valid replay key")
        return ReplaySource(key, ep.complete, ep.problem)
    if not ep.replay_key:
        raise ReplayError(f"{path}: no replay key could be recovered ({ep.problem or 'no corevla.replay_key record'})")
    if not isinstance(ep.replay_key, dict):
        raise ReplayError(f"{path}: the replay key header is a {type(ep.replay_key).__name__}; expected a JSON object")
    steps = [s for s in ep.steps if isinstance(s.get("ego"), dict) and "digest" in s["ego"]]
    actions = [s["action"].get("action_index") for s in steps if isinstance(s.get("action"), dict)]
    digests = [s["ego"]["digest"] for s in steps]
    if not digests:
        raise ReplayError(f"{path}: the replay key header survived but no step did ({ep.problem})")
    n = min(len(actions), len(digests))
    doc = {**ep.replay_key, "actions": actions[:n], "digest": "",
           "step_digests": digests[: n + 1] if len(digests) > n else digests[:n]}
    key = _key(doc, f"{path}: no valid replay key from the header and the {n} recovered step(s)")
    note = f"{ep.problem or 'incomplete recording'}; replaying the {n} recovered step(s)"
    return ReplaySource(key, False, note)


def _key(doc: Any, what: str) -> ReplayKey:
    """``doc`` (from a file) as a replay key; else a :class:`ReplayError`: ``what``, then the problems."""
    try:
        return ReplayKey.model_validate(doc)
    except pydantic.ValidationError as exc:
        from corevla.rpc import validation_problems

        raise ReplayError(f"{what}: {validation_problems(exc)}") from None


def _from_json(path: Path) -> ReplaySource:
    try:
        size = path.stat().st_size
        if size > MAX_KEY_FILE_BYTES:
            raise ReplayError(f"{path}: {size} bytes is over the {MAX_KEY_FILE_BYTES}-byte limit of a replay-key file")
        doc = parse_json(path.read_bytes(), str(path), limit=MAX_KEY_FILE_BYTES)
    except OSError as exc:
        raise ReplayError(f"cannot read {path}: {exc}") from None
    except WireError as exc:
        raise ReplayError(f"cannot read {path} as JSON: {exc}") from None
    if isinstance(doc, dict) and isinstance(doc.get("failure_report"), dict):
        doc = doc["failure_report"]
    if isinstance(doc, dict) and isinstance(doc.get("replay_key"), dict):
        doc = doc["replay_key"]
    return ReplaySource(_key(doc, f"{path}: not a replay key, failure report or rollout output"), True, None)


def load_replay_source(path: Path) -> ReplaySource:
    """Read a replay key from ``path`` (``.mcap`` or JSON)."""
    if not path.exists():
        raise ReplayError(f"{path}: no such file")
    try:
        with open(path, "rb") as f:
            magic = f.read(8)
    except OSError as exc:
        raise ReplayError(f"cannot read {path}: {exc}") from None
    if path.suffix == ".mcap" or magic.startswith(b"\x89MCAP"):
        return _from_mcap(path)
    return _from_json(path)

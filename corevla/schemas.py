"""Wire contracts: typed, versioned, size-limited messages shared by every role.

Every message is a frozen pydantic model with a ``schema`` tag (``corevla.<name>/<version>``)
and is encoded as compact JSON. :func:`encode` refuses a message over
:data:`MAX_MESSAGE_BYTES`; :func:`decode` turns bytes into a model or raises
:class:`WireError` naming what was wrong, so a role can reply with an error and keep serving.
Bytes from outside are only ever parsed as JSON (:func:`decode`, :func:`parse_json`), never
unpickled; every parse is size-limited first.
"""

from __future__ import annotations

import enum
import hashlib
import json
from typing import Any, Literal, TypeVar

import pydantic
from pydantic import BaseModel, ConfigDict, Field

from corevla.errors import WireError

MAX_MESSAGE_BYTES = 512 * 1024
#: An episode id is also a file name (``<run>/failures/<id>.json``): no separators, no leading dot.
EPISODE_ID_PATTERN = r"^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,127}$"


class FailureReason(enum.StrEnum):
    """Why an episode was flagged."""

    COLLISION = "collision"
    OFFROAD = "offroad"
    DEADLOCK = "deadlock"
    NEAR_MISS = "near_miss"
    UNCERTAINTY = "uncertainty"
    TIMEOUT = "timeout"  # an outcome (route not completed in time), never a detector's flag

    @property
    def terminal(self) -> bool:
        """Whether this failure ends the episode."""
        return self in (FailureReason.COLLISION, FailureReason.OFFROAD, FailureReason.DEADLOCK)


class _Message(BaseModel):
    # NaN and infinity are not JSON: a message that took them would encode them as null, and the
    # copy a receiver stores or forwards would no longer decode
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class ReplayKey(_Message):
    """Everything needed to re-simulate an episode bit for bit, and the digest that proves it.

    ``step_digests[k]`` digests the simulator state at decision step k (k = 0 is the reset
    state); ``actions[k]`` is the meta-action taken at step k; ``digest`` is the head of the
    hash chain over all steps.
    """

    schema_: Literal["corevla.replay_key/1"] = Field("corevla.replay_key/1", alias="schema")
    family: str
    family_source: str | None = None
    env_id: str
    config: dict[str, Any]
    seed: int
    actions: list[int]
    policy_version: str
    versions: dict[str, str]
    digest: str
    step_digests: list[str]

    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)

    @property
    def episode_id(self) -> str:
        """A stable id of the episode: hash of what determines it (the idempotency key)."""
        core = {"family": self.family, "config": self.config, "seed": self.seed, "actions": self.actions,
                "policy_version": self.policy_version}
        return hashlib.sha256(json.dumps(core, sort_keys=True).encode()).hexdigest()[:24]


class Detection(_Message):
    """One detector firing: at which step, how bad (severity in [0, 1]) and its raw score."""

    reason: FailureReason
    step: int
    time: float  # [s]
    severity: float = Field(ge=0.0, le=1.0)
    score: float
    detail: dict[str, Any] = {}


class FailureReport(_Message):
    """A flagged episode, routed to the takeover queue: the worst detection and its replay key."""

    schema_: Literal["corevla.failure_report/1"] = Field("corevla.failure_report/1", alias="schema")
    episode_id: str = Field(pattern=EPISODE_ID_PATTERN)
    sender: str  # the actor that flagged it
    reason: FailureReason
    severity: float = Field(ge=0.0, le=1.0)
    step: int
    time: float
    policy_version: str
    trigger_score: float
    detections: list[Detection]
    replay_key: ReplayKey
    metrics: dict[str, Any]
    created_at: float  # unix time [s]
    situation: dict[str, Any] = {}  # the state at the worst detection (see corevla.episode.rollout.situation)

    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)


class EpisodeSummary(_Message):
    """What an actor publishes after every episode (flagged or not)."""

    schema_: Literal["corevla.episode_summary/1"] = Field("corevla.episode_summary/1", alias="schema")
    episode_id: str
    sender: str
    family: str
    seed: int
    policy_version: str
    success: bool
    failure_reason: FailureReason | None
    flagged: bool = False  # a failure report was made (sent to the takeover queue, or on the failure key)
    steps: int
    digest: str
    metrics: dict[str, Any]
    mcap_path: str | None = None
    wall_s: float

    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)


class HeartbeatMessage(BaseModel):
    """A role's progress heartbeat (``corevla.transport.Heartbeat``) as a reader sees it; fields
    it does not know are ignored, so a sender may add some."""

    model_config = ConfigDict(frozen=True, extra="ignore", allow_inf_nan=False)

    role: str = Field(min_length=1, max_length=200)
    id: str = Field(min_length=1, max_length=200)
    seq: int = 0
    time: float = 0.0  # unix time [s]
    progress: dict[str, Any] = {}


M = TypeVar("M", bound=BaseModel)


def encode(msg: BaseModel) -> bytes:
    """Compact JSON bytes of a message; raises :class:`WireError` when over the size limit."""
    data = msg.model_dump_json(by_alias=True).encode()
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"{type(msg).__name__} is {len(data)} bytes; the limit is {MAX_MESSAGE_BYTES}")
    return data


def _as_bytes(data: bytes | bytearray | memoryview | str, what: str, limit: int) -> bytes:
    """``data`` as bytes, refused before any copy or parse when over ``limit`` bytes."""
    if len(data) > limit:  # a str has at least as many bytes as characters
        raise WireError(f"{what} of {len(data)} bytes is over the {limit}-byte limit")
    raw = data.encode("utf-8", "surrogatepass") if isinstance(data, str) else bytes(data)
    if len(raw) > limit:
        raise WireError(f"{what} of {len(raw)} bytes is over the {limit}-byte limit")
    return raw


def decode(data: bytes | str, model: type[M], *, limit: int = MAX_MESSAGE_BYTES) -> M:
    """Parse and validate a message of at most ``limit`` bytes; raises :class:`WireError` naming every problem."""
    raw = _as_bytes(data, f"{model.__name__} message", limit)
    try:
        return model.model_validate_json(raw)
    except pydantic.ValidationError as exc:
        from corevla.rpc import validation_problems

        raise WireError(f"malformed {model.__name__}: {validation_problems(exc)}") from exc


def parse_json(data: bytes | str, what: str, *, limit: int = MAX_MESSAGE_BYTES) -> Any:
    """The JSON value of ``data`` (bytes or text from outside, at most ``limit`` bytes).

    Raises:
        WireError: naming ``what``, when ``data`` is over the limit, not UTF-8, not JSON, or
            nested too deeply to parse.
    """
    raw = _as_bytes(data, what, limit)
    try:
        return json.loads(raw)
    except RecursionError:  # the C parser refuses, cleanly, beyond the interpreter's recursion limit
        raise WireError(f"{what}: JSON nested too deeply to parse") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
        raise WireError(f"{what}: not JSON ({exc})") from None

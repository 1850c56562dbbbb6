"""The takeover contracts: queue items and their lifecycle, takeover records, errors.

A flagged episode (:class:`~corevla.schemas.FailureReport`) becomes a queue item; a worker
(oracle or human) claims it under a lease, replays the episode to a point before the
failure, takes over, and answers with a :class:`TakeoverRecord`. The queue verifies the
record by re-simulation before it commits it. Lifecycle::

    pending ──claim──▶ claimed ──answer──▶ answered ──consume(round N)──▶ consumed
       ▲                  │ lease expired / release
       └──────────────────┘ (after max_attempts claims, or reject: dead, with the reasons)
"""

from __future__ import annotations

import enum
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from corevla.errors import CorevlaError
from corevla.rpc import ServiceUnavailable
from corevla.schemas import FailureReport


class QueueError(CorevlaError):
    """A takeover-queue operation that cannot be carried out."""

    exit_code = 1
    kind = "queue"


class UnknownItemError(QueueError):
    exit_code = 2
    kind = "unknown_item"


class LeaseError(QueueError):
    """An answer, extension or release for a lease that is unknown, expired or someone else's."""

    exit_code = 4
    kind = "lease"


class AnswerRejected(QueueError):
    """An answer whose actions do not replay to the claimed episode, or whose outcome does not hold."""

    exit_code = 5
    kind = "answer_rejected"


class QueueUnavailable(QueueError, ServiceUnavailable):
    exit_code = 1
    kind = "service"


class SkipItem(Exception):
    """Raised by a worker's answer function: give the item back to the queue (release)."""


class RejectItem(Exception):
    """Raised by a worker's answer function: the report is bad (reject: dead-lettered)."""


def queue_error_from_wire(doc: dict[str, Any]) -> Exception:
    from corevla.rpc import RequestError

    kinds = {c.kind: c for c in (QueueError, UnknownItemError, LeaseError, AnswerRejected, QueueUnavailable)}
    kinds["bad_request"] = RequestError
    return kinds.get(str(doc.get("type")), QueueError)(str(doc.get("message", "queue error")))


class WorkerKind(str, enum.Enum):
    ORACLE = "oracle"
    HUMAN = "human"


class ItemState(str, enum.Enum):
    PENDING = "pending"
    CLAIMED = "claimed"
    ANSWERED = "answered"
    CONSUMED = "consumed"
    DEAD = "dead"


class TakeoverOutcome(str, enum.Enum):
    RECOVERED = "recovered"  # the takeover avoided the failure (verified by re-simulation)
    UNRECOVERABLE = "unrecoverable"  # no takeover from any tried point avoided it


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)


class AttentionTarget(_Model):
    """The object the takeover reacted to (e.g. lowest time to collision at the takeover point)."""

    uid: int | None
    kind: str
    ttc: float | None = None  # [s]
    gap: float | None = None  # [m]
    how: str = "lowest-ttc"  # "failure-object", "lowest-ttc", "nearest", or "clicked" (a human)


class TakeoverTry(_Model):
    start_step: int
    success: bool
    failure_reason: str | None
    steps: int


class TakeoverRecord(_Model):
    """A worker's answer to one failure report (the oracle's and the human's have this shape).

    ``takeover_actions[k]`` is the meta-action at decision step ``start_step + k`` of the
    episode; before ``start_step`` the episode replays the report's own actions.
    ``policy_actions[k]`` is what the reporting policy chose at the same state when known.
    """

    schema_: Literal["corevla.takeover_record/1"] = Field("corevla.takeover_record/1", alias="schema")
    episode_id: str
    report: FailureReport
    worker_id: str
    worker_kind: WorkerKind
    lease_id: str
    start_step: int = Field(ge=0)
    takeover_actions: list[int]
    policy_actions: list[int | None] = []
    outcome: TakeoverOutcome
    outcome_reason: str | None = None  # why unrecoverable / what the final failure was
    success: bool  # the takeover episode met the family's success condition
    failure_reason: str | None = None  # of the takeover episode, when it failed
    digest: str = ""  # trajectory digest of the takeover episode
    steps: int = 0
    attention_target: AttentionTarget | None = None
    tries: list[TakeoverTry] = []
    timings: dict[str, float] = {}  # claimed_at, started_at, finished_at, wall_s, …
    note: str = ""


class QueueItem(_Model):
    """One queue entry as the service reports it."""

    id: str  # the report's episode id
    state: ItemState
    family: str
    reason: str
    severity: float
    priority: float
    cluster: str
    attempts: int
    submitted_at: float
    updated_at: float
    lease_worker: str | None = None
    lease_expires: float | None = None
    consumed_round: int | None = None
    dead_reason: str | None = None
    history: list[dict[str, Any]] = []  # [{"state", "at", "detail"}]
    report: FailureReport | None = None
    record: TakeoverRecord | None = None


class Claim(_Model):
    """What a worker gets from ``claim``: the report, under a lease until ``lease_expires``."""

    item_id: str
    lease_id: str
    lease_expires: float
    attempts: int
    report: FailureReport
    takeover_before_s: float  # how long before the failure the worker should take over [s]


class SubmitAck(_Model):
    item_id: str
    created: bool  # False: it was already there (an idempotent resubmission)
    state: ItemState

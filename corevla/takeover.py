"""The takeover contracts: queue items and their lifecycle, takeover records, the queue's
protocol and its typed requests, errors.

A flagged episode (:class:`~corevla.schemas.FailureReport`) becomes a queue item; a worker
(oracle or human) claims it under a lease, replays the episode to a point before the
failure, takes over, and answers with a :class:`TakeoverRecord`. The queue verifies the
record by re-simulation before it commits it. Lifecycle::

    pending ──claim──▶ claimed ──answer──▶ answered ──consume(round N)──▶ consumed
       ▲                  │ lease expired / release
       └──────────────────┘ (after max_attempts claims, or reject: dead, with the reasons)

Every role programs against :class:`TakeoverQueue`. Two implementations keep the same
contract: the queue's store (``takeover.queue_store.QueueStore``, the single owner of the
database) and the zenoh client (:class:`corevla.queue_client.QueueClient`) of the queue
service. One contract test suite runs against both.
"""

from __future__ import annotations

import enum
import hashlib
from typing import Any, Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field, model_validator

from corevla.bank import Bank
from corevla.errors import CorevlaError, ExitCode
from corevla.rpc import Request
from corevla.schemas import FailureReport


class LeaseError(CorevlaError):
    """An answer, extension or release for a lease that is unknown, expired or someone else's."""

    exit_code = ExitCode.LEASE
    kind = "lease"


class AnswerRejected(CorevlaError):
    """An answer whose actions do not replay to the claimed episode, or whose outcome does not hold."""

    exit_code = ExitCode.ANSWER_REJECTED
    kind = "answer_rejected"


class SkipItem(Exception):
    """Raised by a worker's answer function: give the item back to the queue (release)."""


class RejectItem(Exception):
    """Raised by a worker's answer function: the report is bad (reject: dead-lettered)."""


class WorkerKind(enum.StrEnum):
    ORACLE = "oracle"
    HUMAN = "human"


class ItemState(enum.StrEnum):
    PENDING = "pending"
    CLAIMED = "claimed"
    ANSWERED = "answered"
    CONSUMED = "consumed"
    DEAD = "dead"


class TakeoverOutcome(enum.StrEnum):
    RECOVERED = "recovered"  # the takeover avoided the failure (verified by re-simulation)
    UNRECOVERABLE = "unrecoverable"  # no takeover from any tried point avoided it


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)


class _Sent(_Model):
    # what a worker sends: NaN and infinity are not JSON (they would be stored as null, and the
    # stored answer would no longer read back)
    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True, allow_inf_nan=False)


def report_sha256(report: FailureReport) -> str:
    """The content hash a takeover record names its report by."""
    return hashlib.sha256(report.model_dump_json(by_alias=True).encode()).hexdigest()


class AttentionTarget(_Sent):
    """The object the takeover reacted to (e.g. lowest time to collision at the takeover point)."""

    uid: int | None
    kind: str
    ttc: float | None = None  # [s]
    gap: float | None = None  # [m]
    how: str = "lowest-ttc"  # "failure-object", "lowest-ttc", "nearest", or "clicked" (a human)


class TakeoverTry(_Sent):
    start_step: int
    success: bool
    failure_reason: str | None
    steps: int


class TakeoverRecord(_Sent):
    """A worker's answer to one failure report (the oracle's and the human's have this shape).

    The report itself is not repeated: ``episode_id`` and ``report_sha256`` name it (the queue
    keeps it). ``takeover_actions[k]`` is the meta-action at decision step ``start_step + k``
    of the episode; before ``start_step`` the episode replays the report's own actions.
    ``policy_actions[k]`` is what the reporting policy chose at the same state when known.
    """

    schema_: Literal["corevla.takeover_record/2"] = Field("corevla.takeover_record/2", alias="schema")
    episode_id: str
    report_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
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

    @model_validator(mode="before")
    @classmethod
    def _from_version_1(cls, data: Any) -> Any:
        """A ``corevla.takeover_record/1`` (which carried a copy of its report) reads as this version."""
        if isinstance(data, dict) and data.get("schema") == "corevla.takeover_record/1" and "report" in data:
            data = {k: v for k, v in data.items() if k != "report"} | {
                "schema": "corevla.takeover_record/2", "report_sha256": report_sha256(
                    FailureReport.model_validate(data["report"]))}
        return data

    def answers(self, report: FailureReport) -> bool:
        """Whether this record answers ``report`` (same episode, same content)."""
        return self.episode_id == report.episode_id and self.report_sha256 == report_sha256(report)


class AnsweredTakeover(_Model):
    """A report and the record that answered it: what the learner learns from."""

    schema_: Literal["corevla.answered_takeover/1"] = Field("corevla.answered_takeover/1", alias="schema")
    report: FailureReport
    record: TakeoverRecord

    @model_validator(mode="before")
    @classmethod
    def _from_record_version_1(cls, data: Any) -> Any:
        """A ``corevla.takeover_record/1`` alone (it carried its report) reads as an answered takeover."""
        if isinstance(data, dict) and data.get("schema") == "corevla.takeover_record/1" and "report" in data:
            return {"report": data["report"], "record": data}
        return data

    @model_validator(mode="after")
    def _matches(self) -> AnsweredTakeover:
        if not self.record.answers(self.report):
            raise ValueError(f"the record of {self.record.episode_id} does not answer report {self.report.episode_id} "
                             f"(report SHA-256 {report_sha256(self.report)[:12]}…, the record names "
                             f"{self.record.report_sha256[:12]}…)")
        return self

    @property
    def episode_id(self) -> str:
        return self.report.episode_id


class QueueItem(_Model):
    """One queue entry as the queue reports it."""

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
    history: list[dict[str, Any]] = []  # [{"state", "at", "worker", "detail"}]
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


class TakeoverPage(_Model):
    """One page of answered takeovers, highest priority first; ``next`` continues after it."""

    items: list[AnsweredTakeover]
    next: str | None = None  # the cursor of the next page; None: this was the last


class ConsumeResult(_Model):
    consumed: list[str]  # marked consumed by this call
    skipped: dict[str, str] = {}  # id -> why it was not (unknown, not answered)


class QueueStats(_Model):
    depth: dict[str, int]  # items per state
    oldest_pending_age_s: float | None
    answers_per_minute: dict[str, float]  # per worker kind, over the last window_s
    window_s: float
    round: int  # the learner round the next answers count towards
    clusters: int
    by_family: dict[str, dict[str, int]]  # family -> pending, answered, dead
    budgets: dict[str, int]  # answers per round per worker kind (missing: unlimited)

    @property
    def open(self) -> int:
        """Items a worker still has to answer (pending or claimed)."""
        return self.depth.get(ItemState.PENDING, 0) + self.depth.get(ItemState.CLAIMED, 0)


# -- the typed requests of the queue service (see takeover.service) ---------------------------
class SubmitRequest(Request):
    report: FailureReport


class ClaimRequest(Request):
    worker_id: str = Field(min_length=1, max_length=200)
    kind: WorkerKind
    takeover_before_s: float | None = Field(None, ge=0)


class LeaseRequest(Request):
    lease_id: str = Field(min_length=1)
    reason: str = "released"


class AnswerRequest(Request):
    record: TakeoverRecord


class ConsumeRequest(Request):
    ids: list[str]
    round: int = Field(ge=0)


class StatsRequest(Request):
    window_s: float = Field(600.0, gt=0)


class LsRequest(Request):
    state: ItemState | None = None
    limit: int = Field(100, ge=1, le=100_000)


class ShowRequest(Request):
    id: str = Field(min_length=1)


class AnsweredRequest(Request):
    limit: int = Field(100, ge=1, le=1000)
    after: str | None = None


# -- the protocol -----------------------------------------------------------------------------
class TakeoverQueue(Bank, Protocol):
    """What every role may ask of the takeover queue, on its store or over zenoh (the regression
    bank's ops included: :class:`corevla.bank.Bank`)."""

    def submit(self, report: FailureReport) -> SubmitAck:
        """Queue a flagged episode; committed before it returns; idempotent by episode id."""

    def claim(self, worker_id: str, kind: WorkerKind, takeover_before_s: float | None = None) -> Claim | None:
        """The highest-priority pending item under a new lease, or None (empty, or the budget is spent)."""

    def extend(self, lease_id: str) -> float:
        """Extend a current lease; returns its new expiry (unix time [s])."""

    def release(self, lease_id: str, reason: str = "released") -> QueueItem:
        """Give a claimed item back (it counts as an attempt)."""

    def reject(self, lease_id: str, reason: str) -> QueueItem:
        """Dead-letter a claimed item whose report is bad."""

    def answer(self, record: TakeoverRecord) -> QueueItem:
        """Commit a worker's answer (refused unless the lease is current and the record holds)."""

    def answered(self, limit: int = 100, after: str | None = None) -> TakeoverPage:
        """A page of answered takeovers (report and record), highest priority first."""

    def consume(self, ids: list[str], round_: int) -> ConsumeResult:
        """Mark answered items as used by learner round ``round_``; the others are skipped, with why."""

    def stats(self, window_s: float = 600.0) -> QueueStats: ...

    def ls(self, state: ItemState | None = None, limit: int = 100) -> list[QueueItem]: ...

    def show(self, item_id: str) -> QueueItem: ...

    def close(self) -> None: ...


def all_answered(queue: TakeoverQueue, limit: int | None = None, page: int = 100) -> list[AnsweredTakeover]:
    """Every answered takeover waiting in ``queue`` (at most ``limit``), highest priority first,
    read a page at a time."""
    out: list[AnsweredTakeover] = []
    after = None
    while limit is None or len(out) < limit:
        want = page if limit is None else min(page, limit - len(out))
        got = queue.answered(limit=want, after=after)
        out += got.items
        if got.next is None or not got.items:
            break
        after = got.next
    return out

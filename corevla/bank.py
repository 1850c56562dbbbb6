"""The regression bank's contract: every episode the loop has seen fail, kept as a gate case.

A **case** is a (family, seed) some policy was seen to fail (or nearly fail) on: flagged by an
actor while collecting, failed in a gate or a benchmark, or answered by a takeover. An
**outcome** is what one policy version did on one case (success, driving score, why it
failed). Simulation is deterministic, so a version's outcome on a case is a fact, recorded once.
The bank grows every round and lives with the takeover queue's state (SQLite or PostgreSQL,
:class:`takeover.queue_store.QueueStore`); a flagged episode enters it in the transaction that
queues it, so nothing flagged is missing from it.

The gate drives a candidate on the bank's cases its champion passes (a candidate that fails
them has forgotten a fix: the lineage regresses) and on those the champion fails (fixes).
"""

from __future__ import annotations

import enum
from typing import Protocol

from pydantic import BaseModel, ConfigDict, Field

from corevla.rpc import Request
from corevla.scenarios.suite import SeedSets


class BankSource(enum.StrEnum):
    COLLECTION = "collection"  # flagged by an actor
    GATE = "gate"  # failed in a gate
    BENCH = "bench"  # failed in a benchmark
    TAKEOVER = "takeover"  # answered by a worker


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class BankOutcome(_Model):
    """What one version did on one case."""

    family: str = Field(min_length=1, max_length=128)
    seed: int = Field(ge=0)
    version: str = Field(min_length=1, max_length=256)  # a registry label (policy@v3) or a built-in's name
    success: bool
    driving_score: float | None = Field(None, ge=0.0, le=1.0)
    reason: str | None = None  # why it failed (collision, off_road, …); None when it succeeded
    source: BankSource
    at: float = 0.0  # unix time [s]


class BankCase(_Model):
    """A case with what is known of it: which versions failed and passed it."""

    family: str
    seed: int
    seed_set: str  # collection | gate | report | other: where the seed comes from
    source: BankSource  # how it entered the bank
    first_seen: float
    reason: str | None = None  # why it failed when it entered
    episode_id: str | None = None  # the flagged episode that brought it, when one did
    answered: bool = False  # a takeover answered it
    failed_by: list[str] = []
    passed_by: list[str] = []


class BankAck(_Model):
    cases_added: int
    outcomes_added: int


class BankStats(_Model):
    cases: int
    outcomes: int
    by_family: dict[str, dict[str, int]]  # family -> cases, answered, and cases per source


class Bank(Protocol):
    """What the queue's store (and its zenoh client) offer of the bank."""

    def bank_record(self, outcomes: list[BankOutcome]) -> BankAck:
        """Record outcomes (idempotent by family, seed, version); a failed one enters its case."""
        ...

    def bank_cases(self, family: str | None = None, limit: int = 1000) -> list[BankCase]: ...

    def bank_case(self, family: str, seed: int) -> BankCase: ...

    def bank_stats(self) -> BankStats: ...


def seed_set_of(seed: int, sets: SeedSets = SeedSets()) -> str:
    """Which of the disjoint seed sets ``seed`` belongs to (the same for every family)."""
    for name in ("collection", "gate", "report"):
        if seed in sets.of(name):
            return name
    return "other"


# -- the queue service's bank ops (P/queue/rpc/bank_*) ---------------------------------------------
class BankRecordRequest(Request):
    outcomes: list[BankOutcome] = Field(max_length=10_000)


class BankCasesRequest(Request):
    family: str | None = None
    limit: int = Field(1000, ge=1, le=100_000)


class BankCaseRequest(Request):
    family: str = Field(min_length=1)
    seed: int = Field(ge=0)

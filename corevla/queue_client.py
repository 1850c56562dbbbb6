"""Clients of the takeover queue service: the RPC client, and the actor's spooling submitter.

A report an actor flags is first written to its local spool (temp file, fsync, rename),
then submitted with retries and backoff until the queue acknowledges it (the queue commits
before it acknowledges); only then is the spool file removed. After a crash, the reports
still in the spool are resubmitted at start. Submits are idempotent by episode id, so a
report acknowledged just before a crash and resubmitted is not queued twice.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from pathlib import Path

import zenoh

from corevla.bank import BankAck, BankCase, BankCaseRequest, BankCasesRequest, BankOutcome, BankRecordRequest, BankStats
from corevla.durable import write_file_atomic
from corevla.errors import CorevlaError, ServiceUnavailable, WireError
from corevla.retry import Stopped, retry
from corevla.rpc import RpcClient
from corevla.schemas import FailureReport, decode
from corevla.takeover import (
    AnsweredRequest,
    AnswerRequest,
    Claim,
    ClaimRequest,
    ConsumeRequest,
    ConsumeResult,
    ItemState,
    LeaseRequest,
    LsRequest,
    QueueItem,
    QueueStats,
    ShowRequest,
    StatsRequest,
    SubmitAck,
    SubmitRequest,
    TakeoverPage,
    TakeoverRecord,
    WorkerKind,
)
from corevla.transport import Keys

log = logging.getLogger(__name__)


class QueueClient:
    """The :class:`~corevla.takeover.TakeoverQueue` over zenoh: a client of the queue service
    (see :mod:`takeover.service` for the ops).

    Args:
        session: an open zenoh session that reaches the service.
        keys: the run's key expressions.
        timeout: per-request timeout [s].
    """

    def __init__(self, session: zenoh.Session, keys: Keys, *, timeout: float = 10.0) -> None:
        self.rpc = RpcClient(session, keys.queue, timeout=timeout, service="takeover queue service")

    def ping(self) -> dict:
        return self.rpc.call("ping")

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Wait until the service answers (up to ``timeout`` s, else :class:`ServiceUnavailable`)."""
        retry(self.ping, on=(ServiceUnavailable,), max_wait_s=timeout, cap_s=1.0, what="the queue service")

    def submit(self, report: FailureReport) -> SubmitAck:
        return SubmitAck.model_validate(self.rpc.call("submit", SubmitRequest(report=report)))

    def submit_until_acked(self, report: FailureReport, *, max_wait: float | None = None,
                           stop: threading.Event | None = None) -> SubmitAck | None:
        """Retry with jittered exponential backoff (up to 5 s apart) until acknowledged; None if
        ``max_wait`` passed or ``stop`` was set first."""
        try:
            return retry(lambda: self.submit(report), on=(ServiceUnavailable,), max_wait_s=max_wait, stop=stop,
                         what=f"submitting {report.episode_id}")
        except (ServiceUnavailable, Stopped) as exc:
            log.warning("report %s not acknowledged yet: %s", report.episode_id, exc)
            return None

    def claim(self, worker_id: str, kind: WorkerKind, takeover_before_s: float | None = None) -> Claim | None:
        doc = self.rpc.call("claim", ClaimRequest(worker_id=worker_id, kind=kind, takeover_before_s=takeover_before_s))
        return Claim.model_validate(doc) if doc else None

    def extend(self, lease_id: str) -> float:
        return float(self.rpc.call("extend", LeaseRequest(lease_id=lease_id)))

    def release(self, lease_id: str, reason: str = "released") -> QueueItem:
        return QueueItem.model_validate(self.rpc.call("release", LeaseRequest(lease_id=lease_id, reason=reason)))

    def reject(self, lease_id: str, reason: str) -> QueueItem:
        return QueueItem.model_validate(self.rpc.call("reject", LeaseRequest(lease_id=lease_id, reason=reason)))

    def answer(self, record: TakeoverRecord) -> QueueItem:
        return QueueItem.model_validate(self.rpc.call("answer", AnswerRequest(record=record)))

    def answered(self, limit: int = 100, after: str | None = None) -> TakeoverPage:
        return TakeoverPage.model_validate(self.rpc.call("answered", AnsweredRequest(limit=limit, after=after)))

    def consume(self, ids: list[str], round_: int) -> ConsumeResult:
        return ConsumeResult.model_validate(self.rpc.call("consume", ConsumeRequest(ids=list(ids), round=round_)))

    def stats(self, window_s: float = 600.0) -> QueueStats:
        return QueueStats.model_validate(self.rpc.call("stats", StatsRequest(window_s=window_s)))

    def ls(self, state: ItemState | None = None, limit: int = 100) -> list[QueueItem]:
        return [QueueItem.model_validate(d) for d in self.rpc.call("ls", LsRequest(state=state, limit=limit))]

    def show(self, item_id: str) -> QueueItem:
        return QueueItem.model_validate(self.rpc.call("show", ShowRequest(id=item_id)))

    def bank_record(self, outcomes: list[BankOutcome]) -> BankAck:
        return BankAck.model_validate(self.rpc.call("bank_record", BankRecordRequest(outcomes=list(outcomes))))

    def bank_cases(self, family: str | None = None, limit: int = 1000) -> list[BankCase]:
        return [BankCase.model_validate(d) for d in self.rpc.call("bank_cases", BankCasesRequest(family=family,
                                                                                               limit=limit))]

    def bank_case(self, family: str, seed: int) -> BankCase:
        return BankCase.model_validate(self.rpc.call("bank_case", BankCaseRequest(family=family, seed=seed)))

    def bank_stats(self) -> BankStats:
        return BankStats.model_validate(self.rpc.call("bank_stats"))

    def close(self) -> None:
        """Nothing to release: the session belongs to whoever opened it."""


class Spool:
    """A folder of failure reports not yet acknowledged by the queue (one JSON file each)."""

    def __init__(self, directory: str | Path) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)

    LEDGER = "flagged.log"  # every id ever spooled, one a line (what `corevla chaos` reconciles against)

    def put(self, report: FailureReport) -> Path:
        path = write_file_atomic(self.dir / f"{report.episode_id}.json", report.model_dump_json(by_alias=True).encode())
        with open(self.dir / self.LEDGER, "a") as f:  # after the report is durable: a listed id is never lost
            f.write(report.episode_id + "\n")
            f.flush()
            os.fsync(f.fileno())
        return path

    def flagged(self) -> list[str]:
        """Every episode id this spool ever held (acknowledged or not), in order."""
        p = self.dir / self.LEDGER
        return [line for line in p.read_text().splitlines() if line] if p.is_file() else []

    def remove(self, episode_id: str) -> None:
        (self.dir / f"{episode_id}.json").unlink(missing_ok=True)

    def set_aside(self, episode_id: str) -> None:
        """Rename a report the queue refused to ``<id>.bad`` (kept for a person, never resubmitted)."""
        p = self.dir / f"{episode_id}.json"
        if p.exists():
            p.replace(p.with_suffix(".bad"))

    def pending(self) -> list[FailureReport]:
        """Every spooled report, oldest first; unreadable files are moved aside with a warning."""
        out = []
        for p in sorted(self.dir.glob("*.json"), key=lambda p: p.stat().st_mtime):
            try:
                out.append(decode(p.read_bytes(), FailureReport))
            except (OSError, WireError) as exc:
                log.warning("spool: %s is unreadable (%s); set aside as %s", p, exc, p.with_suffix(".bad").name)
                self.set_aside(p.stem)
        return out


class SpoolingSubmitter:
    """Spool, then submit in the background until acknowledged; the actor never waits on the queue.

    At start it resubmits whatever an earlier run left in the spool.
    """

    def __init__(self, client: QueueClient, spool: Spool) -> None:
        self.client, self.spool = client, spool
        self._todo: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self.acked: list[SubmitAck] = []
        for report in spool.pending():
            self._todo.put(report)
        self._thread = threading.Thread(target=self._loop, name="queue-submitter", daemon=True)
        self._thread.start()

    def submit(self, report: FailureReport) -> None:
        self.spool.put(report)
        self._todo.put(report)

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                report = self._todo.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                ack = self.client.submit_until_acked(report, stop=self._stop)
            except WireError as exc:  # the queue refuses this report for good: keep it aside, go on
                log.error("the queue refused report %s (%s); kept as %s.bad", report.episode_id, exc,
                          report.episode_id)
                self.spool.set_aside(report.episode_id)
                self._todo.task_done()
                continue
            except CorevlaError as exc:  # a fault on the queue's side: try again later, never drop it
                log.warning("submitting %s failed (%s); retrying", report.episode_id, exc)
                self._todo.put(report)
                self._todo.task_done()
                self._stop.wait(1.0)
                continue
            if ack is None:  # stopping: it stays in the spool for the next start
                return
            self.spool.remove(report.episode_id)
            self.acked.append(ack)
            self._todo.task_done()

    def flush(self, timeout: float) -> int:
        """Wait up to ``timeout`` s for every submitted report to be acknowledged; returns how many are left."""
        deadline = time.monotonic() + timeout
        while self._todo.unfinished_tasks and time.monotonic() < deadline:
            time.sleep(0.05)
        return self._todo.unfinished_tasks

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

"""The takeover queue service: the queue database's single owner, answering over zenoh.

Every op is a query on ``P/queue/rpc/<op>`` (``P`` = ``<zenoh.prefix>/<run.name>``) whose
payload is its typed request (:mod:`corevla.takeover`); the reply is ``{"result": ...}`` or an
error reply (see :mod:`corevla.rpc`):

=============  ======================================  ==============================================
op             request                                 result
=============  ======================================  ==============================================
``submit``     ``SubmitRequest {report}``              ``SubmitAck``; committed (fsynced) before the
                                                       reply; idempotent by episode id; concurrent
                                                       submits share one transaction (group commit)
``claim``      ``ClaimRequest {worker_id, kind, …}``   ``Claim`` or null
``extend``     ``LeaseRequest {lease_id}``             the lease's new expiry
``release``    ``LeaseRequest {lease_id, reason}``     ``QueueItem``
``reject``     ``LeaseRequest {lease_id, reason}``     ``QueueItem`` (dead-lettered)
``answer``     ``AnswerRequest {record}``              ``QueueItem``; refused unless the lease is current
                                                       and the record re-simulates to the claimed
                                                       episode with the outcome it claims
``answered``   ``AnsweredRequest {limit, after}``      ``TakeoverPage`` (reports and records)
``consume``    ``ConsumeRequest {ids, round}``         ``ConsumeResult``
``stats``      ``StatsRequest {window_s}``             ``QueueStats``
``ls``         ``LsRequest {state, limit}``            ``[QueueItem]``
``show``       ``ShowRequest {id}``                    ``QueueItem`` with history, report and record
``bank_*``     ``bank_record {outcomes}``,             the regression bank (:mod:`corevla.bank`):
               ``bank_cases {family, limit}``,         ``BankAck``, ``[BankCase]``, ``BankCase``,
               ``bank_case {family, seed}``, ``{}``    ``BankStats``; an outcome of a family the
                                                       service does not know is refused
``ping``       ``{}``                                  ``{"pong", "path", "id"}``: the database and this replica
=============  ======================================  ==============================================
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable

import zenoh

from corevla.bank import BankCaseRequest, BankCasesRequest, BankRecordRequest
from corevla.rpc import Empty, RpcServer, op
from corevla.takeover import (
    AnsweredRequest,
    AnswerRequest,
    ClaimRequest,
    ConsumeRequest,
    LeaseRequest,
    LsRequest,
    ShowRequest,
    StatsRequest,
    SubmitRequest,
)
from corevla.transport import Heartbeat, Keys
from takeover.queue_store import QueueStore

log = logging.getLogger(__name__)

MAX_BATCH = 512


class QueueService:
    """Serve a :class:`QueueStore` over zenoh, with a sweeper for expired leases.

    Args:
        store: the store this process owns (its verifier checks answers by re-simulation).
        session: an open zenoh session.
        keys: the run's key expressions.
        sweep_s: how often expired leases are returned [s].
        workers: threads answering queries.
    """

    def __init__(self, store: QueueStore, session: zenoh.Session, keys: Keys, *, sweep_s: float = 1.0,
                 workers: int = 16, ident: str = "queue-0", families: list[str] | None = None) -> None:
        self.store = store
        self._pending: list = []
        self._pending_lock = threading.Lock()
        self._commit_lock = threading.Lock()
        self._stop = threading.Event()
        self._sweeper = threading.Thread(target=self._sweep_loop, args=(sweep_s,), name="queue-sweeper", daemon=True)
        self._sweeper.start()
        ops = {
            "ping": op(Empty, lambda r: {"pong": time.time(), "path": store.where, "id": ident}),
            "submit": op(SubmitRequest, self._submit),
            "claim": op(ClaimRequest, lambda r: store.claim(r.worker_id, r.kind, r.takeover_before_s)),
            "extend": op(LeaseRequest, lambda r: store.extend(r.lease_id)),
            "release": op(LeaseRequest, lambda r: store.release(r.lease_id, r.reason)),
            "reject": op(LeaseRequest, lambda r: store.reject(r.lease_id, r.reason)),
            "answer": op(AnswerRequest, lambda r: store.answer(r.record)),
            "answered": op(AnsweredRequest, lambda r: store.answered(r.limit, r.after)),
            "consume": op(ConsumeRequest, lambda r: store.consume(r.ids, r.round)),
            "stats": op(StatsRequest, lambda r: store.stats(r.window_s)),
            "ls": op(LsRequest, lambda r: store.ls(r.state, r.limit)),
            "show": op(ShowRequest, lambda r: store.show(r.id)),
            "bank_record": op(BankRecordRequest, lambda r: store.bank_record(r.outcomes, families)),
            "bank_cases": op(BankCasesRequest, lambda r: store.bank_cases(r.family, r.limit)),
            "bank_case": op(BankCaseRequest, lambda r: store.bank_case(r.family, r.seed)),
            "bank_stats": op(Empty, lambda r: store.bank_stats()),
        }
        self.rpc = RpcServer(session, keys.queue, ops, workers=workers, name="queue", ident=ident)
        self.heartbeat = Heartbeat(session, keys, "queue", ident)

    # -- submit: group commit ----------------------------------------------------------------
    def _submit(self, request: SubmitRequest) -> Any:
        """Leader/follower group commit: whoever takes the commit lock commits every report
        waiting at that moment (its own and the others'), so concurrent submits share one
        transaction and no request waits for a thread hand-off."""
        slot: dict = {}
        with self._pending_lock:
            self._pending.append((request.report, slot))
        with self._commit_lock:
            while not slot:  # more than MAX_BATCH may be waiting: ours is then in a later batch
                with self._pending_lock:
                    batch, self._pending = self._pending[:MAX_BATCH], self._pending[MAX_BATCH:]
                try:
                    acks = self.store.submit_many([r for r, _ in batch])
                    for (_, s), ack in zip(batch, acks):
                        s["ack"] = ack
                except Exception as exc:  # every waiter of this batch hears about it
                    log.exception("queue: a submit batch failed")
                    for _, s in batch:
                        s["error"] = exc
        if "error" in slot:
            raise slot["error"]
        return slot["ack"]

    def _sweep_loop(self, every: float) -> None:
        while not self._stop.wait(every):
            try:
                self.store.sweep()
            except Exception:
                log.exception("queue: sweep failed")

    @property
    def served(self) -> int:
        return self.rpc.served

    def close(self) -> None:
        self.rpc.close()
        self._stop.set()
        self._sweeper.join(timeout=5)
        self.heartbeat.close()


def serve(store: QueueStore, session: zenoh.Session, keys: Keys, *, stop: threading.Event,
          on_ready: Callable[[QueueService], None] | None = None, ident: str = "queue-0",
          families: list[str] | None = None) -> None:
    """Run the service until ``stop`` is set, beating a heartbeat with the queue's depth."""
    svc = QueueService(store, session, keys, ident=ident, families=families)
    if on_ready:
        on_ready(svc)
    try:
        while not stop.wait(5.0):
            svc.heartbeat.beat(served=svc.served, depth=store.stats().depth)
    finally:
        svc.close()

"""The takeover queue service: the queue database's single owner, answering over zenoh.

Key expressions (``P`` = ``<zenoh.prefix>/<run.name>``), all queries on ``P/queue/rpc/<op>``
with a JSON object of arguments, replying ``{"result": ...}`` or an error reply
``{"type", "message", "exit_code"}`` (see :mod:`corevla.rpc`):

- ``submit {report}`` → ``SubmitAck``; committed (fsynced) before the reply; idempotent by
  the report's episode id. Concurrent submits share one transaction (group commit).
- ``claim {worker_id, kind}`` → ``Claim`` or null; ``extend {lease_id}`` → new expiry;
  ``release {lease_id, reason}``; ``reject {lease_id, reason}``.
- ``answer {record}`` → ``QueueItem``: refused unless the lease is current and the record
  re-simulates to the claimed episode with the outcome it claims.
- ``consume {ids, round}``, ``stats {}``, ``ls {state?, limit?}``, ``show {id}``, ``ping {}``.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import zenoh

from corevla.config import DetectorsSection
from corevla.rpc import RequestError, RpcServer, str_arg
from corevla.schemas import FailureReport
from corevla.takeover import ItemState, TakeoverRecord, WorkerKind
from corevla.transport import Heartbeat, Keys
from takeover.queue_store import QueueStore

log = logging.getLogger(__name__)

MAX_BATCH = 512


class QueueService:
    """Serve a :class:`QueueStore` over zenoh, with a sweeper for expired leases."""

    def __init__(self, store: QueueStore, session: zenoh.Session, keys: Keys, suite, detectors: DetectorsSection, *,
                 takeover_before_s: float = 3.0, sweep_s: float = 1.0, workers: int = 16,
                 ident: str = "queue-0") -> None:
        self.store, self.suite, self.detectors = store, suite, detectors
        self.takeover_before_s = takeover_before_s
        self._pending: list = []
        self._pending_lock = threading.Lock()
        self._commit_lock = threading.Lock()
        self._stop = threading.Event()
        self._sweeper = threading.Thread(target=self._sweep_loop, args=(sweep_s,), name="queue-sweeper", daemon=True)
        self._sweeper.start()
        ops = {
            "ping": lambda a: {"pong": time.time(), "path": str(store.path)},
            "submit": self._submit,
            "claim": lambda a: store.claim(str_arg(a, "worker_id"), WorkerKind(str_arg(a, "kind")),
                                           float(a.get("takeover_before_s", self.takeover_before_s))),
            "extend": lambda a: store.extend(str_arg(a, "lease_id")),
            "release": lambda a: store.release(str_arg(a, "lease_id"), str(a.get("reason", "released"))),
            "reject": lambda a: store.reject(str_arg(a, "lease_id"), str_arg(a, "reason")),
            "answer": self._answer,
            "consume": lambda a: store.consume([str(i) for i in a["ids"]], int(a["round"])),
            "stats": lambda a: store.stats(float(a.get("window_s", 600.0))),
            "ls": lambda a: store.ls(ItemState(a["state"]) if a.get("state") else None, int(a.get("limit", 100))),
            "show": lambda a: store.show(str_arg(a, "id")),
        }
        self.rpc = RpcServer(session, f"{keys.root}/queue", ops, workers=workers, name="queue")
        self.heartbeat = Heartbeat(session, keys, "queue", ident)

    # -- submit: group commit ----------------------------------------------------------------
    def _submit(self, args: dict) -> Any:
        """Leader/follower group commit: whoever takes the commit lock commits every report
        waiting at that moment (its own and the others'), so concurrent submits share one
        transaction and no request waits for a thread hand-off."""
        if not isinstance(args.get("report"), dict):
            raise RequestError("submit: 'report' must be a FailureReport JSON object")
        report = FailureReport.model_validate(args["report"])
        slot: dict = {}
        with self._pending_lock:
            self._pending.append((report, slot))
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

    # -- answer: verified by re-simulation -------------------------------------------------
    def _answer(self, args: dict) -> Any:
        from corevla.episode.takeover import verify_record

        if not isinstance(args.get("record"), dict):
            raise RequestError("answer: 'record' must be a TakeoverRecord JSON object")
        record = TakeoverRecord.model_validate(args["record"])
        return self.store.answer(record, verify=lambda rec, rep: verify_record(rec, rep, self.suite, self.detectors))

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


def serve(store: QueueStore, session: zenoh.Session, keys: Keys, suite, detectors: DetectorsSection, *,
          stop: threading.Event, takeover_before_s: float = 3.0, on_ready=None) -> None:
    """Run the service until ``stop`` is set, beating a heartbeat with the queue's depth."""
    svc = QueueService(store, session, keys, suite, detectors, takeover_before_s=takeover_before_s)
    if on_ready:
        on_ready(svc)
    try:
        while not stop.wait(5.0):
            svc.heartbeat.beat(served=svc.served, depth=store.stats()["depth"])
    finally:
        svc.close()

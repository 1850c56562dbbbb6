"""The takeover worker role: claim, answer, repeat; the lease is extended while it works.

The algorithm (:func:`takeover.oracle.oracle_answer`, or the human console) is a plain
function of a claim; :class:`TakeoverWorker` is the thin host that talks to a
:class:`~corevla.takeover.TakeoverQueue` (the queue service's client over zenoh, or the
store itself in the serial mode).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

from corevla.config import CorevlaConfig
from corevla.errors import ServiceUnavailable
from corevla.retry import retry
from corevla.scenarios.suite import ScenarioSuite
from corevla.takeover import (
    AnswerRejected,
    Claim,
    LeaseError,
    RejectItem,
    SkipItem,
    TakeoverQueue,
    TakeoverRecord,
    WorkerKind,
)

log = logging.getLogger(__name__)

ANSWER_RETRY_S = 120.0  # how long an answer is retried while the queue is unreachable (a restart)

AnswerFn = Callable[[Claim], TakeoverRecord]


class LeaseKeeper:
    """Extends a lease every third of its length until stopped (a background thread)."""

    def __init__(self, queue: TakeoverQueue, claim: Claim, every: float) -> None:
        self.queue, self.claim, self.every = queue, claim, every
        self._stop = threading.Event()
        self.lost: str | None = None
        self._thread = threading.Thread(target=self._loop, daemon=True, name="lease-keeper")
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.wait(self.every):
            try:
                self.queue.extend(self.claim.lease_id)
            except LeaseError as exc:
                self.lost = str(exc)
                return
            except ServiceUnavailable as exc:
                log.warning("cannot extend lease %s: %s", self.claim.lease_id, exc)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def oracle_answer_fn(cfg: CorevlaConfig, worker_id: str, suite: ScenarioSuite | None = None) -> AnswerFn:
    """The lookahead oracle with the config's horizon and takeover points, as an answer function."""
    from takeover.oracle import oracle_answer

    suite = suite or ScenarioSuite.default(cfg.scenarios.extra)
    t = cfg.takeover

    def answer(claim: Claim) -> TakeoverRecord:
        return oracle_answer(claim, suite, cfg.detectors, worker_id=worker_id, horizon=t.horizon,
                             earlier_s=t.earlier_s, max_tries=t.max_tries)

    return answer


class TakeoverWorker:
    """Answer claims of one worker kind until told to stop.

    Args:
        queue: the takeover queue.
        kind: oracle or human (human claims skip clusters a human already covers).
        worker_id: who answers (recorded in each record and the item's history).
        answer_fn: claim → record; may raise :class:`SkipItem` or :class:`RejectItem`.
        idle_poll_s: how long to wait when there is nothing to claim [s].
        on_progress: called with (state, counts) after each item and while idle (heartbeats).
        say: a line of progress per item.
    """

    def __init__(self, queue: TakeoverQueue, kind: WorkerKind, worker_id: str, answer_fn: AnswerFn, *,
                 idle_poll_s: float = 1.0, on_progress: Callable[[str, dict], None] | None = None,
                 say: Callable[[str], None] | None = None) -> None:
        self.queue, self.kind, self.worker_id, self.answer_fn = queue, WorkerKind(kind), worker_id, answer_fn
        self.idle_poll_s = idle_poll_s
        self.on_progress = on_progress
        self.say = say or log.info
        self.counts = {"answered": 0, "recovered": 0, "unrecoverable": 0, "refused": 0, "lost_leases": 0,
                       "skipped": 0, "rejected": 0}

    def run(self, *, max_items: int | None = None, until_empty: bool = False,
            stop: threading.Event | None = None) -> dict[str, int]:
        """Answer claims until ``max_items`` are done, the queue is empty (with ``until_empty``) or
        ``stop`` is set. Returns the counts: answered, recovered, unrecoverable, refused,
        lost_leases, skipped, rejected."""
        c = self.counts
        while max_items is None or c["answered"] + c["refused"] + c["rejected"] < max_items:
            if stop is not None and stop.is_set():
                break
            try:
                claim = self.queue.claim(self.worker_id, self.kind)
            except ServiceUnavailable as exc:  # the queue is restarting: wait, never give up on it
                self.say(f"{self.worker_id}: {exc}; trying again")
                self._progress("waiting for the queue")
                (stop.wait if stop is not None else time.sleep)(self.idle_poll_s)
                continue
            if claim is None:
                if until_empty:
                    break
                self._progress("idle")
                if stop is not None:
                    stop.wait(self.idle_poll_s)
                else:
                    time.sleep(self.idle_poll_s)
                continue
            if self.handle(claim) == "quit":
                break
        return dict(c)

    def handle(self, claim: Claim) -> str:
        """Answer one claim; returns what happened (answered, refused, skipped, rejected, lost, quit)."""
        c, who = self.counts, self.worker_id
        self.say(f"{who}: claimed {claim.item_id} ({claim.report.replay_key.family}, {claim.report.reason.value} at "
                 f"step {claim.report.step}, attempt {claim.attempts})")
        # The lease is kept alive while the answer is computed and while the queue verifies it.
        keeper = LeaseKeeper(self.queue, claim, every=max(0.2, (claim.lease_expires - time.time()) / 3))
        try:
            try:
                record = self.answer_fn(claim)
            except SkipItem as exc:
                self.queue.release(claim.lease_id, str(exc))
                c["skipped"] += 1
                self.say(f"{who}: released {claim.item_id}: {exc}")
                return "quit" if "quit" in str(exc) else "skipped"
            except RejectItem as exc:
                self.queue.reject(claim.lease_id, str(exc))
                c["rejected"] += 1
                self.say(f"{who}: rejected {claim.item_id}: {exc}")
                return "rejected"
            if keeper.lost:
                c["lost_leases"] += 1
                self.say(f"{who}: lost the lease on {claim.item_id}: {keeper.lost}")
                return "lost"
            try:  # a retried answer is harmless: the queue returns the first one's result
                retry(lambda: self.queue.answer(record), on=(ServiceUnavailable,), max_wait_s=ANSWER_RETRY_S,
                      what=f"answering {claim.item_id}")
            except (AnswerRejected, LeaseError) as exc:
                c["refused"] += 1
                self.say(f"{who}: answer for {claim.item_id} refused: {exc}")
                return "refused"
        finally:
            keeper.stop()
        c["answered"] += 1
        c[record.outcome.value] += 1
        self.say(f"{who}: answered {claim.item_id}: {record.outcome.value} from step {record.start_step} "
                 f"({record.timings.get('wall_s', 0):.1f} s)")
        self._progress("working")
        return "answered"

    def _progress(self, state: str) -> None:
        if self.on_progress is not None:
            self.on_progress(state, dict(self.counts))

"""The takeover worker role: claim, answer, repeat; the lease is extended while it works.

The algorithm (:func:`takeover.oracle.oracle_answer`, or the human console) is a plain
function of a claim; this shell talks to the queue service over zenoh.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

from corevla.config import CorevlaConfig
from corevla.queue_client import QueueClient
from corevla.rpc import ServiceUnavailable
from corevla.scenarios.suite import ScenarioSuite
from corevla.takeover import AnswerRejected, Claim, LeaseError, RejectItem, SkipItem, TakeoverRecord, WorkerKind
from corevla.transport import Heartbeat, Keys, open_session

log = logging.getLogger(__name__)


class LeaseKeeper:
    """Extends a lease every third of its length until stopped (a background thread)."""

    def __init__(self, client: QueueClient, claim: Claim, every: float) -> None:
        self.client, self.claim, self.every = client, claim, every
        self._stop = threading.Event()
        self.lost: str | None = None
        self._thread = threading.Thread(target=self._loop, daemon=True, name="lease-keeper")
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.wait(self.every):
            try:
                self.client.extend(self.claim.lease_id)
            except LeaseError as exc:
                self.lost = str(exc)
                return
            except ServiceUnavailable as exc:
                log.warning("cannot extend lease %s: %s", self.claim.lease_id, exc)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def run_worker(cfg: CorevlaConfig, kind: WorkerKind, worker_id: str, connect: list[str], *,
               max_items: int | None = None, until_empty: bool = False,
               answer_fn: Callable[[Claim], TakeoverRecord] | None = None,
               progress: Callable[[str], None] | None = None) -> dict[str, int]:
    """Answer claims until ``max_items`` are done (or the queue is empty, with ``until_empty``).

    Returns counts: answered, recovered, unrecoverable, refused, lost_leases.
    """
    suite = ScenarioSuite.default(cfg.scenarios.extra)
    keys = Keys(cfg.zenoh.prefix, cfg.run.name)
    session = open_session("client" if connect else "peer", connect=connect, scouting=cfg.zenoh.scouting)
    client = QueueClient(session, keys, timeout=cfg.queue.timeout)
    beat = Heartbeat(session, keys, "takeover", worker_id)
    say = progress or (lambda msg: log.info(msg))
    counts = {"answered": 0, "recovered": 0, "unrecoverable": 0, "refused": 0, "lost_leases": 0, "skipped": 0,
              "rejected": 0}
    if answer_fn is None:
        if kind != WorkerKind.ORACLE:
            raise ValueError("a human worker needs its console as answer_fn")
        from takeover.oracle import oracle_answer

        def answer_fn(claim: Claim) -> TakeoverRecord:
            return oracle_answer(claim, suite, cfg.detectors, worker_id=worker_id, horizon=cfg.takeover.horizon,
                                 earlier_s=cfg.takeover.earlier_s, max_tries=cfg.takeover.max_tries)
    try:
        client.wait_ready(timeout=60.0)
        while max_items is None or counts["answered"] + counts["refused"] + counts["rejected"] < max_items:
            claim = client.claim(worker_id, kind)
            if claim is None:
                if until_empty:
                    break
                beat.beat(state="idle", **counts)
                time.sleep(cfg.takeover.idle_poll_s)
                continue
            fam = claim.report.replay_key.family
            say(f"{worker_id}: claimed {claim.item_id} ({fam}, {claim.report.reason.value} at step "
                f"{claim.report.step}, attempt {claim.attempts})")
            # The lease is kept alive while the answer is computed and while the queue verifies it.
            keeper = LeaseKeeper(client, claim, every=max(0.2, (claim.lease_expires - time.time()) / 3))
            try:
                try:
                    record = answer_fn(claim)
                except SkipItem as exc:
                    client.release(claim.lease_id, str(exc))
                    counts["skipped"] += 1
                    say(f"{worker_id}: released {claim.item_id}: {exc}")
                    if "quit" in str(exc):
                        break
                    continue
                except RejectItem as exc:
                    client.reject(claim.lease_id, str(exc))
                    counts["rejected"] += 1
                    say(f"{worker_id}: rejected {claim.item_id}: {exc}")
                    continue
                if keeper.lost:
                    counts["lost_leases"] += 1
                    say(f"{worker_id}: lost the lease on {claim.item_id}: {keeper.lost}")
                    continue
                try:
                    client.answer(record)
                except (AnswerRejected, LeaseError) as exc:
                    counts["refused"] += 1
                    say(f"{worker_id}: answer for {claim.item_id} refused: {exc}")
                    continue
            finally:
                keeper.stop()
            counts["answered"] += 1
            counts[record.outcome.value] += 1
            say(f"{worker_id}: answered {claim.item_id}: {record.outcome.value} from step {record.start_step} "
                f"({record.timings.get('wall_s', 0):.1f} s)")
            beat.beat(state="working", **counts)
    finally:
        beat.close()
        session.close()
    return counts

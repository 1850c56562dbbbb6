"""The learner worker: rounds on demand and on a takeover count.

It watches the takeover queue; when ``learner.trigger_takeovers`` answered takeovers wait, or
when asked over ``P/learner/rpc/round``, it runs one round (:func:`learner.rounds.run_round`)
against ``learner.base`` and publishes the candidate to the registry. At start it first
reruns any round of its workdir that did not finish (a crash mid-round): the round's manifest
and takeovers are on disk, and the registry is asked for the round's tag before anything is
published again.

:class:`LearnerWorker` takes a :class:`~corevla.takeover.TakeoverQueue` and a
:class:`~corevla.registry_api.Registry` (zenoh clients in a deployment; the wiring builds them,
:mod:`orchestrator.wiring`); :meth:`LearnerWorker.serve` adds its zenoh face.

RPC ops on ``P/learner/rpc/<op>``: ``ping {}``, ``status {}`` (the last rounds, the one
running), ``round RoundRequest {method?, base?}`` (queue a round now; answered at once, the
round runs in the background).
"""

from __future__ import annotations

import logging
import os
import queue as queue_mod
import threading
import time
import traceback
from typing import Any, Callable

from corevla.config import CorevlaConfig, Method
from corevla.errors import CorevlaError, ServiceUnavailable
from corevla.registry_api import Registry
from corevla.rpc import Empty, Request, RpcServer, op
from corevla.takeover import TakeoverQueue
from corevla.transport import Heartbeat, Keys
from learner.rounds import pending_rounds, resume_round, run_round, takeovers_from_queue

log = logging.getLogger(__name__)


class RoundRequest(Request):
    method: Method | None = None
    base: str | None = None


class LearnerWorker:
    """Rounds on demand and on a takeover count; see the module docstring."""

    def __init__(self, cfg: CorevlaConfig, queue: TakeoverQueue, registry: Registry, *,
                 method: Method | str | None = None, say: Callable[[str], None] | None = None) -> None:
        self.cfg, self.queue, self.registry = cfg, queue, registry
        self.method = Method(method or cfg.learner.method)
        self.say = say or log.info
        self.requests: queue_mod.Queue = queue_mod.Queue()
        self.history: list[dict[str, Any]] = []
        self.running: dict[str, Any] | None = None
        self.ident = f"learner-{os.getpid()}"
        self._refused: frozenset[str] | None = None  # the takeover set the last triggered round could not use
        self.heartbeat: Heartbeat | None = None
        self.rpc: RpcServer | None = None

    def serve(self, session, keys: Keys) -> None:
        """Answer ``P/learner/rpc/*`` and beat a heartbeat on ``session``."""
        self.heartbeat = Heartbeat(session, keys, "learner", self.ident)
        self.rpc = RpcServer(session, keys.learner, {
            "ping": op(Empty, lambda r: {"id": self.ident, "method": self.method.value}),
            "status": op(Empty, lambda r: {"running": self.running, "rounds": self.history[-20:],
                                           "requests": self.requests.qsize()}),
            "round": op(RoundRequest, self._request),
        }, workers=2, name="learner-rpc")

    def _request(self, r: RoundRequest) -> dict:
        method, base = r.method or self.method, r.base or self.cfg.learner.base
        self.requests.put({"method": method.value, "base": base, "at": time.time()})
        return {"queued": True, "method": method.value, "base": base, "position": self.requests.qsize()}

    def resume(self) -> None:
        """Rerun the unfinished rounds of this workdir."""
        for d in pending_rounds(self.cfg):
            self.say(f"resuming unfinished round {d.name}")
            self._run(lambda: resume_round(self.cfg, self.registry, d, queue=self.queue, say=self.say),
                      {"round_dir": str(d), "resume": True})

    def step(self) -> bool:
        """Run a round if one was asked for or enough takeovers wait. True when a round ran."""
        try:
            req = self.requests.get_nowait()
        except queue_mod.Empty:
            req = None
        if req is None:
            try:
                waiting = self.queue.stats().depth.get("answered", 0)
            except ServiceUnavailable as exc:
                self.say(f"queue unavailable: {exc}")
                return False
            if waiting < self.cfg.learner.trigger_takeovers:
                return False
            req = {"method": self.method.value, "base": self.cfg.learner.base, "trigger": f"{waiting} answered"}
        takeovers = takeovers_from_queue(self.queue)
        ids = frozenset(t.episode_id for t in takeovers)
        if "trigger" in req and ids == self._refused:
            return False  # nothing new since that set gave no round
        self.say(f"round requested ({req.get('trigger', 'asked')}): {req['method']} on {len(takeovers)} takeovers "
                 f"against {req['base']}")
        ok = self._run(lambda: run_round(self.cfg, self.registry, takeovers, base=req["base"], method=req["method"],
                                         queue=self.queue, say=self.say, source="queue"), req)
        self._refused = None if ok else ids
        return True

    def _run(self, fn, what: dict) -> bool:
        self.running = {**what, "started_at": time.time()}
        self._beat(state="round", **{k: v for k, v in what.items() if isinstance(v, (str, int, float))})
        try:
            res = fn()
            entry = {**what, "ok": True, "version": res.version, "round": res.round, "consumed": len(res.consumed),
                     "finished_at": time.time()}
            self.say(f"round done: {res.version}")
        except CorevlaError as exc:  # no data, bad base, divergence: reported, the worker goes on
            entry = {**what, "ok": False, "error": str(exc), "finished_at": time.time()}
            self.say(f"round not published: {exc}")
        except Exception as exc:  # a bug must not kill the worker; say everything about it
            entry = {**what, "ok": False, "error": f"{type(exc).__name__}: {exc}", "finished_at": time.time()}
            self.say("round failed:\n" + traceback.format_exc())
        self.history.append(entry)
        self.running = None
        return entry["ok"]

    def _beat(self, **progress) -> None:
        if self.heartbeat is not None:
            self.heartbeat.beat(**progress)

    def run(self, *, once: bool = False, stop: threading.Event | None = None) -> list[dict]:
        """Resume unfinished rounds, then run rounds until ``stop`` (with ``once``: until one ran)."""
        stop = stop or threading.Event()
        self.resume()
        while not stop.is_set():
            ran = self.step()
            if ran and once:
                break
            if not ran:
                self._beat(state="idle", rounds=len(self.history))
                stop.wait(self.cfg.learner.poll_s)
        return self.history

    def close(self) -> None:
        if self.rpc is not None:
            self.rpc.close()
        if self.heartbeat is not None:
            self.heartbeat.close()

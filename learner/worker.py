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

RPC ops on ``P/learner/rpc/<op>``: ``ping {}``, ``status {}`` (the last jobs, the one
running, the queued ones), ``round RoundRequest {method?, base?, ids?, request_id?}`` (queue a
round now, on the answered takeovers or on exactly the items ``ids``), ``pretrain
PretrainRequest {request_id?}`` (the pre-stage). Both are answered at once and run in the
background; a ``request_id`` makes a request idempotent (asking again returns the job, queued,
running or done), which is how the loop's controller survives its own restart.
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
from corevla.learner_api import PretrainRequest, RoundRequest
from corevla.rpc import Empty, RpcServer, op
from corevla.takeover import AnsweredTakeover, TakeoverQueue
from corevla.transport import Heartbeat, Keys
from learner.rounds import pending_rounds, resume_round, run_round, takeovers_from_queue

log = logging.getLogger(__name__)


def takeovers_by_id(queue: TakeoverQueue, ids: list[str]) -> list[AnsweredTakeover]:
    """The answered takeovers of ``ids``, in that order, whether still answered or already consumed
    (a round rerun after a crash finds the same set, hence the same round id)."""
    out = []
    for item_id in ids:
        item = queue.show(item_id)
        if item.report is not None and item.record is not None:
            out.append(AnsweredTakeover(report=item.report, record=item.record))
    return out


class LearnerWorker:
    """Rounds on demand and on a takeover count; see the module docstring."""

    def __init__(self, cfg: CorevlaConfig, queue: TakeoverQueue, registry: Registry, *,
                 method: Method | str | None = None, say: Callable[[str], None] | None = None,
                 auto: bool = True, ident: str | None = None) -> None:
        self.cfg, self.queue, self.registry = cfg, queue, registry
        self.method = Method(method or cfg.learner.method)
        self.say = say or log.info
        self.auto = auto  # run a round on its own when learner.trigger_takeovers answered takeovers wait
        self.requests: queue_mod.Queue = queue_mod.Queue()
        self.queued: dict[str, dict[str, Any]] = {}  # request id -> request, until it runs
        self.history: list[dict[str, Any]] = []
        self.running: dict[str, Any] | None = None
        self.ident = ident or f"learner-{os.getpid()}"
        self._refused: frozenset[str] | None = None  # the takeover set the last triggered round could not use
        self.heartbeat: Heartbeat | None = None
        self.rpc: RpcServer | None = None

    def serve(self, session, keys: Keys) -> None:
        """Answer ``P/learner/rpc/*`` and beat a heartbeat on ``session``."""
        self.heartbeat = Heartbeat(session, keys, "learner", self.ident)
        self.rpc = RpcServer(session, keys.learner, {
            "ping": op(Empty, lambda r: {"id": self.ident, "method": self.method.value}),
            "status": op(Empty, lambda r: self.status()),
            "round": op(RoundRequest, self.request_round),
            "pretrain": op(PretrainRequest, lambda r: self.enqueue({"job": "pretrain", "request_id": r.request_id})),
        }, workers=2, name="learner-rpc", ident=self.ident)

    def request_round(self, r: RoundRequest) -> dict:
        method, base = r.method or self.method, r.base or self.cfg.learner.base
        return self.enqueue({"job": "round", "method": method.value, "base": base, "ids": r.ids,
                              "request_id": r.request_id})

    def enqueue(self, req: dict) -> dict:
        """Queue a job; a request id already seen returns that job instead of a second one."""
        rid = req.get("request_id")
        if rid:
            for entry in self.history:
                if entry.get("request_id") == rid:
                    return {"queued": False, "done": True, **entry}
            if self.running and self.running.get("request_id") == rid:
                return {"queued": False, "running": True, **self.running}
            if rid in self.queued:
                return {"queued": True, **self.queued[rid]}
            self.queued[rid] = req
        self.requests.put({**req, "at": time.time()})
        return {"queued": True, **req, "position": self.requests.qsize()}

    def resume(self) -> None:
        """Rerun the unfinished rounds of this workdir."""
        for d in pending_rounds(self.cfg):
            self.say(f"resuming unfinished round {d.name}")
            self._run(lambda: resume_round(self.cfg, self.registry, d, queue=self.queue, say=self.say),
                      {"round_dir": str(d), "resume": True})

    def step(self) -> bool:
        """Run a job if one was asked for, or a round when enough takeovers wait (``auto``). True when one ran."""
        try:
            req = self.requests.get_nowait()
        except queue_mod.Empty:
            req = None
        if req is not None and req.get("job") == "pretrain":
            from learner.pretrain import run_pretrain

            self._run(lambda: run_pretrain(self.cfg, self.registry, say=self.say, set_champion=False,
                                           progress=lambda phase, d, t: self._beat(state="pretrain", phase=phase,
                                                                                   done=d, total=t)), req)
            return True
        if req is None and not self.auto:
            return False
        if req is None:
            try:
                waiting = self.queue.stats().depth.get("answered", 0)
            except ServiceUnavailable as exc:
                self.say(f"queue unavailable: {exc}")
                return False
            if waiting < self.cfg.learner.trigger_takeovers:
                return False
            req = {"job": "round", "method": self.method.value, "base": self.cfg.learner.base,
                   "trigger": f"{waiting} answered"}
        takeovers = (takeovers_by_id(self.queue, req["ids"]) if req.get("ids") is not None
                     else takeovers_from_queue(self.queue))
        ids = frozenset(t.episode_id for t in takeovers)
        if "trigger" in req and ids == self._refused:
            return False  # nothing new since that set gave no round
        self.say(f"round requested ({req.get('trigger', 'asked')}): {req['method']} on {len(takeovers)} takeovers "
                 f"against {req['base']}")
        ok = self._run(lambda: run_round(self.cfg, self.registry, takeovers, base=req["base"], method=req["method"],
                                         queue=self.queue, say=self.say, source="queue",
                                         on_epoch=lambda row: self._beat(state="round", epoch=row["epoch"])), req)
        self._refused = None if ok else ids
        return True

    def _run(self, fn, what: dict) -> bool:
        self.running = {**what, "started_at": time.time()}
        self.queued.pop(what.get("request_id") or "", None)  # after running is set: a status call always finds it
        self._beat(state="round", **{k: v for k, v in what.items() if isinstance(v, (str, int, float))})
        try:
            res = fn()
            entry = {**what, "ok": True, "version": res.version,  # a RoundResult or a PretrainResult
                     "round": getattr(res, "round", None), "consumed": len(getattr(res, "consumed", [])),
                     **({"round_dir": res.round_dir} if getattr(res, "round_dir", None) else {}),
                     "finished_at": time.time()}
            self.say(f"{what.get('job', 'round')} done: {entry['version']}")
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

    def status(self) -> dict[str, Any]:
        """The last jobs, the one running, the queued ones (the ``status`` op)."""
        return {"running": self.running, "rounds": self.history[-20:], "requests": self.requests.qsize(),
                "queued": list(self.queued.values())}

    def job(self, request_id: str) -> dict[str, Any] | None:
        """The finished job ``request_id`` (its status entry), or None."""
        return next((e for e in self.history if e.get("request_id") == request_id), None)

    def close(self) -> None:
        if self.rpc is not None:
            self.rpc.close()
        if self.heartbeat is not None:
            self.heartbeat.close()


class LocalLearner:
    """A :class:`LearnerWorker` in this process behind the face of
    :class:`~corevla.learner_api.LearnerClient` (the serial loop): a job runs when it is waited for."""

    def __init__(self, worker: LearnerWorker) -> None:
        self.worker = worker

    def ping(self) -> dict:
        return {"id": self.worker.ident, "method": self.worker.method.value}

    def wait_ready(self, timeout: float = 60.0) -> None:
        return None

    def status(self) -> dict[str, Any]:
        return self.worker.status()

    def round(self, request: RoundRequest) -> dict[str, Any]:
        return self.worker.request_round(request)

    def pretrain(self, request: PretrainRequest) -> dict[str, Any]:
        return self.worker.enqueue({"job": "pretrain", "request_id": request.request_id})

    def wait_job(self, request_id: str, *, stop=None, poll_s: float = 1.0, on_wait=None) -> dict[str, Any]:
        """Run the queued jobs up to ``request_id`` and return its entry."""
        while self.worker.job(request_id) is None:
            if not self.worker.step():
                raise CorevlaError(f"the learner has no job {request_id}")
        return self.worker.job(request_id)

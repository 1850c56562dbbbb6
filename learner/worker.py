"""The learner worker: a process that speaks only zenoh.

It watches the takeover queue; when ``learner.trigger_takeovers`` answered takeovers wait, or
when asked over ``<run>/learner/rpc/round``, it runs one round (:func:`learner.rounds.run_round`)
against ``learner.base`` and publishes the candidate to the registry service. At start it
first reruns any round of its workdir that did not finish (a crash mid-round): the round's
manifest and takeover records are on disk, and the registry is asked for the round's tag
before anything is published again.

RPC ops on ``<prefix>/<run>/learner/rpc/<op>``: ``ping {}``, ``status {}`` (the last rounds,
the one running), ``round {method?, base?}`` (queue a round now; answered at once, the round
runs in the background).
"""

from __future__ import annotations

import logging
import os
import queue as queue_mod
import threading
import time
import traceback
from typing import Any, Callable

from corevla.config import CorevlaConfig
from corevla.errors import CorevlaError
from corevla.queue_client import QueueClient
from corevla.registry_client import RemoteRegistry
from corevla.rpc import RpcServer, ServiceUnavailable
from corevla.transport import Heartbeat, Keys, open_client
from learner.rounds import METHODS, pending_rounds, records_from_queue, resume_round, run_round

log = logging.getLogger(__name__)


def learner_base(keys: Keys) -> str:
    return f"{keys.root}/learner"


class LearnerWorker:
    """Rounds on demand and on a takeover count; see the module docstring."""

    def __init__(self, cfg: CorevlaConfig, session, keys: Keys, *, method: str | None = None,
                 say: Callable[[str], None] | None = None) -> None:
        self.cfg, self.keys = cfg, keys
        self.method = method or cfg.learner.method
        if self.method not in METHODS:
            raise CorevlaError(f"learner method {self.method!r}: expected one of {', '.join(METHODS)}")
        self.say = say or log.info
        self.queue = QueueClient(session, keys, timeout=cfg.queue.timeout)
        self.registry = RemoteRegistry(session, keys, timeout=cfg.registry.timeout,
                                       chunk_bytes=cfg.registry.chunk_kib * 1024)
        self.requests: queue_mod.Queue = queue_mod.Queue()
        self.history: list[dict[str, Any]] = []
        self.running: dict[str, Any] | None = None
        self.ident = f"learner-{os.getpid()}"
        self._refused: frozenset[str] | None = None  # the takeover set the last triggered round could not use
        self.heartbeat = Heartbeat(session, keys, "learner", self.ident)
        self.rpc = RpcServer(session, learner_base(keys), {
            "ping": lambda a: {"id": self.ident, "method": self.method},
            "status": lambda a: {"running": self.running, "rounds": self.history[-20:],
                                 "requests": self.requests.qsize()},
            "round": self._request,
        }, workers=2, name="learner-rpc")

    def _request(self, args: dict) -> dict:
        method = str(args.get("method") or self.method)
        if method not in METHODS:
            raise ValueError(f"method {method!r}: expected one of {', '.join(METHODS)}")
        base = str(args.get("base") or self.cfg.learner.base)
        self.requests.put({"method": method, "base": base, "at": time.time()})
        return {"queued": True, "method": method, "base": base, "position": self.requests.qsize()}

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
                waiting = self.queue.stats()["depth"].get("answered", 0)
            except ServiceUnavailable as exc:
                self.say(f"queue unavailable: {exc}")
                return False
            if waiting < self.cfg.learner.trigger_takeovers:
                return False
            req = {"method": self.method, "base": self.cfg.learner.base, "trigger": f"{waiting} answered"}
        records = records_from_queue(self.queue)
        ids = frozenset(r.episode_id for r in records)
        if "trigger" in req and ids == self._refused:
            return False  # nothing new since that set gave no round
        self.say(f"round requested ({req.get('trigger', 'asked')}): {req['method']} on {len(records)} takeovers "
                 f"against {req['base']}")
        ok = self._run(lambda: run_round(self.cfg, self.registry, records, base=req["base"], method=req["method"],
                                         queue=self.queue, say=self.say, source="queue"), req)
        self._refused = None if ok else ids
        return True

    def _run(self, fn, what: dict) -> bool:
        self.running = {**what, "started_at": time.time()}
        self.heartbeat.beat(state="round", **{k: v for k, v in what.items() if isinstance(v, (str, int, float))})
        try:
            res = fn()
            entry = {**what, "ok": True, "version": res["version"], "round": res.get("round"),
                     "consumed": len(res.get("consumed", [])), "finished_at": time.time()}
            self.say(f"round done: {res['version']}")
        except CorevlaError as exc:  # no data, bad base, divergence: reported, the worker goes on
            entry = {**what, "ok": False, "error": str(exc), "finished_at": time.time()}
            self.say(f"round not published: {exc}")
        except Exception as exc:  # a bug must not kill the worker; say everything about it
            entry = {**what, "ok": False, "error": f"{type(exc).__name__}: {exc}", "finished_at": time.time()}
            self.say("round failed:\n" + traceback.format_exc())
        self.history.append(entry)
        self.running = None
        return entry["ok"]

    def close(self) -> None:
        self.rpc.close()
        self.heartbeat.close()


def run_learner(cfg: CorevlaConfig, connect: list[str], *, method: str | None = None, once: bool = False,
                stop: threading.Event | None = None, say: Callable[[str], None] | None = None) -> list[dict]:
    """Serve until ``stop`` (or SIGINT/SIGTERM); with ``once``, until one round ran. Returns the rounds."""
    say = say or log.info
    if stop is None:
        import signal

        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    keys = Keys(cfg.zenoh.prefix, cfg.run.name)
    session = open_client(connect, scouting=cfg.zenoh.scouting)
    worker = LearnerWorker(cfg, session, keys, method=method, say=say)
    try:
        worker.queue.wait_ready(60)
        say(f"learner worker {worker.ident}: method {worker.method}, base {cfg.learner.base}, a round at "
            f"{cfg.learner.trigger_takeovers} answered takeovers; keys {learner_base(keys)}/rpc/*; ready")
        worker.resume()
        while not stop.is_set():
            ran = worker.step()
            if ran and once:
                break
            if not ran:
                worker.heartbeat.beat(state="idle", rounds=len(worker.history))
                stop.wait(cfg.learner.poll_s)
        return worker.history
    finally:
        worker.close()
        session.close()

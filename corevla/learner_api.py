"""The learner worker's contract: its typed requests and its zenoh client.

The learner worker (:mod:`learner.worker`) answers on ``P/learner/rpc/<op>``: ``ping {}``,
``status {}``, ``round RoundRequest``, ``pretrain PretrainRequest``. Jobs run in the
background; ``status`` lists the queued, running and finished ones, each with its
``request_id`` when it was given one.
"""

from __future__ import annotations

import time
from typing import Any

from corevla.config import Method
from corevla.errors import CorevlaError, ServiceUnavailable
from corevla.retry import retry
from corevla.rpc import Request, RpcClient


class RoundRequest(Request):
    method: Method | None = None
    base: str | None = None
    ids: list[str] | None = None  # exactly these items (answered or already consumed), not all answered ones
    request_id: str | None = None


class PretrainRequest(Request):
    request_id: str | None = None


class LearnerClient:
    """A client of ``corevla learner serve``."""

    def __init__(self, session, keys, *, timeout: float = 10.0) -> None:
        self.rpc = RpcClient(session, keys.learner, timeout=timeout, service="learner worker")

    def ping(self) -> dict:
        return self.rpc.call("ping")

    def wait_ready(self, timeout: float = 60.0) -> None:
        retry(self.ping, on=(ServiceUnavailable,), max_wait_s=timeout, cap_s=1.0, what="the learner worker")

    def status(self) -> dict[str, Any]:
        return self.rpc.call("status")

    def round(self, request: RoundRequest) -> dict[str, Any]:
        return self.rpc.call("round", request)

    def pretrain(self, request: PretrainRequest) -> dict[str, Any]:
        return self.rpc.call("pretrain", request)

    def wait_job(self, request_id: str, *, stop=None, poll_s: float = 1.0,
                 on_wait=None) -> dict[str, Any]:
        """The finished job ``request_id`` (its status entry), polling ``status``; raises
        :class:`CorevlaError` when the worker lost it (restarted without it: ask again)."""
        while stop is None or not stop.is_set():
            try:
                st = self.status()
            except ServiceUnavailable:
                time.sleep(poll_s)
                continue
            for entry in st.get("rounds", []):
                if entry.get("request_id") == request_id:
                    return entry
            running = st.get("running") or {}
            queued = [q.get("request_id") for q in st.get("queued", [])]
            if running.get("request_id") != request_id and request_id not in queued:
                raise CorevlaError(f"the learner worker does not know job {request_id} (it restarted?)")
            if on_wait:
                on_wait(running)
            time.sleep(poll_s)
        raise CorevlaError("stopped while waiting for the learner")

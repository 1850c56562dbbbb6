"""Request/reply over zenoh queryables, shared by the services (registry, takeover queue).

A service declares ``<base>/<kind>/*`` queryables; zenoh's callback only enqueues the query
and a pool of worker threads answers (never block inside a zenoh callback). ``rpc`` queries
carry a JSON object of arguments and get ``{"result": ...}``; every failure is an error
reply ``{"type", "message", "exit_code", ...}`` and the service keeps serving.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from typing import Any, Callable

import pydantic
import zenoh

from corevla.errors import CorevlaError

log = logging.getLogger(__name__)


class RequestError(CorevlaError):
    """A request that is malformed: bad JSON, missing or mistyped arguments, unknown op."""

    exit_code = 2
    kind = "bad_request"


class ServiceUnavailable(CorevlaError):
    """A service that did not answer, or answered with something that is not a reply."""

    exit_code = 1
    kind = "service"


def error_to_wire(exc: BaseException) -> dict[str, Any]:
    extra = exc.wire_extra() if hasattr(exc, "wire_extra") else {}
    return {"type": getattr(exc, "kind", "error"), "message": str(exc),
            "exit_code": getattr(exc, "exit_code", 1), **extra}


def to_json(obj: Any) -> Any:
    """JSON-ready form of results: pydantic models, lists and dicts of them, plain values."""
    if isinstance(obj, pydantic.BaseModel):
        return obj.model_dump(mode="json", by_alias=True)
    if isinstance(obj, (list, tuple)):
        return [to_json(x) for x in obj]
    if isinstance(obj, dict):
        return {k: to_json(v) for k, v in obj.items()}
    return obj


def str_arg(args: dict, key: str) -> str:
    v = args.get(key)
    if not isinstance(v, str):
        raise RequestError(f"argument {key!r} must be a string, got {v!r}")
    return v


def int_params(q: zenoh.Query) -> dict[str, int]:
    outd = {}
    for k, v in q.parameters:
        try:
            outd[k] = int(v)
        except ValueError:
            raise RequestError(f"parameter {k}={v!r} is not an integer") from None
    return outd


RawHandler = Callable[[str, zenoh.Query], tuple[bytes, bytes | None]]


class RpcServer:
    """Answer ``<base>/rpc/<op>`` with ``ops[op](args)`` and ``<base>/<kind>/<name>`` with ``raw[kind]``.

    Args:
        session: an open zenoh session.
        base: the service's key prefix, e.g. ``corevla/default/registry``.
        ops: op name → function of the JSON arguments returning a JSON-able result.
        raw: kind → function (last key chunk, query) returning (payload, attachment).
        workers: answering threads.
    """

    def __init__(self, session: zenoh.Session, base: str, ops: dict[str, Callable[[dict], Any]], *,
                 raw: dict[str, RawHandler] | None = None, workers: int = 4, name: str = "rpc") -> None:
        self.base, self.ops, self.raw = base, ops, dict(raw or {})
        self.inbox: queue.Queue = queue.Queue()
        self.served = 0
        self._threads = [threading.Thread(target=self._work, name=f"{name}-worker-{i}", daemon=True)
                         for i in range(workers)]
        for t in self._threads:
            t.start()
        self._queryables = [session.declare_queryable(f"{base}/{kind}/*", self.inbox.put)
                            for kind in ("rpc", *self.raw)]

    def _work(self) -> None:
        while True:
            q = self.inbox.get()
            if q is None:
                return
            try:
                self._answer(q)
            except Exception:  # never let one request kill a worker
                log.exception("unexpected error answering %s", q.key_expr)
            finally:
                q.drop()

    def _answer(self, q: zenoh.Query) -> None:
        key = str(q.key_expr)
        kind, _, last = key[len(self.base) + 1:].partition("/")
        self.served += 1
        try:
            if kind == "rpc":
                result = self._rpc(last, q)
                q.reply(q.key_expr, json.dumps({"result": to_json(result)}, allow_nan=False).encode())
            elif kind in self.raw:
                payload, attachment = self.raw[kind](last, q)
                q.reply(q.key_expr, payload, attachment=attachment)
            else:
                raise RequestError(f"unknown endpoint {key!r}")
        except CorevlaError as exc:
            q.reply_err(json.dumps(error_to_wire(exc)).encode())
        except (pydantic.ValidationError, ValueError, TypeError, KeyError) as exc:
            q.reply_err(json.dumps(error_to_wire(RequestError(f"malformed request to {key}: {exc}"))).encode())
        except OSError as exc:
            q.reply_err(json.dumps({"type": "storage", "message": f"{key}: storage error: {exc}",
                                    "exit_code": 1}).encode())

    def _rpc(self, op: str, q: zenoh.Query) -> Any:
        fn = self.ops.get(op)
        if fn is None:
            raise RequestError(f"unknown op {op!r}; known: {', '.join(sorted(self.ops))}")
        raw = q.payload.to_bytes() if q.payload is not None else b"{}"
        try:
            args = json.loads(raw or b"{}")
        except (ValueError, UnicodeDecodeError) as exc:
            raise RequestError(f"op {op}: payload is not JSON ({exc})") from exc
        if not isinstance(args, dict):
            raise RequestError(f"op {op}: payload must be a JSON object of arguments, got {type(args).__name__}")
        return fn(args)

    def close(self) -> None:
        for qa in self._queryables:
            qa.undeclare()
        for _ in self._threads:
            self.inbox.put(None)
        for t in self._threads:
            t.join(timeout=5)


class RpcClient:
    """Calls of an :class:`RpcServer`; error replies become exceptions via ``error_from_wire``."""

    def __init__(self, session: zenoh.Session, base: str, *, timeout: float = 10.0, service: str = "service",
                 error_from_wire: Callable[[dict], Exception] | None = None,
                 unavailable: type[Exception] = ServiceUnavailable) -> None:
        self.session, self.base, self.timeout, self.service = session, base, timeout, service
        self.error_from_wire = error_from_wire or (lambda d: CorevlaError(d.get("message", "service error")))
        self.unavailable = unavailable

    def one(self, replies, what: str):
        """The single reply of a query, or the exception its error reply stands for."""
        got = None
        for reply in replies:
            if got is None:
                got = reply
        if got is None:
            raise self.unavailable(
                f"the {self.service} did not answer {what} (timeout {self.timeout:g} s, key {self.base}/…); "
                "is it running and reachable on this zenoh endpoint?")
        if got.ok is None:
            raw = got.err.payload.to_bytes()
            try:
                doc = json.loads(raw)
            except ValueError:
                raise self.unavailable(f"the {self.service} answered {what} with an unreadable error: {raw[:200]!r}") from None
            raise self.error_from_wire(doc if isinstance(doc, dict) else {"message": str(doc)})
        return got.ok

    def get(self, kind: str, name: str, params: str = "", payload: bytes | None = None):
        """Start a raw query ``<base>/<kind>/<name>?<params>`` (iterate the result for the reply)."""
        sel = f"{self.base}/{kind}/{name}" + (f"?{params}" if params else "")
        return self.session.get(sel, payload=payload, timeout=self.timeout)

    def call(self, op: str, **args: Any) -> Any:
        return self.call_raw(op, json.dumps({k: v for k, v in args.items() if v is not None}).encode())

    def call_raw(self, op: str, payload: bytes) -> Any:
        """One RPC with an already encoded JSON object of arguments (skips re-encoding large models)."""
        sample = self.one(self.get("rpc", op, payload=payload), f"op {op}")
        try:
            return json.loads(sample.payload.to_bytes())["result"]
        except (ValueError, KeyError, TypeError) as exc:
            raise self.unavailable(f"the {self.service}'s reply to {op} is not a result object ({exc})") from exc

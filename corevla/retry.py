"""The one retry helper: exponential backoff with full jitter, a deadline and a stop event.

Every role that waits for another (a client for its router, an actor for the queue's
acknowledgement, a launcher for a service) retries through :func:`retry`, so many clients
that lost the same service do not come back in lock step (full jitter: each delay is drawn
uniformly from ``[0, min(cap, base · 2^attempt)]``).

Example:
    >>> retry(lambda: client.ping(), on=(ServiceUnavailable,), max_wait_s=30)   # doctest: +SKIP
"""

from __future__ import annotations

import logging
import random
import threading
import time
from typing import Callable, TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")


class Stopped(Exception):
    """:func:`retry` gave up because its stop event was set."""


def backoff_delays(base_s: float = 0.1, cap_s: float = 5.0, rng: random.Random | None = None):
    """An endless sequence of jittered delays [s]: uniform in ``[0, min(cap_s, base_s · 2^k)]``."""
    rng = rng or random.Random()
    k = 0
    while True:
        yield rng.uniform(0.0, min(cap_s, base_s * (2 ** k)))
        k = min(k + 1, 30)


def retry(fn: Callable[[], T], *, on: tuple[type[BaseException], ...], max_wait_s: float | None = None,
          base_s: float = 0.1, cap_s: float = 5.0, stop: threading.Event | None = None,
          what: str = "") -> T:
    """Call ``fn`` until it returns, retrying on the exceptions ``on`` with jittered backoff.

    Args:
        on: the exceptions that mean "try again"; anything else propagates at once.
        max_wait_s: give up after this long [s] and re-raise the last error (None: never).
        base_s, cap_s: the first delay's upper bound and the largest delay [s].
        stop: give up (raising :class:`Stopped`) as soon as this event is set.
        what: named in the debug log of each retry.
    """
    deadline = None if max_wait_s is None else time.monotonic() + max_wait_s
    for delay in backoff_delays(base_s, cap_s):
        try:
            return fn()
        except on as exc:
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                raise
            if stop is not None and stop.is_set():
                raise Stopped(str(exc)) from exc
            if deadline is not None:
                delay = min(delay, max(deadline - now, 0.0))
            log.debug("retrying %s in %.2f s: %s", what or getattr(fn, "__name__", "call"), delay, exc)
            if stop is not None:
                if stop.wait(delay):
                    raise Stopped(str(exc)) from exc
            else:
                time.sleep(delay)
    raise AssertionError("unreachable")  # pragma: no cover

"""A standalone zenoh router for multi-machine runs (the pip wheel ships no zenohd)."""

from __future__ import annotations

import argparse
import signal
import threading

from corevla.transport import open_session


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--listen", action="append", default=None, help="endpoint, e.g. tcp/0.0.0.0:7447 (repeatable)")
    args = ap.parse_args()
    listen = args.listen or ["tcp/127.0.0.1:7447"]
    session = open_session("router", listen=listen)
    print(f"zenoh router {session.info.zid()} listening on {', '.join(listen)}; Ctrl-C to stop", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    stop.wait()
    session.close()


if __name__ == "__main__":
    main()

"""``corevla router``: a zenoh router for runs on several machines (the pip wheel ships no ``zenohd``)."""

from __future__ import annotations

import signal
import threading
from typing import Annotated, Optional

import typer

from cli.common import ConfigOpt, SetOpt, WorkdirOpt, handle_errors, load_cfg, out


@handle_errors
def router(listen: Annotated[Optional[list[str]], typer.Option(
               "--listen", help="Endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; default zenoh.listen).")] = None,
           connect: Annotated[Optional[list[str]], typer.Option(
               "--connect", help="Another router to link to, e.g. the control node's (repeatable).")] = None,
           config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None) -> None:
    """Route between the roles until stopped (Ctrl-C or SIGTERM): one on the control node, and
    optionally one per actor site linked to it with --connect."""
    from corevla.transport import open_session

    cfg = load_cfg(config, set_, workdir)
    eps = list(listen or cfg.zenoh.listen)
    session = open_session("router", listen=eps, connect=list(connect or []), scouting=cfg.zenoh.scouting,
                           security=cfg.zenoh)
    out.print(f"zenoh router {session.info.zid()} listening on {', '.join(eps)}"
              + (f", linked to {', '.join(connect)}" if connect else "") + "; Ctrl-C stops", highlight=False)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    stop.wait()
    session.close()

"""What every ``corevla`` command shares: option types, consoles, error handling."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from corevla.errors import CorevlaError

out = Console()
err = Console(stderr=True)

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="YAML config file (default: the embedded default, configs/default.yaml).")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="Override one config value, KEY.PATH=VALUE (YAML value); repeatable.")]
WorkdirOpt = Annotated[Optional[Path], typer.Option("--workdir", help="Folder for everything the command writes (default ./corevla-work).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON instead of a table.")]
ConnectOpt = Annotated[Optional[list[str]], typer.Option("--connect", help="Zenoh endpoint of a running service, e.g. tcp/127.0.0.1:7447 (repeatable).")]


def handle_errors(fn):
    """Print a :class:`CorevlaError` as one message (no traceback) and exit with its code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except CorevlaError as exc:
            err.print(f"[bold red]error:[/] {exc}", highlight=False, markup=True, soft_wrap=True)
            raise typer.Exit(exc.exit_code) from None

    return wrapper


def service_session(cfg, listen: list[str] | None, connect: list[str] | None):
    """The zenoh session of a service role: a client of ``connect`` (waiting up to a minute for a
    router that is still starting), else a router on ``listen`` (default ``zenoh.listen``, port
    0 → a free port). Returns (session, endpoints, how)."""
    from corevla.transport import concrete_endpoints, open_client, open_session

    if connect:
        return open_client(list(connect), scouting=cfg.zenoh.scouting), list(connect), "connected to"
    eps = concrete_endpoints(list(listen or cfg.zenoh.listen))
    return open_session("router", listen=eps, scouting=cfg.zenoh.scouting), eps, "listening on"


def stop_on_signals():
    """An event set by SIGINT or SIGTERM: services stop cleanly (and exit 0) when asked to."""
    import signal
    import threading

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop

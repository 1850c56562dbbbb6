"""What every ``corevla`` command shares: option types, consoles, the config, errors, JSON output."""

from __future__ import annotations

import contextlib
import functools
import json
import sys
from pathlib import Path
from typing import Annotated, Any, Iterator, Optional

import typer
from rich.console import Console

from corevla.config import CorevlaConfig, load_config
from corevla.errors import CorevlaError

out = Console()
err = Console(stderr=True)

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="YAML config file (default: the embedded default, configs/default.yaml).")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="Override one config value, KEY.PATH=VALUE (YAML value); repeatable.")]
WorkdirOpt = Annotated[Optional[Path], typer.Option("--workdir", help="Folder for everything the command writes (default ./corevla-work).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON (one compact line) instead of a table.")]
ConnectOpt = Annotated[Optional[list[str]], typer.Option("--connect", help="Zenoh endpoint of a running service, e.g. tcp/127.0.0.1:7447 (repeatable); without it the command works on the workdir's store.")]
ListenOpt = Annotated[Optional[list[str]], typer.Option("--listen", help="Listen on this zenoh endpoint (router mode), e.g. tcp/127.0.0.1:7450; repeatable. Port 0 picks a free one.")]


def load_cfg(path: Path | None, sets: list[str] | None, workdir: Path | None, *extra: str) -> CorevlaConfig:
    """The resolved config: defaults ← ``--config`` ← ``--set`` (and ``extra`` sets) ← ``--workdir``."""
    return load_config(path, [*(sets or []), *extra], workdir)


def emit_json(doc: Any) -> None:
    """Print ``doc`` as one compact JSON line on stdout: the one ``--json`` form of every command."""
    from corevla.rpc import to_json

    sys.stdout.write(json.dumps(to_json(doc), separators=(",", ":"), default=str) + "\n")
    sys.stdout.flush()


def say_to(as_json: bool):
    """Progress lines: to stdout normally, to stderr when stdout carries JSON."""
    return (lambda m: err.print(m, highlight=False)) if as_json else (lambda m: out.print(m, highlight=False))


@contextlib.contextmanager
def progress_bars(as_json: bool, console: Console | None = None) -> Iterator:
    """A rich progress bar per phase, called as ``(phase, done, total)``; None with ``--json``."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    if as_json:
        yield None
        return
    bars = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    console=console or out, transient=False)
    tasks: dict[str, int] = {}

    def update(phase: str, done: int, total: int) -> None:
        if phase not in tasks:
            tasks[phase] = bars.add_task(phase, total=total)
        bars.update(tasks[phase], completed=done, total=total)

    with bars:
        yield update


def handle_errors(fn):
    """Print a :class:`CorevlaError` as one message (no traceback) and exit with its code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except CorevlaError as exc:
            err.print(f"[bold red]error:[/] {exc}", highlight=False, markup=True, soft_wrap=True)
            raise typer.Exit(int(exc.exit_code)) from None

    return wrapper

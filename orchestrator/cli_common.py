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

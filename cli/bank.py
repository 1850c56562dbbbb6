"""``corevla bank …``: the regression bank, every case the loop has seen a policy fail.

It lives with the takeover queue's state: on the workdir's queue database or, with ``--connect
ENDPOINT``, through a running queue service (see :mod:`cli.queue` for who owns the database).
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Optional

import typer
from rich.table import Table

from cli.common import ConfigOpt, ConnectOpt, JsonOpt, SetOpt, WorkdirOpt, emit_json, handle_errors, load_cfg, out
from orchestrator.wiring import open_queue

app = typer.Typer(no_args_is_help=True, help="The regression bank: every (family, seed) a policy was seen to fail, "
                                             "and which versions failed and passed it.")


def _when(t: float) -> str:
    return dt.datetime.fromtimestamp(t).astimezone().isoformat(timespec="seconds")


def _versions(v: list[str]) -> str:
    return ", ".join(v) if len(v) <= 4 else f"{', '.join(v[:3])} and {len(v) - 3} more"


@app.command("ls")
@handle_errors
def ls(family: Annotated[Optional[str], typer.Option(help="Only the cases of this family.")] = None,
       limit: Annotated[int, typer.Option(min=1, help="At most this many.")] = 1000,
       connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
       as_json: JsonOpt = False) -> None:
    """List the bank's cases, by family and seed: where each came from, why it failed then, whether a
    takeover answered it, and the versions that failed and passed it."""
    cfg = load_cfg(config, set_, workdir)
    if family is not None:
        from orchestrator.wiring import suite_of

        suite_of(cfg).get(family)  # an unknown family is an error that names the known ones
    with open_queue(cfg, connect, create=False) as queue:
        cases = queue.bank_cases(family, limit)
    if as_json:
        emit_json(cases)
        return
    table = Table(title=f"{len(cases)} bank case(s)" + (f" of {family}" if family else ""))
    for col in ("family", "seed", "set", "from", "reason", "answered", "failed by", "passed by", "first seen"):
        table.add_column(col)
    for c in cases:
        table.add_row(c.family, str(c.seed), c.seed_set, c.source.value, c.reason or "-", "yes" if c.answered else "-",
                      _versions(c.failed_by) or "-", _versions(c.passed_by) or "-", _when(c.first_seen))
    out.print(table)


@app.command("show")
@handle_errors
def show(family: Annotated[str, typer.Argument(metavar="FAMILY")], seed: Annotated[int, typer.Argument(metavar="SEED")],
         connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
         as_json: JsonOpt = False) -> None:
    """One case: where it came from and every version's outcome on it."""
    cfg = load_cfg(config, set_, workdir)
    with open_queue(cfg, connect, create=False) as queue:
        case = queue.bank_case(family, seed)
    if as_json:
        emit_json(case)
        return
    out.print(f"[bold]{case.family}/{case.seed}[/] ({case.seed_set} seed): from {case.source.value} on "
              f"{_when(case.first_seen)}, {case.reason or 'no failure'}"
              + (f", episode {case.episode_id}" if case.episode_id else "")
              + ("; answered by a takeover" if case.answered else ""), highlight=False)
    out.print(f"  failed by: {', '.join(case.failed_by) or '-'}", highlight=False)
    out.print(f"  passed by: {', '.join(case.passed_by) or '-'}", highlight=False)


@app.command("stats")
@handle_errors
def stats(connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
          as_json: JsonOpt = False) -> None:
    """Cases per family and per source, how many a takeover answered, and the outcomes recorded."""
    cfg = load_cfg(config, set_, workdir)
    with open_queue(cfg, connect, create=False) as queue:
        s = queue.bank_stats()
    if as_json:
        emit_json(s)
        return
    out.print(f"{s.cases} case(s), {s.outcomes} outcome(s) recorded", highlight=False)
    for fam, row in sorted(s.by_family.items()):
        sources = ", ".join(f"{k} {v}" for k, v in row.items() if k not in ("cases", "answered"))
        out.print(f"  {fam}: {row['cases']} ({sources}); answered {row['answered']}", highlight=False)

"""``corevla queue …`` and ``corevla takeover``: the takeover queue and its workers."""

from __future__ import annotations

import datetime as dt
import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from corevla.config import CorevlaConfig, load_config
from corevla.errors import CorevlaError
from orchestrator.cli_common import (ConfigOpt, ConnectOpt, JsonOpt, SetOpt, WorkdirOpt, err, handle_errors, out,
                                     service_session, stop_on_signals)

app = typer.Typer(no_args_is_help=True, help="The takeover queue: durable, leased, prioritised failure reports.")


def _client(cfg: CorevlaConfig, connect: list[str] | None):
    from corevla.queue_client import QueueClient
    from corevla.transport import Keys, open_session

    eps = list(connect or cfg.zenoh.connect)
    if not eps:
        raise CorevlaError("no queue service to talk to: give --connect ENDPOINT (the one `corevla queue serve` "
                           "printed) or set zenoh.connect")
    session = open_session("client", connect=eps, scouting=cfg.zenoh.scouting)
    return session, QueueClient(session, Keys(cfg.zenoh.prefix, cfg.run.name), timeout=cfg.queue.timeout)


def queue_store(cfg: CorevlaConfig):
    """The workdir's queue database, opened as the config says (its owner: one service at a time)."""
    from takeover.queue_store import QueueStore

    q = cfg.queue
    return QueueStore(q.db_path(cfg.run.workdir), lease_s=q.lease_s, max_attempts=q.max_attempts,
                      budgets={"human": q.budget_human, "oracle": q.budget_oracle})


def _when(t: float | None) -> str:
    return "-" if t is None else dt.datetime.fromtimestamp(t).astimezone().isoformat(timespec="seconds")


@app.command("serve")
@handle_errors
def serve(listen: Annotated[Optional[list[str]], typer.Option(help="Listen on this zenoh endpoint (router mode); port 0 picks a free one.")] = None,
          connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None) -> None:
    """Serve the takeover queue over zenoh until interrupted (the queue database's single owner)."""
    from corevla.scenarios.suite import ScenarioSuite
    from corevla.transport import Keys
    from takeover.service import serve as run_service

    cfg = load_config(config, set_ or [], workdir)
    session, where, how = service_session(cfg, listen, connect)
    q = cfg.queue
    store = queue_store(cfg)
    stop = stop_on_signals()
    keys = Keys(cfg.zenoh.prefix, cfg.run.name)

    def ready(_svc) -> None:
        err.print(f"queue service: database {store.path}, keys {keys.root}/queue/**, "
                  f"{how} {', '.join(where)}", highlight=False)
        err.print("ready", highlight=False)

    try:
        run_service(store, session, keys, ScenarioSuite.default(cfg.scenarios.extra), cfg.detectors, stop=stop,
                    takeover_before_s=q.takeover_before_s, on_ready=ready)
    finally:
        store.close()
        session.close()


@app.command("submit")
@handle_errors
def submit(file: Annotated[str, typer.Argument(help="A FailureReport JSON file, a `corevla rollout --json` output (its failure_report), or - for stdin.")],
           connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
           as_json: JsonOpt = False) -> None:
    """Submit a failure report; returns once the queue has committed it (idempotent)."""
    from corevla.schemas import FailureReport, WireError, decode

    raw = sys.stdin.read() if file == "-" else _read(file)
    try:
        doc = json.loads(raw)
    except ValueError as exc:
        raise WireError(f"{file}: not JSON ({exc})") from exc
    if isinstance(doc, dict) and "failure_report" in doc:
        if doc["failure_report"] is None:
            raise WireError(f"{file}: a rollout output with no failure report (the episode was not flagged)")
        doc = doc["failure_report"]
    report = decode(json.dumps(doc), FailureReport)
    cfg = load_config(config, set_ or [], workdir)
    session, client = _client(cfg, connect)
    try:
        client.wait_ready(timeout=cfg.queue.timeout)
        ack = client.submit_until_acked(report, max_wait=cfg.queue.timeout)
    finally:
        session.close()
    if ack is None:
        raise CorevlaError(f"the queue did not acknowledge {report.episode_id} within {cfg.queue.timeout:g} s")
    if as_json:
        sys.stdout.write(ack.model_dump_json() + "\n")
    else:
        out.print(f"{'queued' if ack.created else 'already queued'}: {ack.item_id} ({ack.state.value})")


def _read(path: str) -> str:
    try:
        return Path(path).read_text()
    except OSError as exc:
        raise CorevlaError(f"{path}: cannot read ({exc.strerror})") from exc


@app.command("stats")
@handle_errors
def stats(connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
          as_json: JsonOpt = False) -> None:
    """Depth per state, age of the oldest pending item, answers per minute per worker kind."""
    cfg = load_config(config, set_ or [], workdir)
    session, client = _client(cfg, connect)
    try:
        s = client.stats()
    finally:
        session.close()
    if as_json:
        sys.stdout.write(json.dumps(s) + "\n")
        return
    out.print("depth: " + ", ".join(f"{k} {v}" for k, v in s["depth"].items()))
    age = s["oldest_pending_age_s"]
    out.print(f"oldest pending: {'-' if age is None else f'{age:.0f} s'}; clusters {s['clusters']}; round {s['round']}")
    out.print("answers/min (last %.0f min): %s" % (s["window_s"] / 60, ", ".join(
        f"{k} {v}" for k, v in s["answers_per_minute"].items()) or "-"))


@app.command("ls")
@handle_errors
def ls(state: Annotated[Optional[str], typer.Option(help="pending, claimed, answered, consumed or dead.")] = None,
       limit: Annotated[int, typer.Option(help="At most this many.")] = 100,
       connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
       as_json: JsonOpt = False) -> None:
    """List queue items, highest priority first."""
    from corevla.takeover import ItemState

    try:
        st = ItemState(state) if state else None
    except ValueError:
        raise CorevlaError(f"--state {state!r}: expected one of {', '.join(s.value for s in ItemState)}") from None
    cfg = load_config(config, set_ or [], workdir)
    session, client = _client(cfg, connect)
    try:
        items = client.ls(st, limit)
    finally:
        session.close()
    if as_json:
        sys.stdout.write(json.dumps([i.model_dump(mode="json") for i in items]) + "\n")
        return
    table = Table(title=f"{len(items)} item(s)")
    for col in ("id", "state", "family", "reason", "severity", "priority", "cluster", "attempts", "submitted"):
        table.add_column(col)
    for i in items:
        table.add_row(i.id, i.state.value, i.family, i.reason, f"{i.severity:.2f}", f"{i.priority:.2f}", i.cluster,
                      str(i.attempts), _when(i.submitted_at))
    out.print(table)


@app.command("show")
@handle_errors
def show(item_id: Annotated[str, typer.Argument(metavar="ID", help="An item id (the report's episode id).")],
         connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
         as_json: JsonOpt = False) -> None:
    """One item: its lifecycle with timestamps, and the takeover record when answered."""
    cfg = load_config(config, set_ or [], workdir)
    session, client = _client(cfg, connect)
    try:
        item = client.show(item_id)
    finally:
        session.close()
    if as_json:
        sys.stdout.write(item.model_dump_json(by_alias=True) + "\n")
        return
    out.print(f"[bold]{item.id}[/] {item.state.value} — {item.family}, {item.reason} (severity {item.severity:.2f}, "
              f"priority {item.priority:.2f}, cluster {item.cluster}, {item.attempts} attempt(s))")
    for h in item.history:
        out.print(f"  {_when(h['at'])}  {h['state']:<9} {h.get('worker') or '':<14} {h['detail']}", highlight=False)
    if item.record is not None:
        r = item.record
        out.print(f"  takeover by {r.worker_id} ({r.worker_kind.value}) from step {r.start_step}: "
                  f"{r.outcome.value}, verified by re-simulation; {len(r.takeover_actions)} actions; attention "
                  f"{r.attention_target.kind if r.attention_target else '-'} "
                  f"{r.attention_target.uid if r.attention_target else ''}", highlight=False)
    if item.dead_reason and item.state.value == "dead":
        out.print(f"  dead: {item.dead_reason}", highlight=False)


def takeover(worker: Annotated[str, typer.Option(help="oracle or human.")] = "oracle",
             connect: ConnectOpt = None,
             ident: Annotated[Optional[str], typer.Option("--id", help="Worker id (default <kind>-<pid>).")] = None,
             max_items: Annotated[Optional[int], typer.Option(help="Stop after answering this many.")] = None,
             until_empty: Annotated[bool, typer.Option(help="Stop when nothing is left to claim.")] = False,
             parallel: Annotated[int, typer.Option(help="Oracle worker processes to run side by side.")] = 1,
             slow_motion: Annotated[float, typer.Option(help="Human console: stretch the decision period by this factor.")] = 1.0,
             config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None, as_json: JsonOpt = False) -> None:
    """Answer takeover requests: replay each failure to the takeover point and drive from there."""
    import os
    import subprocess

    from corevla.takeover import WorkerKind
    from takeover.worker import run_worker

    try:
        kind = WorkerKind(worker)
    except ValueError:
        raise CorevlaError(f"--worker {worker!r}: expected oracle or human") from None
    cfg = load_config(config, set_ or [], workdir)
    eps = list(connect or cfg.zenoh.connect)
    if not eps:
        raise CorevlaError("no queue service to talk to: give --connect ENDPOINT or set zenoh.connect")
    if parallel > 1:
        if kind != WorkerKind.ORACLE:
            raise CorevlaError("--parallel is for oracle workers; a human console is one window")
        args, skip = [], False
        for a in sys.argv[1:]:
            if skip:
                skip = False
            elif a == "--parallel":
                skip = True
            elif not a.startswith("--parallel="):
                args.append(a)
        procs = [subprocess.Popen([sys.executable, "-m", "orchestrator.cli", *args, "--id", f"oracle-{os.getpid()}-{i}"])
                 for i in range(parallel)]
        codes = [p.wait() for p in procs]
        raise typer.Exit(max(codes))
    answer_fn = None
    if kind == WorkerKind.HUMAN:
        from takeover.console import HumanConsole

        answer_fn = HumanConsole(cfg, worker_id=ident or f"human-{os.getpid()}", slow_motion=slow_motion).answer
    counts = run_worker(cfg, kind, ident or f"{kind.value}-{os.getpid()}", eps, max_items=max_items,
                        until_empty=until_empty, answer_fn=answer_fn,
                        progress=None if as_json else (lambda m: out.print(m, highlight=False)))
    if as_json:
        sys.stdout.write(json.dumps(counts) + "\n")
    else:
        out.print(", ".join(f"{k} {v}" for k, v in counts.items()))

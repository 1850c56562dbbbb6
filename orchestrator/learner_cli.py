"""``corevla pretrain``, ``corevla learn`` and ``corevla learner serve``: the Refine half.

The registry is the local store of ``--workdir`` unless ``--connect`` names the zenoh
endpoint of running services (registry and queue). ``--from-queue`` without ``--connect``
serves the workdir's queue database in this process for the duration of the command.
"""

from __future__ import annotations

import contextlib
import json
import threading
from pathlib import Path
from typing import Annotated, Iterator, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from corevla.config import CorevlaConfig, load_config
from corevla.errors import CorevlaError
from orchestrator.cli_common import ConfigOpt, ConnectOpt, JsonOpt, SetOpt, WorkdirOpt, err, handle_errors, out
from orchestrator.registry_cli import open_registry

DeviceOpt = Annotated[Optional[str], typer.Option("--device", help="cpu, cuda or cuda:N (default learner.device).")]

app = typer.Typer(help="The learner role: `corevla learner serve` consumes answered takeovers and runs rounds.",
                  no_args_is_help=True)


def _cfg(config, set_, workdir, device) -> CorevlaConfig:
    sets = list(set_ or [])
    if device is not None:
        sets.append(f"learner.device={device}")
    return load_config(config, sets, workdir)


def _say(as_json: bool):
    return (lambda m: err.print(m, highlight=False)) if as_json else (lambda m: out.print(m, highlight=False))


@contextlib.contextmanager
def _progress(as_json: bool) -> Iterator:
    """A rich progress bar per phase, called as ``(phase, done, total)``."""
    if as_json:
        yield None
        return
    bars = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    console=out, transient=False)
    tasks: dict[str, int] = {}

    def update(phase: str, done: int, total: int) -> None:
        if phase not in tasks:
            tasks[phase] = bars.add_task(phase, total=total)
        bars.update(tasks[phase], completed=done, total=total)

    with bars:
        yield update


@contextlib.contextmanager
def open_queue(cfg: CorevlaConfig, connect: list[str] | None) -> Iterator:
    """A queue client: of the service at ``connect``, else of the workdir's queue database served
    in this process (on a free loopback port) while the block runs."""
    from corevla.queue_client import QueueClient
    from corevla.transport import Keys, concrete_endpoints, open_session

    keys = Keys(cfg.zenoh.prefix, cfg.run.name)
    if connect:
        session = open_session("client", connect=list(connect), scouting=cfg.zenoh.scouting)
        try:
            yield QueueClient(session, keys, timeout=cfg.queue.timeout)
        finally:
            session.close()
        return
    from corevla.scenarios.suite import ScenarioSuite
    from orchestrator.queue_cli import queue_store
    from takeover.service import serve

    db = cfg.queue.db_path(cfg.run.workdir)
    if not db.is_file():
        raise CorevlaError(f"--from-queue: no queue database at {db} (run `corevla run` first, or give --connect "
                           "ENDPOINT of a running queue service)")
    q = cfg.queue
    store = queue_store(cfg)
    eps = concrete_endpoints(["tcp/127.0.0.1:0"])
    router = open_session("router", listen=eps, scouting=False)
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=serve, args=(store, router, keys, ScenarioSuite.default(cfg.scenarios.extra),
                                                  cfg.detectors), kwargs={"stop": stop, "on_ready": lambda _: ready.set(),
                                                                          "takeover_before_s": q.takeover_before_s},
                              daemon=True, name="embedded-queue")
    thread.start()
    ready.wait(30)
    session = open_session("client", connect=eps, scouting=False)
    try:
        client = QueueClient(session, keys, timeout=cfg.queue.timeout)
        client.wait_ready(30)
        yield client
    finally:
        session.close()
        stop.set()
        thread.join(timeout=10)
        router.close()
        store.close()


def pretrain(episodes: Annotated[Optional[int], typer.Option(help="Demonstration episodes (default learner.demo_episodes).")] = None,
             device: DeviceOpt = None, connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
             workdir: WorkdirOpt = None, as_json: JsonOpt = False) -> None:
    """The pre-stage: clone the idm demonstrator on nominal traffic (with DAgger rounds), measure it on gate
    seeds and publish it (producer pretrain); it becomes champion when the registry has none."""
    from learner.pretrain import run_pretrain

    cfg = _cfg(config, set_, workdir, device)
    with open_registry(cfg, connect) as registry, _progress(as_json) as progress:
        res = run_pretrain(cfg, registry, episodes=episodes, say=_say(as_json), progress=progress)
    if as_json:
        out.print_json(json.dumps(res, default=str))
        return
    from rich.table import Table

    table = Table(title=f"{res['version']} on gate seeds")
    for col in ("family", "success", "failures"):
        table.add_column(col)
    for fam, row in res["success"].items():
        table.add_row(fam, f"{row['successes']}/{row['episodes']} ({row['rate']:.0%})",
                      ", ".join(f"{k} {v}" for k, v in row["failures"].items()) or "-")
    out.print(table)
    m = res["metrics"]
    out.print(f"published [cyan]{res['version']}[/] (champion: {res['champion']}); held-out loss "
              f"{m.get('holdout_loss_before', float('nan')):.3f} → {m.get('holdout_loss', float('nan')):.3f}, "
              f"accuracy {m.get('holdout_accuracy', float('nan')):.1%}; {res['states']} states, "
              f"{res['timings']['total_s']:.0f} s", highlight=False)


def learn(method: Annotated[str, typer.Option(help="dpo, bc (HG-DAgger) or dpo-no-anchor.")] = "dpo",
          base: Annotated[str, typer.Option(help="The reference version (frozen) the candidate starts from.")] = "@champion",
          from_queue: Annotated[bool, typer.Option("--from-queue", help="Learn from the answered takeovers waiting in the queue (marked consumed after publishing).")] = False,
          takeovers: Annotated[Optional[Path], typer.Option(help="Learn from takeover records: a JSONL file, a JSON list, or a round folder.")] = None,
          max_takeovers: Annotated[Optional[int], typer.Option(help="At most this many takeovers from the queue (highest priority first).")] = None,
          resume: Annotated[bool, typer.Option("--resume", help="Rerun the rounds of this workdir that did not finish (from their manifests).")] = False,
          device: DeviceOpt = None, connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
          workdir: WorkdirOpt = None, as_json: JsonOpt = False) -> None:
    """One refinement round: pairs from answered takeovers, DPO (or a baseline) against --base, publish the
    candidate with lineage (parent, takeovers, hyper-parameters, metrics)."""
    from learner.rounds import pending_rounds, read_takeovers, records_from_queue, resume_round, run_round

    cfg = _cfg(config, set_, workdir, device)
    say = _say(as_json)
    if sum([from_queue, takeovers is not None, resume]) != 1:
        raise CorevlaError("give exactly one of --from-queue, --takeovers FILE or --resume")

    def epoch_line(row: dict) -> None:
        keys = ("loss", "rewards/accuracies", "rewards/margins", "nll", "kl")
        say(f"  epoch {row['epoch']}: " + ", ".join(f"{k} {row[k]:.4f}" for k in keys if k in row))

    with open_registry(cfg, connect) as registry:
        if resume:
            todo = pending_rounds(cfg)
            if not todo:
                say("no unfinished rounds in this workdir")
            results = []
            for d in todo:
                with (open_queue(cfg, connect) if _wants_queue(d) else contextlib.nullcontext()) as queue:
                    results.append(resume_round(cfg, registry, d, queue=queue, say=say))
            res: dict = {"resumed": results}
        elif from_queue:
            with open_queue(cfg, connect) as queue:
                records = records_from_queue(queue, max_takeovers)
                say(f"{len(records)} answered takeovers in the queue")
                res = run_round(cfg, registry, records, base=base, method=method, queue=queue, say=say,
                                source="queue", on_epoch=None if as_json else epoch_line)
        else:
            records = read_takeovers(takeovers)
            res = run_round(cfg, registry, records, base=base, method=method, say=say, source=str(takeovers),
                            on_epoch=None if as_json else epoch_line)
    if as_json:
        res.pop("history", None)
        out.print_json(json.dumps(res, default=str))
        return
    for r in (res.get("resumed") or [res]):
        m = r.get("metrics", {})
        out.print(f"published [cyan]{r['version']}[/] (parent {r.get('parent', '?')}, round {r.get('round', '?')}, "
                  f"{r.get('method', '')}): pairs {m.get('data/state_pairs')}, chosen greedy "
                  f"{m.get('pairs/chosen_greedy', float('nan')):.0%}, retention agreement "
                  f"{m.get('retention/agreement', float('nan')):.0%}, KL {m.get('retention/kl', float('nan')):.4f}; "
                  f"{len(r.get('consumed', []))} takeovers consumed", highlight=False)


def _wants_queue(directory: Path) -> bool:
    try:
        return json.loads((directory / "manifest.json").read_text()).get("source") == "queue"
    except (OSError, ValueError):
        return False


@app.command("serve")
@handle_errors
def serve(connect: ConnectOpt = None, method: Annotated[Optional[str], typer.Option(help="Round method (default learner.method).")] = None,
          once: Annotated[bool, typer.Option("--once", help="Run one round when enough takeovers wait, then exit.")] = False,
          device: DeviceOpt = None, config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None) -> None:
    """The learner worker: over zenoh, consume answered takeovers, run a round when asked or when
    learner.trigger_takeovers wait, publish the candidate to the registry service."""
    from learner.worker import run_learner

    cfg = _cfg(config, set_, workdir, device)
    eps = list(connect or cfg.zenoh.connect)
    if not eps:
        raise CorevlaError("the learner worker talks to the queue and registry services: give --connect ENDPOINT")
    run_learner(cfg, eps, method=method, once=once, say=lambda m: err.print(m, highlight=False))

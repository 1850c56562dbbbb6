"""``corevla run`` (the embedded default), ``corevla scenarios``, ``corevla config``."""

from __future__ import annotations

import contextlib
import sys
from typing import Annotated, Iterator, Optional

import typer
from rich.table import Table

from cli.common import ConfigOpt, ConnectOpt, JsonOpt, SetOpt, WorkdirOpt, emit_json, err, handle_errors, load_cfg, out
from corevla.config import dump_config

scenarios_app = typer.Typer(no_args_is_help=True, help="The scenario suite.")
config_app = typer.Typer(no_args_is_help=True, help="The run configuration.")


@handle_errors
def run(config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
        rounds: Annotated[Optional[int], typer.Option(help="Rounds of the loop (overrides loop.rounds; 0: until stopped).")] = None,
        actors: Annotated[Optional[int], typer.Option(help="Actor processes (overrides actor.count).")] = None,
        collect_only: Annotated[bool, typer.Option("--collect-only", help="Only the Collect half: actors drive actor.policy for actor.episodes each, the oracle answers what they flag (no learner, no gate).")] = False,
        episodes: Annotated[Optional[int], typer.Option(help="--collect-only: episodes per actor (overrides actor.episodes).")] = None,
        serial: Annotated[bool, typer.Option("--serial", help="Every role in this one process, no zenoh (run.serial): the loop's actors drive one episode at a time in the collect phase (with --collect-only: the Collect half). For benchmarks, debugging and fast tests.")] = False,
        rerun: Annotated[bool, typer.Option("--rerun", help="Stream the loop to a Rerun viewer, spawned (the native viewer) unless --rerun-serve or --rerun-url.")] = False,
        rerun_actors: Annotated[int, typer.Option(help="With --rerun: how many actors stream their episodes step by step (rerun.actors).")] = 1,
        rerun_serve: Annotated[bool, typer.Option("--rerun-serve", help="With --rerun: serve Rerun's web viewer for a browser instead of spawning the native one.")] = False,
        rerun_url: Annotated[Optional[str], typer.Option(help="With --rerun: stream to this running viewer or server (its gRPC URL, e.g. rerun+http://127.0.0.1:9876/proxy) instead of starting one.")] = None,
        connect: ConnectOpt = None, as_json: JsonOpt = False) -> None:
    """The main job: the unattended Collect-and-Refine loop on the embedded default.

    Starts, on this machine, a zenoh router on loopback, the takeover queue and registry services, the learner, the oracle workers and the actors, supervised (a crashed or hung role is restarted), and the controller: an empty registry is bootstrapped by the pre-stage; then each round collects the champion's failures until loop.takeovers are answered, learns a candidate from them, gates it against the champion and promotes it only on the gate's word. The round's state is durable: stop it (Ctrl-C) or kill it, run it again, and it resumes. With --connect, only the controller runs, against roles started elsewhere.
    """
    extra = ([f"actor.count={actors}"] * (actors is not None) + [f"actor.episodes={episodes}"] * (episodes is not None)
             + [f"loop.rounds={rounds}"] * (rounds is not None) + ["run.serial=true"] * serial)
    if rerun:
        url, hint = rerun_url, f"live view: streaming to {rerun_url}"
        if url is None:
            from corevla.viz.live import start_viewer

            url, hint = start_viewer(serve=rerun_serve)
        (err if as_json else out).print(hint, highlight=False)
        extra += [f"rerun.url={url}", f"rerun.actors={rerun_actors}"]
    cfg = load_cfg(config, set_, workdir, *extra)
    if collect_only:
        return _collect(cfg, as_json)
    if connect:
        return _controller_alone(cfg, list(connect), as_json)
    from orchestrator.launch import run_loop, run_loop_serial

    say = (lambda m: err.print(m, highlight=False)) if as_json else (lambda m: out.print(m, highlight=False))
    if not as_json:
        out.print(f"[bold]corevla run[/] — the Collect-and-Refine loop, run [cyan]{cfg.run.name}[/], workdir "
                  f"[cyan]{cfg.run.workdir}[/]; {cfg.loop.rounds or 'endless'} round(s): collect "
                  f"{cfg.loop.takeovers} answered takeovers, learn ({cfg.learner.method.value}), gate, promote or "
                  f"reject. {cfg.actor.count} actor(s), {cfg.takeover.workers} oracle worker(s). Ctrl-C stops; "
                  "running it again resumes the round.")
    with _live(as_json) as tick:
        report = (run_loop_serial if cfg.run.serial else run_loop)(cfg, say=say, on_tick=tick)
    if not as_json and not out.is_terminal:
        out.print()
    if as_json:
        emit_json(report.to_json())
        return
    for r in report.rounds:
        out.print(f"round {r.number}: {r.verdict or r.phase.value} — candidate {r.candidate or '-'} against "
                  f"{r.champion}" + (f"; {r.promoted}" if r.promoted else "")
                  + (f"; report {r.report}" if r.report else ""), highlight=False)
    out.print(f"{report.episodes} episodes in {report.wall_s:.0f} s; logs in {report.run_dir / 'logs'}; the loop's "
              f"record in {cfg.run.workdir}/loop/", highlight=False)


@contextlib.contextmanager
def _live(as_json: bool) -> Iterator:
    """A live view of the loop (rich), refreshed by the launcher about once a second."""
    if as_json:
        yield None
        return
    from rich.live import Live

    live = Live(console=out, refresh_per_second=2, transient=False)

    def tick(status, roles: dict) -> None:
        live.update(_status_view(status, roles))

    with live:
        yield tick


def _status_view(status, roles: dict):
    """The live view: the round and its phase (a bar for collection and for the gate), the
    champion and the last verdicts, the queue by state, the actors, the roles and their restarts."""
    from rich.console import Group
    from rich.progress_bar import ProgressBar
    from rich.table import Table as Grid

    c = status.controller
    phase = c.get("phase", "starting")
    head = f"[bold]round {c.get('round') or '-'}[/] · [cyan]{phase}[/] · champion [cyan]{c.get('champion') or '-'}[/]"
    if c.get("candidate"):
        head += f" · candidate [cyan]{c['candidate']}[/]"
    detail = ""
    if phase == "collect" and "wanted" in c:
        detail = f"answered {c.get('answered', 0)}/{c['wanted']} takeovers, {c.get('collect_s', 0):.0f} s"
    elif phase == "gate" and c.get("gate"):
        detail = c["gate"]
    elif c.get("learner"):
        job = c["learner"]
        detail = f"learner: {job.get('job', 'round')}" + (f", epoch {job['epoch']}" if "epoch" in job else "")
    bar = Grid.grid(padding=(0, 1))
    bar.add_column(width=40)
    bar.add_column()
    total = c.get("total") or 0
    bar.add_row(ProgressBar(total=max(total, 1), completed=c.get("done", 0) if total else 0, width=40), detail)
    queue = "queue: " + (", ".join(f"{k} {v}" for k, v in status.queue.items()) or "-")
    actors = Table(box=None, show_header=True, header_style="bold")
    for col in ("actor", "episodes", "steps/s", "failures", "policy"):
        actors.add_column(col)
    for name, a in sorted(status.actors.items()):
        actors.add_row(name, str(a["episodes"]), f"{a['steps'] / max(a['wall_s'], 1e-9):.1f}", str(a["failures"]),
                       a["policy"])
    parts = []
    for name, r in roles.items():
        note = ("" if r["alive"] else " (down)") + (f" ×{r['restarts']} restarts" if r["restarts"] else "")
        parts.append(name + note)
    verdicts = " · ".join(f"round {n}: {cand} {v}" for n, cand, v in c.get("verdicts", [])) or "no verdict yet"
    return Group(head, bar, queue, actors, f"[dim]roles: {', '.join(parts)}[/]", f"verdicts: {verdicts}")


def _collect(cfg, as_json: bool) -> None:
    """The Collect half alone (``--collect-only``): actors, the queue and its oracle workers."""
    from corevla.scenarios.suite import ScenarioSuite
    from orchestrator.launch import run_embedded

    mix = cfg.scenarios.mix or {n: 1.0 for n in ScenarioSuite.default(cfg.scenarios.extra).names()}
    if not as_json:
        out.print(f"[bold]corevla run --collect-only[/] — run [cyan]{cfg.run.name}[/], workdir [cyan]{cfg.run.workdir}[/]")
        where = ("every role in this process (serial mode)" if cfg.run.serial
                 else "a zenoh router on loopback; each role in a process of its own")
        out.print(f"This run: {where}; {cfg.actor.count} actor(s) × {cfg.actor.episodes} episode(s), policy "
                  f"[cyan]{cfg.actor.policy}[/], {cfg.actor.seed_set} seeds, families {', '.join(mix)}; each failure "
                  "is flagged and written under the run folder"
                  + (", each episode recorded to MCAP" if cfg.actor.record else "")
                  + (f"; flagged reports go to the takeover queue and {cfg.takeover.workers} oracle worker(s) "
                     "answer them." if cfg.queue.submit else "."))
    state = {"n": -1}

    def progress(report, total):
        if not as_json and len(report.episodes) != state["n"]:
            state["n"] = len(report.episodes)
            last = report.episodes[-1] if report.episodes else None
            if last is not None:
                verdict = "[green]success[/]" if last.success else f"[red]{last.failure_reason.value if last.failure_reason else 'failed'}[/]"
                out.print(f"  [{len(report.episodes)}/{total}] {last.sender}: {last.family} seed {last.seed} → {verdict} "
                          f"({last.steps} steps, {last.wall_s:.1f} s)")

    report = run_embedded(cfg, progress=progress, say=None if as_json else (lambda m: out.print(m, highlight=False)))
    if as_json:
        emit_json(report.to_json())
    else:
        table = Table(title=f"episodes by family ({report.endpoint})")
        for col in ("family", "episodes", "success", "failures"):
            table.add_column(col)
        for fam, row in sorted(report.by_family().items()):
            table.add_row(fam, str(row["episodes"]), str(row["success"]),
                          ", ".join(f"{k} {v}" for k, v in row["reasons"].items()) or "-")
        out.print(table)
        out.print(f"{len(report.failures)} failure report(s) in {report.run_dir / 'failures'}; summary in "
                  f"{report.run_dir / 'summary.json'}")
        if report.queue_stats:
            where = (cfg.queue.db_path(cfg.run.workdir) if cfg.queue.backend == "sqlite"
                     else f"PostgreSQL schema {cfg.queue.postgres.db_schema}")
            how = "" if cfg.queue.backend == "sqlite" else " with this run's --config/--set"
            out.print(f"takeovers are kept in {where}; to browse them: `corevla queue ls --workdir {cfg.run.workdir}`"
                      f"{how}", highlight=False)
    if report.actor_errors:
        for actor_id, msg in report.actor_errors.items():
            err.print(f"[bold red]{actor_id} failed:[/] {msg}", highlight=False)
        raise typer.Exit(1)


def _controller_alone(cfg, connect: list[str], as_json: bool) -> None:
    """The controller as a role of its own, against a router where the other roles run."""
    from corevla.learner_api import LearnerClient
    from corevla.queue_client import QueueClient
    from corevla.registry_client import RemoteRegistry
    from orchestrator.controller import Controller
    from orchestrator.wiring import client_session, keys_of, stop_on_signals

    say = (lambda m: err.print(m, highlight=False)) if as_json else (lambda m: out.print(m, highlight=False))
    session = client_session(cfg, connect)
    try:
        keys = keys_of(cfg)
        queue = QueueClient(session, keys, timeout=cfg.queue.timeout)
        learner = LearnerClient(session, keys, timeout=cfg.registry.timeout)
        queue.wait_ready(60.0)
        learner.wait_ready(60.0)
        registry = RemoteRegistry(session, keys, timeout=cfg.registry.timeout,
                                  chunk_bytes=cfg.registry.chunk_kib * 1024)
        from corevla.transport import Heartbeat

        beat = Heartbeat(session, keys, "controller", "controller-0")  # readiness: `corevla health --role controller`
        controller = Controller(cfg, registry, queue, learner, say=say)
        episodes = _count_episodes(session, keys, controller)  # a round's takeover rate, as the launcher counts it
        try:
            rounds = controller.run(stop=stop_on_signals())
        finally:
            episodes.undeclare()
            beat.close()
    finally:
        session.close()
    if as_json:
        emit_json([r.model_dump(mode="json") for r in rounds])


def _count_episodes(session, keys, controller):
    """Count the actors' episodes (and how many were flagged) into the controller's round."""
    from corevla.schemas import EpisodeSummary, WireError, decode

    def on_episode(sample) -> None:
        try:
            controller.note_episode(decode(sample.payload.to_bytes(), EpisodeSummary).flagged)
        except WireError as exc:  # a bad message costs that message only
            err.print(f"ignored a malformed episode summary on {sample.key_expr}: {exc}", highlight=False)

    return session.declare_subscriber(keys.episode(), on_episode)


@scenarios_app.command("list")
@handle_errors
def scenarios_list(config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None, as_json: JsonOpt = False) -> None:
    """List the scenario families: kind, description, seed-set sizes."""
    from corevla.scenarios.suite import ScenarioSuite

    cfg = load_cfg(config, set_, workdir)
    fams = [f.describe() for f in ScenarioSuite.default(cfg.scenarios.extra)]
    if as_json:
        emit_json(fams)
        return
    table = Table(title="scenario families")
    for col in ("name", "kind", "description", "collection / gate / report seeds"):
        table.add_column(col)
    for f in fams:
        s = f["seed_sets"]
        table.add_row(f["name"], f["kind"], f["description"], f"{s['collection']} / {s['gate']} / {s['report']}")
    out.print(table)
    out.print(f"Success, every family: {fams[0]['success'] if fams else '-'}.")


@scenarios_app.command("show")
@handle_errors
def scenarios_show(family: Annotated[str, typer.Argument(metavar="FAMILY", help="A scenario family (corevla scenarios list).")],
                   config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
                   as_json: JsonOpt = False) -> None:
    """One family: what it tests, and the parameters it draws per seed, in draw order, each with its
    distribution, support and units (the nominal distribution; the gate's proposals draw the same names)."""
    from corevla.scenarios.suite import ScenarioSuite

    cfg = load_cfg(config, set_, workdir)
    fam = ScenarioSuite.default(cfg.scenarios.extra).get(family)
    params = fam.parameters()
    doc = fam.describe() | {"parameters": None if params is None else [p.describe() for p in params]}
    if as_json:
        emit_json(doc)
        return
    out.print(f"[bold]{fam.name}[/] ({fam.kind.value}): {fam.description}", highlight=False)
    if params is None:
        out.print("Its env class draws its parameters in its own sample_scenario(): they are not declared.",
                  highlight=False)
        return
    if not params:
        out.print("It draws no parameters per seed: every instance is its defaults.", highlight=False)
        return
    table = Table(title=f"{fam.name}: parameters drawn per seed, in draw order")
    for col in ("name", "distribution", "support", "units", "what it sets"):
        table.add_column(col)
    for p in doc["parameters"]:
        table.add_row(p["name"], p["distribution"], p["support"], p["units"] or "-", p["doc"])
    out.print(table)


@config_app.command("show")
@handle_errors
def config_show(config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None) -> None:
    """Print the resolved configuration as YAML."""
    sys.stdout.write(dump_config(load_cfg(config, set_, workdir)))


__all__ = ["config_app", "run", "scenarios_app"]

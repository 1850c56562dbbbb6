"""``corevla run`` (the embedded default), ``corevla scenarios``, ``corevla config``."""

from __future__ import annotations

import sys
from typing import Annotated, Optional

import typer
from rich.table import Table

from cli.common import ConfigOpt, JsonOpt, SetOpt, WorkdirOpt, emit_json, err, handle_errors, load_cfg, out
from corevla.config import dump_config

scenarios_app = typer.Typer(no_args_is_help=True, help="The scenario suite.")
config_app = typer.Typer(no_args_is_help=True, help="The run configuration.")


@handle_errors
def run(config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
        actors: Annotated[Optional[int], typer.Option(help="Actor processes (overrides actor.count).")] = None,
        episodes: Annotated[Optional[int], typer.Option(help="Episodes per actor (overrides actor.episodes).")] = None,
        serial: Annotated[bool, typer.Option("--serial", help="Every role in this one process, no zenoh (run.serial): for debugging and fast tests.")] = False,
        as_json: JsonOpt = False) -> None:
    """Run the main job on the embedded default: every role on this machine, over loopback zenoh.

    Today this starts the Collect half: the takeover queue, its oracle workers and N actor processes that drive the policy in closed loop on the scenario mix and flag failures into the queue. The Refine half runs as `corevla pretrain` and `corevla learn --from-queue` on the same workdir; the gate and the unattended loop join them in a later release.
    """
    from corevla.scenarios.suite import ScenarioSuite
    from orchestrator.launch import run_embedded

    extra = [f"actor.count={actors}"] * (actors is not None) + [f"actor.episodes={episodes}"] * (episodes is not None)
    cfg = load_cfg(config, set_, workdir, *extra, *(["run.serial=true"] if serial else []))
    mix = cfg.scenarios.mix or {n: 1.0 for n in ScenarioSuite.default(cfg.scenarios.extra).names()}
    if not as_json:
        out.print(f"[bold]corevla run[/] — run [cyan]{cfg.run.name}[/], workdir [cyan]{cfg.run.workdir}[/]")
        out.print("Plan: the Collect-and-Refine loop. This command runs Collect — actors, the takeover queue and "
                  "its oracle workers. Refine runs on the same workdir: `corevla pretrain`, then `corevla learn "
                  "--from-queue`. Coming: the regression gate and the unattended loop.")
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
            out.print(f"takeovers are kept in {cfg.queue.db_path(cfg.run.workdir)}; to browse them: "
                      f"`corevla queue ls --workdir {cfg.run.workdir}`", highlight=False)
    if report.actor_errors:
        for actor_id, msg in report.actor_errors.items():
            err.print(f"[bold red]{actor_id} failed:[/] {msg}", highlight=False)
        raise typer.Exit(1)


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


@config_app.command("show")
@handle_errors
def config_show(config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None) -> None:
    """Print the resolved configuration as YAML."""
    sys.stdout.write(dump_config(load_cfg(config, set_, workdir)))


__all__ = ["config_app", "run", "scenarios_app"]

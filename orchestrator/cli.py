"""The ``corevla`` command line.

Every command takes ``--config FILE``, ``--set KEY.PATH=VALUE`` (repeatable) and
``--workdir DIR``; commands whose output is data take ``--json``. Errors are printed as one
clear message (no traceback) with a non-zero exit code: 2 for bad input or config, 3 for a
replay that cannot run, 4 an alias compare-and-set conflict, 5 a corrupt blob, 6 a protected
alias moved without promotion or --force, 1 otherwise.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from corevla.config import CorevlaConfig, dump_config, load_config
from orchestrator.cli_common import ConfigOpt, JsonOpt, SetOpt, WorkdirOpt, err, handle_errors, out
from orchestrator.queue_cli import app as queue_app
from orchestrator.queue_cli import takeover as queue_takeover
from orchestrator.learner_cli import app as learner_app
from orchestrator.learner_cli import learn as learner_learn
from orchestrator.learner_cli import pretrain as learner_pretrain
from orchestrator.registry_cli import app as registry_app

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  help="corevla: Collect-and-Refine continual learning for driving policies.")
scenarios_app = typer.Typer(no_args_is_help=True, help="The scenario suite.")
config_app = typer.Typer(no_args_is_help=True, help="The run configuration.")
app.add_typer(scenarios_app, name="scenarios")
app.add_typer(config_app, name="config")
app.add_typer(registry_app, name="registry")
app.add_typer(queue_app, name="queue")
app.command("takeover")(handle_errors(queue_takeover))
app.add_typer(learner_app, name="learner")
app.command("pretrain")(handle_errors(learner_pretrain))
app.command("learn")(handle_errors(learner_learn))


def _config(config: Path | None, sets: list[str] | None, workdir: Path | None) -> CorevlaConfig:
    return load_config(config, sets or [], workdir)


@app.callback()
def _root(verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log at INFO level.")] = False) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


# -- run ------------------------------------------------------------------------------------
@app.command()
@handle_errors
def run(config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
        actors: Annotated[Optional[int], typer.Option(help="Actor processes (overrides actor.count).")] = None,
        episodes: Annotated[Optional[int], typer.Option(help="Episodes per actor (overrides actor.episodes).")] = None,
        as_json: JsonOpt = False) -> None:
    """Run the main job on the embedded default: every role on this machine, over loopback zenoh.

    Today this starts the Collect half: the takeover queue, its oracle workers and N actor processes that drive the policy in closed loop on the scenario mix and flag failures into the queue. The Refine half runs as `corevla pretrain` and `corevla learn --from-queue` on the same workdir; the gate and the unattended loop join them in a later release.
    """
    from orchestrator.launch import run_embedded

    sets = list(set_ or [])
    if actors is not None:
        sets.append(f"actor.count={actors}")
    if episodes is not None:
        sets.append(f"actor.episodes={episodes}")
    cfg = _config(config, sets, workdir)
    from corevla.scenarios.suite import ScenarioSuite

    mix = cfg.scenarios.mix or {n: 1.0 for n in ScenarioSuite.default(cfg.scenarios.extra).names()}
    if not as_json:
        out.print(f"[bold]corevla run[/] — run [cyan]{cfg.run.name}[/], workdir [cyan]{cfg.run.workdir}[/]")
        out.print("Plan: the Collect-and-Refine loop. This command runs Collect — actors, the takeover queue and "
                  "its oracle workers. Refine runs on the same workdir: `corevla pretrain`, then `corevla learn "
                  "--from-queue`. Coming: the regression gate and the unattended loop.")
        out.print(f"This run: a zenoh router on loopback; {cfg.actor.count} actor process(es) × "
                  f"{cfg.actor.episodes} episode(s), policy [cyan]{cfg.actor.policy}[/], "
                  f"{cfg.actor.seed_set} seeds, families {', '.join(mix)}; each failure is flagged, "
                  "published and written under the run folder" + (", each episode recorded to MCAP" if cfg.actor.record else "")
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
        out.print_json(json.dumps(report.to_json()))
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
                      f"`corevla queue serve --workdir {cfg.run.workdir}` and `corevla queue ls --connect ENDPOINT`",
                      highlight=False)
    if report.actor_errors:
        for actor_id, msg in report.actor_errors.items():
            err.print(f"[bold red]{actor_id} failed:[/] {msg}", highlight=False)
        raise typer.Exit(1)


# -- actor role -----------------------------------------------------------------------------
@app.command()
@handle_errors
def actor(config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
          connect: Annotated[Optional[list[str]], typer.Option(help="Zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447.")] = None,
          ident: Annotated[str, typer.Option("--id", help="Actor id (unique in the run).")] = "actor-0",
          index: Annotated[int, typer.Option(help="Actor index: decorrelates its episode plan from the others.")] = 0,
          episodes: Annotated[Optional[int], typer.Option(help="Stop after N episodes (default: actor.episodes).")] = None,
          forever: Annotated[bool, typer.Option(help="Drive until killed.")] = False) -> None:
    """Start one actor role, alone, connected to a zenoh endpoint."""
    from actors.service import run_actor

    cfg = _config(config, set_, workdir)
    eps = None if forever else (episodes or cfg.actor.episodes)
    run_actor(cfg, ident, index, list(connect or cfg.zenoh.connect), eps)


# -- rollout --------------------------------------------------------------------------------
@app.command()
@handle_errors
def rollout(scenario: Annotated[str, typer.Option("--scenario", "-s", help="Scenario family (see `corevla scenarios list`).")],
            seed: Annotated[int, typer.Option(help="Episode seed.")] = 0,
            policy: Annotated[str, typer.Option(help="idm, constant, random, a checkpoint directory, or registry:REF (e.g. registry:@champion; the local store, or the service with --connect).")] = "idm",
            connect: Annotated[Optional[list[str]], typer.Option(help="Registry service endpoint, for a registry:REF policy.")] = None,
            record: Annotated[Optional[Path], typer.Option(help="Write the episode as MCAP into this folder.")] = None,
            max_steps: Annotated[Optional[int], typer.Option(help="Cap on decision steps.")] = None,
            config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None, as_json: JsonOpt = False) -> None:
    """Drive one episode and print its outcome (with the failure report when flagged)."""
    from corevla.episode.rollout import run_episode
    from corevla.policy.builtin import REGISTRY_PREFIX, make_policy
    from corevla.scenarios.suite import ScenarioSuite

    cfg = _config(config, set_, workdir)
    fam = ScenarioSuite.default(cfg.scenarios.extra).get(scenario)
    if policy.startswith(REGISTRY_PREFIX):
        from orchestrator.registry_cli import open_registry

        with open_registry(cfg, list(connect or [])) as reg:
            pol = make_policy(policy, registry=reg)
    else:
        pol = make_policy(policy)
    res = run_episode(fam, seed, pol, cfg.detectors, record_dir=record, max_steps=max_steps)
    if as_json:
        sys.stdout.write(json.dumps(res.to_json()) + "\n")
        return
    verdict = "[green]success[/]" if res.success else f"[red]{res.failure_reason.value}[/]"
    out.print(f"{fam.name} seed {seed} with {policy}: {verdict} after {res.steps} steps "
              f"({res.metrics['route_progress_m']:.0f} m, driving score {res.metrics['driving_score']:.2f})")
    for d in res.detections:
        out.print(f"  {d.reason.value} at step {d.step} (t={d.time:.1f} s): severity {d.severity:.2f}, score {d.score:.2f}")
    out.print(f"  digest {res.digest[:16]}…" + (f"  MCAP {res.mcap_path}" if res.mcap_path else ""))


# -- replay ---------------------------------------------------------------------------------
@app.command()
@handle_errors
def replay(file: Annotated[Path, typer.Argument(help="An episode .mcap, or a JSON replay key / failure report / rollout output.")],
           config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None, as_json: JsonOpt = False) -> None:
    """Re-simulate an episode and check its trajectory digest, step by step."""
    from corevla.replay import verify
    from corevla.scenarios.suite import ScenarioSuite
    from orchestrator.replay_source import load_replay_source

    cfg = _config(config, set_, workdir)
    src = load_replay_source(file)
    result = verify(src.key, ScenarioSuite.default(cfg.scenarios.extra))
    doc = {"source": str(file), "family": src.key.family, "seed": src.key.seed, "complete": src.complete,
           "problem": src.problem, **result.to_dict()}
    if as_json:
        sys.stdout.write(json.dumps(doc) + "\n")
    else:
        if src.problem:
            err.print(f"[yellow]warning:[/] {src.problem}", highlight=False)
        for pkg, (a, b) in result.version_mismatch.items():
            err.print(f"[yellow]warning:[/] recorded with {pkg} {a}, replaying with {b}", highlight=False)
        if result.matched:
            out.print(f"[green]match[/]: {src.key.family} seed {src.key.seed}, {result.steps} steps, digest {result.digest[:16]}…")
        else:
            out.print(f"[red]mismatch[/]: first diverging step {result.first_divergence} of {result.steps}")
    if not result.matched:
        raise typer.Exit(1)


# -- scenarios / config ---------------------------------------------------------------------
@scenarios_app.command("list")
@handle_errors
def scenarios_list(config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None, as_json: JsonOpt = False) -> None:
    """List the scenario families: kind, description, seed-set sizes."""
    from corevla.scenarios.suite import ScenarioSuite

    cfg = _config(config, set_, workdir)
    fams = [f.describe() for f in ScenarioSuite.default(cfg.scenarios.extra)]
    if as_json:
        sys.stdout.write(json.dumps(fams) + "\n")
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
    sys.stdout.write(dump_config(_config(config, set_, workdir)))


def main() -> None:
    app()


if __name__ == "__main__":
    main()

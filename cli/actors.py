"""``corevla actor`` (the actor role), ``corevla rollout`` (one episode), ``corevla replay``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from cli.common import ConfigOpt, ConnectOpt, JsonOpt, SetOpt, WorkdirOpt, emit_json, err, handle_errors, load_cfg, out


@handle_errors
def actor(config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
          connect: Annotated[Optional[list[str]], typer.Option(help="Zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447.")] = None,
          ident: Annotated[str, typer.Option("--id", help="Actor id (unique in the run); 'auto': actor-<hostname>, for replicas started from one spec.")] = "actor-0",
          index: Annotated[Optional[int], typer.Option(help="Actor index: decorrelates its episode plan from the others (default: N of an id actor-N, else derived from the id).")] = None,
          episodes: Annotated[Optional[int], typer.Option(help="Stop after N episodes (default: actor.episodes).")] = None,
          forever: Annotated[bool, typer.Option(help="Drive until killed.")] = False) -> None:
    """Start one actor role, alone, connected to a zenoh endpoint."""
    from orchestrator.wiring import actor_identity, run_actor_role

    cfg = load_cfg(config, set_, workdir)
    ident, index = actor_identity(ident, index)
    run_actor_role(cfg, ident, index, list(connect or cfg.zenoh.connect), None if forever else (episodes or cfg.actor.episodes))


@handle_errors
def rollout(scenario: Annotated[str, typer.Option("--scenario", "-s", help="Scenario family (see `corevla scenarios list`).")],
            seed: Annotated[int, typer.Option(help="Episode seed.")] = 0,
            policy: Annotated[str, typer.Option(help="idm, constant, random, a checkpoint directory, or registry:REF (e.g. registry:@champion; the workdir's store, or the service with --connect).")] = "idm",
            connect: ConnectOpt = None,
            record: Annotated[Optional[Path], typer.Option(help="Write the episode as MCAP into this folder.")] = None,
            max_steps: Annotated[Optional[int], typer.Option(help="Cap on decision steps.")] = None,
            config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None, as_json: JsonOpt = False) -> None:
    """Drive one episode and print its outcome (with the failure report when flagged)."""
    from corevla.episode.rollout import run_episode
    from corevla.policy.builtin import REGISTRY_PREFIX, make_policy
    from orchestrator.wiring import open_registry, suite_of

    cfg = load_cfg(config, set_, workdir)
    fam = suite_of(cfg).get(scenario)
    if policy.startswith(REGISTRY_PREFIX):
        with open_registry(cfg, list(connect or []), create=False) as reg:
            pol = make_policy(policy, registry=reg)
    else:
        pol = make_policy(policy)
    res = run_episode(fam, seed, pol, cfg.detectors, record_dir=record, max_steps=max_steps)
    if as_json:
        emit_json(res.to_json())
        return
    verdict = "[green]success[/]" if res.success else f"[red]{res.failure_reason.value}[/]"
    out.print(f"{fam.name} seed {seed} with {policy}: {verdict} after {res.steps} steps "
              f"({res.metrics['route_progress_m']:.0f} m, driving score {res.metrics['driving_score']:.2f})")
    for d in res.detections:
        out.print(f"  {d.reason.value} at step {d.step} (t={d.time:.1f} s): severity {d.severity:.2f}, score {d.score:.2f}")
    out.print(f"  digest {res.digest[:16]}…" + (f"  MCAP {res.mcap_path}" if res.mcap_path else ""))


@handle_errors
def replay(file: Annotated[Path, typer.Argument(help="An episode .mcap, or a JSON replay key / failure report / rollout output.")],
           config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None, as_json: JsonOpt = False) -> None:
    """Re-simulate an episode and check its trajectory digest, step by step."""
    from corevla.replay import verify
    from corevla.replay_source import load_replay_source
    from orchestrator.wiring import suite_of

    cfg = load_cfg(config, set_, workdir)
    src = load_replay_source(file)
    result = verify(src.key, suite_of(cfg))
    doc = {"source": str(file), "family": src.key.family, "seed": src.key.seed, "complete": src.complete,
           "problem": src.problem, **result.to_dict()}
    if as_json:
        emit_json(doc)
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

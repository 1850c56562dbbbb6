"""``corevla chaos``: the loop as a deployment of processes, with faults injected, reconciled after."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cli.common import ConfigOpt, JsonOpt, SetOpt, emit_json, err, handle_errors, out


@handle_errors
def chaos(duration_s: Annotated[float, typer.Option("--duration", help="Seconds in which faults are injected.")],
          workdir: Annotated[Path, typer.Option("--workdir", help="Folder for the run (a fresh one: the stores, "
                                                                  "spools, logs, chaos.json and chaos.md).")],
          rounds: Annotated[int, typer.Option(help="Loop rounds the controller must finish.")] = 2,
          actors: Annotated[int, typer.Option(help="Actor processes (behind the actor site's router).")] = 2,
          workers: Annotated[int, typer.Option(help="Oracle worker processes.")] = 1,
          seed: Annotated[int, typer.Option(help="Seed of the fault schedule and of the targets.")] = 0,
          link_cut_s: Annotated[float, typer.Option("--link-cut", help="Seconds the actor site's link is cut.")] = 10.0,
          finish_s: Annotated[float, typer.Option("--finish-timeout", help="Seconds, at most, for the bootstrap, "
                                                                          "and again for the rounds after the faults.")] = 900.0,
          config: ConfigOpt = None, set_: SetOpt = None, as_json: JsonOpt = False) -> None:
    """Run the loop as separate processes (routers, queue, registry, learner, controller, actors,
    oracle workers), kill -9 each kind of role and cut the actor site's link during --duration,
    let the controller finish its rounds, then reconcile: failures flagged (the actors' spool
    ledgers) against the queue, takeovers consumed twice, registry verify. Exits 0 when nothing
    was lost, nothing consumed twice, the registry verifies and every round finished; 1 otherwise.
    A quick run: --config configs/test-profile.yaml --duration 120."""
    from orchestrator.chaos import Chaos, write_report

    if workdir.exists() and any(workdir.iterdir()):
        from corevla.errors import BadInputError

        raise BadInputError(f"--workdir {workdir}: not empty; chaos starts from a fresh folder")
    say = (lambda m: err.print(m, highlight=False)) if as_json else (lambda m: out.print(m, highlight=False))
    run = Chaos(workdir, duration_s=duration_s, rounds=rounds, actors=actors, workers=workers, seed=seed,
                link_cut_s=link_cut_s, config=config, sets=list(set_ or []), finish_s=finish_s, say=say)
    rep = run.run()
    js, md = write_report(rep, workdir)
    if as_json:
        emit_json(rep.to_json())
    else:
        out.print(rep.to_markdown(), highlight=False)
        out.print(f"wrote {js} and {md}", highlight=False)
    if not rep.ok:
        raise typer.Exit(1)

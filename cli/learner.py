"""``corevla pretrain``, ``corevla learn`` and ``corevla learner serve``: the Refine half.

The registry and the queue are the workdir's stores unless ``--connect`` names the zenoh
endpoint of running services: ``corevla learn --from-queue`` on a workdir reads the answered
takeovers from the queue's database itself (refused, with the owner's name, while a service
owns it).
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Annotated, Optional

import typer

from cli.common import (ConfigOpt, ConnectOpt, JsonOpt, SetOpt, WorkdirOpt, emit_json, err, handle_errors, load_cfg,
                        out, progress_bars, say_to)
from corevla.config import Method
from corevla.errors import BadInputError
from orchestrator.wiring import open_queue, open_registry, run_learner_role

DeviceOpt = Annotated[Optional[str], typer.Option("--device", help="cpu, cuda or cuda:N (default learner.device).")]

app = typer.Typer(help="The learner role: `corevla learner serve` consumes answered takeovers and runs rounds.",
                  no_args_is_help=True)


def _cfg(config, set_, workdir, device):
    return load_cfg(config, set_, workdir, *([f"learner.device={device}"] if device is not None else []))


def pretrain(episodes: Annotated[Optional[int], typer.Option(help="Demonstration episodes (default learner.demo_episodes).")] = None,
             device: DeviceOpt = None, connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
             workdir: WorkdirOpt = None, as_json: JsonOpt = False) -> None:
    """The pre-stage: clone the idm demonstrator on nominal traffic (with DAgger rounds), measure it on gate
    seeds and publish it (producer pretrain); it becomes champion when the registry has none."""
    from learner.pretrain import run_pretrain

    cfg = _cfg(config, set_, workdir, device)
    with open_registry(cfg, connect) as registry, progress_bars(as_json) as progress:
        res = run_pretrain(cfg, registry, episodes=episodes, say=say_to(as_json), progress=progress).to_json()
    if as_json:
        emit_json(res)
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


def learn(method: Annotated[Method, typer.Option(help="dpo (with anchor and KL), bc (HG-DAgger) or dpo-no-anchor (the ablation).")] = Method.DPO,
          base: Annotated[str, typer.Option(help="The reference version (frozen) the candidate starts from.")] = "@champion",
          from_queue: Annotated[bool, typer.Option("--from-queue", help="Learn from the answered takeovers waiting in the queue (marked consumed after publishing).")] = False,
          takeovers: Annotated[Optional[Path], typer.Option(help="Learn from answered takeovers: a JSONL file, a JSON list, `corevla queue show --json` output, or a round folder.")] = None,
          max_takeovers: Annotated[Optional[int], typer.Option(help="At most this many takeovers from the queue (highest priority first).")] = None,
          resume: Annotated[bool, typer.Option("--resume", help="Rerun the rounds of this workdir that did not finish (from their manifests).")] = False,
          device: DeviceOpt = None, connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
          workdir: WorkdirOpt = None, as_json: JsonOpt = False) -> None:
    """One refinement round: pairs from answered takeovers, DPO (or a baseline) against --base, publish the
    candidate with lineage (parent, takeovers, hyper-parameters, metrics)."""
    from learner.rounds import pending_rounds, read_takeovers, resume_round, round_source, run_round, takeovers_from_queue

    cfg = _cfg(config, set_, workdir, device)
    say = say_to(as_json)
    if sum([from_queue, takeovers is not None, resume]) != 1:
        raise BadInputError("give exactly one of --from-queue, --takeovers FILE or --resume")

    def epoch_line(row: dict) -> None:
        keys = ("loss", "rewards/accuracies", "rewards/margins", "nll", "kl")
        say(f"  epoch {row['epoch']}: " + ", ".join(f"{k} {row[k]:.4f}" for k in keys if k in row))

    results = []
    with open_registry(cfg, connect) as registry:
        if resume:
            todo = pending_rounds(cfg)
            if not todo:
                say("no unfinished rounds in this workdir")
            for d in todo:
                queue_ctx = open_queue(cfg, connect, create=False) if round_source(d) == "queue" else contextlib.nullcontext()
                with queue_ctx as queue:
                    results.append(resume_round(cfg, registry, d, queue=queue, say=say))
        elif from_queue:
            with open_queue(cfg, connect, create=False) as queue:
                answered = takeovers_from_queue(queue, max_takeovers)
                say(f"{len(answered)} answered takeovers in the queue")
                results.append(run_round(cfg, registry, answered, base=base, method=method, queue=queue, say=say,
                                         source="queue", on_epoch=None if as_json else epoch_line))
        else:
            results.append(run_round(cfg, registry, read_takeovers(takeovers), base=base, method=method, say=say,
                                     source=str(takeovers), on_epoch=None if as_json else epoch_line))
    if as_json:
        docs = [r.to_json(history=False) for r in results]
        emit_json({"resumed": docs} if resume else docs[0])
        return
    for r in results:
        m = r.metrics
        out.print(f"published [cyan]{r.version}[/] (parent {r.parent}, round {r.round}, {r.method.value}): pairs "
                  f"{m.get('data/state_pairs')}, chosen greedy {m.get('pairs/chosen_greedy', float('nan')):.0%}, "
                  f"retention agreement {m.get('retention/agreement', float('nan')):.0%}, KL "
                  f"{m.get('retention/kl', float('nan')):.4f}; {len(r.consumed)} takeovers consumed", highlight=False)


@app.command("serve")
@handle_errors
def serve(connect: ConnectOpt = None,
          method: Annotated[Optional[Method], typer.Option(help="Round method (default learner.method).")] = None,
          once: Annotated[bool, typer.Option("--once", help="Run one round when enough takeovers wait, then exit.")] = False,
          on_request: Annotated[bool, typer.Option("--on-request", help="Run rounds only when asked (as the loop's controller does), never on the takeover count.")] = False,
          device: DeviceOpt = None, config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None) -> None:
    """The learner worker: over zenoh, consume answered takeovers, run a round when asked or when
    learner.trigger_takeovers wait, publish the candidate to the registry service."""
    cfg = _cfg(config, set_, workdir, device)
    if not (connect or cfg.zenoh.connect):
        raise BadInputError("the learner worker talks to the queue and registry services: give --connect ENDPOINT")
    run_learner_role(cfg, list(connect or cfg.zenoh.connect), method=method, once=once, auto=not on_request,
                     say=lambda m: err.print(m, highlight=False))

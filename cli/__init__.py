"""The ``corevla`` command line: one thin package that mounts each role's commands.

========================  =========================================================
module                    commands
========================  =========================================================
:mod:`cli.run`            ``run`` (the embedded default), ``scenarios``, ``config``
:mod:`cli.actors`         ``actor``, ``rollout``, ``replay``
:mod:`cli.queue`          ``queue …``, ``takeover``
:mod:`cli.bank`           ``bank …``
:mod:`cli.registry`       ``registry …``
:mod:`cli.db`             ``db migrate``, ``db status`` (the PostgreSQL schemas)
:mod:`cli.learner`        ``pretrain``, ``learn``, ``learner serve``
:mod:`cli.gate`           ``bench`` (the closed-loop benchmark), ``gate`` (the regression gate)
:mod:`cli.view`           ``view`` (an episode, a takeover or a round in Rerun)
:mod:`cli.health`         ``health`` (is a role up: its liveliness token)
:mod:`cli.router`         ``router`` (a zenoh router for runs on several machines)
========================  =========================================================

Every command takes ``--config FILE``, ``--set KEY.PATH=VALUE`` (repeatable) and
``--workdir DIR``; commands whose output is data take ``--json`` (one compact JSON line).
A command parses its options, builds what it needs with :mod:`orchestrator.wiring`, calls
the role and prints; errors are one clear message (no traceback) with the exit code of
:class:`corevla.errors.ExitCode`.
"""

from __future__ import annotations

import logging
from importlib.metadata import PackageNotFoundError, version
from typing import Annotated

import typer

from cli import actors, bank, chaos, db, gate, health, learner, queue, registry, router, run, view
from cli.common import handle_errors, out

app = typer.Typer(no_args_is_help=True, pretty_exceptions_enable=False,
                  help="corevla: Collect-and-Refine continual learning for driving policies.")


def _version() -> str:
    try:
        return version("corevla")
    except PackageNotFoundError:  # pragma: no cover - running from a checkout without an install
        return "unknown"


def _show_version(value: bool) -> None:
    if value:
        out.print(f"corevla {_version()}", highlight=False)
        raise typer.Exit()


@app.callback()
def _root(verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log at INFO level.")] = False,
          version_: Annotated[bool, typer.Option("--version", callback=_show_version, is_eager=True,
                                                 help="Print the version and exit.")] = False) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


app.command("run")(run.run)
app.add_typer(run.scenarios_app, name="scenarios")
app.add_typer(run.config_app, name="config")
app.command("actor")(actors.actor)
app.command("rollout")(actors.rollout)
app.command("replay")(actors.replay)
app.add_typer(queue.app, name="queue")
app.add_typer(bank.app, name="bank")
app.command("takeover")(handle_errors(queue.takeover))
app.add_typer(registry.app, name="registry")
app.add_typer(db.app, name="db")
app.command("pretrain")(handle_errors(learner.pretrain))
app.command("learn")(handle_errors(learner.learn))
app.add_typer(learner.app, name="learner")
app.command("bench")(gate.bench)
app.command("gate")(gate.gate)
app.command("view")(view.view)
app.command("health")(health.health)
app.command("router")(router.router)
app.command("chaos")(chaos.chaos)


def main() -> None:
    app()

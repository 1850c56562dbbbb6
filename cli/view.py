"""``corevla view``: an episode, a takeover or a round in the Rerun viewer (or an ``.rrd`` file)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from cli.common import ConfigOpt, ConnectOpt, SetOpt, WorkdirOpt, handle_errors, load_cfg, out
from corevla.errors import BadInputError


@handle_errors
def view(file: Annotated[Optional[Path], typer.Argument(
             metavar="[FILE]", help="An episode recording (.mcap), a takeover file (`corevla queue show ID --json` "
                                    "of an answered item, .json), or a round's folder or round.json.")] = None,
         takeover: Annotated[Optional[str], typer.Option("--takeover", metavar="ID",
                                                         help="A takeover from the queue (the item id).")] = None,
         round_: Annotated[Optional[int], typer.Option("--round", metavar="N",
                                                       help="Round N of the workdir's loop.")] = None,
         save: Annotated[Optional[Path], typer.Option("--save", metavar="OUT.rrd",
                                                      help="Write a Rerun recording file instead of showing it.")] = None,
         serve: Annotated[bool, typer.Option("--serve", help="Serve Rerun's web viewer for a browser (until Ctrl-C) "
                                                              "instead of spawning the native viewer.")] = False,
         web_port: Annotated[int, typer.Option(help="The web viewer's port (with --serve).")] = 9090,
         grpc_port: Annotated[int, typer.Option(help="The recording's gRPC port (with --serve).")] = 9876,
         connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None,
         workdir: WorkdirOpt = None) -> None:
    """Look at an episode, a takeover (both futures from the takeover step) or a round.

    Without --save a native viewer is spawned (the `rerun` binary of rerun-sdk); --serve serves
    the web viewer instead; --save writes an .rrd that `rerun FILE.rrd` opens later.
    """
    from corevla.viz.episode import deliver, view_episode

    chosen = [x for x in (file, takeover, round_) if x is not None]
    if len(chosen) != 1:
        raise BadInputError("give exactly one of FILE, --takeover ID or --round N "
                            f"(got {len(chosen)}: {', '.join(map(str, chosen)) or 'none'})")
    if save is not None and save.suffix != ".rrd":
        raise BadInputError(f"--save {save}: expected a file name ending in .rrd")
    cfg = load_cfg(config, set_, workdir)
    say = lambda msg: out.print(msg, highlight=False)  # noqa: E731
    if round_ is not None or (file is not None and (file.is_dir() or file.name == "round.json")):
        from corevla.viz.rounds import view_round

        if round_ is None:
            folder = file if file.is_dir() else file.parent
            try:
                number = int(folder.name.rsplit("-", 1)[-1])
            except ValueError:
                raise BadInputError(f"{file}: expected a round's folder (round-N) or its round.json") from None
            loop_dir = folder.parent
        else:
            number, loop_dir = round_, Path(cfg.run.workdir) / "loop"
        rec, bp, _ = view_round(loop_dir, number)
    elif takeover is not None or (file is not None and file.suffix == ".json"):
        from corevla.viz.takeover import load_takeover_file, view_takeover

        if takeover is not None:
            from orchestrator.wiring import open_queue

            with open_queue(cfg, connect, create=False) as queue:
                item = queue.show(takeover)
            if item.record is None or item.report is None:
                raise BadInputError(f"takeover {takeover}: the item is {item.state.value}, without a takeover record "
                                    "(only answered or consumed items have one)")
            report, record = item.report, item.record
        else:
            report, record = load_takeover_file(file)
        from orchestrator.wiring import suite_of

        say(f"re-simulating takeover {report.episode_id}: the policy's path and the takeover's from step "
            f"{record.start_step}")
        rec, bp, _ = view_takeover(report, record, suite_of(cfg), cfg.detectors)
    else:
        if not file.exists():
            raise BadInputError(f"{file}: no such file (expected an episode recording, .mcap)")
        rec, bp, _ = view_episode(file)
    deliver(rec, bp, save=save, serve=serve, web_port=web_port, grpc_port=grpc_port, say=say)

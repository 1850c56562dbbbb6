"""A running loop streamed to a Rerun viewer (``corevla run --rerun``).

Every role that streams opens its own :class:`rerun.RecordingStream` with the same recording
id (``rerun.recording``, default ``corevla-live-<run.name>``) and connects to ``rerun.url``, so
the viewer shows one recording: the first ``rerun.actors`` actors' episodes step by step
(``actors/<id>/...``) and the launcher's view of the loop (``loop/...``). The timeline is
``wall_time``. Streaming never stops a role: a viewer that goes away costs nothing but the
dropped messages.

- ``actors/<id>/world/{lanes,vehicles}``: the scene (the ego among the vehicles, green), ``actors/<id>/speed``, and the
  detections and outcome in ``actors/<id>/log``;
- ``loop/queue/<state>``: queue depth by state; ``loop/failures_per_min`` and
  ``loop/answers_per_min``; ``loop/champion_version``; ``loop/round_success/<family>``: the
  candidate's success on the gate seeds per round (a ``round`` timeline too); ``loop/log``.
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections import deque
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from corevla.viz.episode import APP_ID, KIND_COLORS, log_lanes

log = logging.getLogger(__name__)

__all__ = ["LiveActor", "LiveLoop", "live_blueprint", "open_stream", "recording_id", "start_viewer"]

WALL = "wall_time"


def recording_id(cfg) -> str:
    return cfg.rerun.recording or f"corevla-live-{cfg.run.name}"


def open_stream(cfg) -> rr.RecordingStream | None:
    """This process's stream into the run's live recording; None when streaming is off."""
    if not cfg.rerun.url:
        return None
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id(cfg))
    rec.connect_grpc(cfg.rerun.url)
    return rec


def start_viewer(serve: bool, grpc_port: int = 9876, web_port: int = 9090) -> tuple[str, str]:
    """Start the viewer the roles stream to: a native viewer (spawned; it listens on
    ``grpc_port``) or, with ``serve``, Rerun's gRPC server with its web viewer (the ``rerun``
    binary, stopped when this process exits); returns the gRPC URL the roles connect to and
    what to tell the user."""
    url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    if serve:
        import atexit
        import subprocess
        import sys

        binary = Path(sys.executable).with_name("rerun")
        proc = subprocess.Popen([str(binary) if binary.is_file() else "rerun", "--serve-web", "--port", str(grpc_port),
                                 "--web-viewer-port", str(web_port)], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        atexit.register(proc.terminate)
        return url, f"live view: open http://localhost:{web_port}/?url={url}"
    rr.spawn(port=grpc_port, connect=False)
    return url, f"live view: a Rerun viewer listens on {url}"


def live_blueprint(actors: list[str]) -> rrb.Blueprint:
    scenes = [rrb.Spatial2DView(origin=f"actors/{a}/world", name=f"{a}") for a in actors]
    return rrb.Blueprint(rrb.Vertical(
        rrb.Horizontal(*scenes) if scenes else rrb.TextLogView(origin="loop/log", name="loop"),
        rrb.Horizontal(rrb.TimeSeriesView(origin="loop/queue", name="queue depth by state"),
                       rrb.TimeSeriesView(origin="loop", contents=["loop/failures_per_min", "loop/answers_per_min"],
                                          name="failures and answers per minute"),
                       rrb.TimeSeriesView(origin="loop/round_success", name="candidate success per family (round)"),
                       rrb.TextLogView(origin="loop/log", name="loop")),
        row_shares=[2, 2]), collapse_panels=True)


class LiveActor:
    """One actor's episodes, every step, under ``actors/<id>/``."""

    def __init__(self, rec: rr.RecordingStream, ident: str) -> None:
        self.rec, self.root = rec, f"actors/{ident}"

    def begin(self, env, family: str, seed: int, version: str) -> None:
        from corevla.scenarios.geometry import lane_lines

        self.rec.set_time(WALL, timestamp=time.time())
        self.rec.log(f"{self.root}/world", rr.Clear(recursive=True))
        log_lanes(self.rec, lane_lines(env.road), root=f"{self.root}/world")
        self.rec.log(f"{self.root}/log", rr.TextLog(f"{family} seed {seed} with {version}", level=rr.TextLogLevel.INFO))

    def step(self, env) -> None:
        from corevla.episode.rollout import scene

        ego, objs = scene(env)
        v = objs.values
        self.rec.set_time(WALL, timestamp=time.time())
        colors = [KIND_COLORS.get(k, KIND_COLORS["vehicle"]) for k in objs.kinds]
        self.rec.log(f"{self.root}/world/vehicles", rr.Boxes2D(centers=v[:, :2], half_sizes=v[:, 4:6] / 2,
                                                               colors=colors, labels=list(objs.ids), radii=0.1))
        self.rec.log(f"{self.root}/speed", rr.Scalars(float(ego["speed"])))

    def detection(self, reason: str, step: int) -> None:
        self.rec.log(f"{self.root}/log", rr.TextLog(f"{reason} at step {step}", level=rr.TextLogLevel.WARN))

    def end(self, success: bool, reason: str | None) -> None:
        self.rec.set_time(WALL, timestamp=time.time())
        self.rec.log(f"{self.root}/log", rr.TextLog("success" if success else f"failure ({reason})",
                                                    level=rr.TextLogLevel.INFO if success else rr.TextLogLevel.ERROR))


class LiveLoop:
    """The launcher's view of the loop, logged on every tick."""

    def __init__(self, rec: rr.RecordingStream, loop_dir: Path, window_s: float = 60.0) -> None:
        self.rec, self.loop_dir, self.window_s = rec, Path(loop_dir), window_s
        self._failures: deque = deque()  # (time, total failures so far)
        self._champion: str | None = None
        self._rounds_logged: set[int] = set()

    def tick(self, status, answers_per_minute: dict[str, float] | None = None) -> None:
        now = time.time()
        self.rec.set_time(WALL, timestamp=now)
        for state, n in (status.queue or {}).items():
            self.rec.log(f"loop/queue/{state}", rr.Scalars(float(n)))
        failures = sum(a.get("failures", 0) for a in status.actors.values())
        self._failures.append((now, failures))
        while self._failures and now - self._failures[0][0] > self.window_s:
            self._failures.popleft()
        t0, f0 = self._failures[0]
        if now - t0 >= 5.0:
            self.rec.log("loop/failures_per_min", rr.Scalars((failures - f0) / (now - t0) * 60.0))
        if answers_per_minute is not None:
            self.rec.log("loop/answers_per_min", rr.Scalars(float(sum(answers_per_minute.values()))))
        ctl = status.controller or {}
        champ = ctl.get("champion")
        if champ and champ != self._champion:
            self._champion = champ
            self.rec.log("loop/log", rr.TextLog(f"champion {champ}", level=rr.TextLogLevel.INFO))
            m = re.search(r"v(\d+)$", champ)
            if m:
                self.rec.log("loop/champion_version", rr.Scalars(float(m.group(1))))
        for number, candidate, verdict in ctl.get("verdicts", []):
            if number in self._rounds_logged:
                continue
            self._rounds_logged.add(number)
            self.rec.log("loop/log", rr.TextLog(f"round {number}: {candidate} {verdict}", level=rr.TextLogLevel.WARN
                                                if verdict != "promote" else rr.TextLogLevel.INFO))
            gate = self.loop_dir / f"round-{number}" / "gate.json"
            try:
                cells = json.loads(gate.read_text()).get("cells", [])
            except (OSError, ValueError):
                continue
            self.rec.set_time("round", sequence=int(number))
            for c in cells:
                if c.get("metric") == "success" and c.get("n") and np.isfinite(c.get("candidate", np.nan)):
                    self.rec.log(f"loop/round_success/{c['family']}", rr.Scalars(float(c["candidate"])))
            self.rec.reset_time()
            self.rec.set_time(WALL, timestamp=now)

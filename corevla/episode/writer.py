"""Episode recording off the actor's loop: a long-lived writer process per actor.

Building the ``/vehicles`` scene entities and encoding the messages is most of what MCAP
recording costs per step, and none of it has to happen between two simulator steps. The actor
sends each step to its writer as a :class:`~corevla.episode.recording.CompactScene` (arrays,
cheap to pickle) over a pipe; the writer process runs the ordinary
:class:`~corevla.episode.recording.EpisodeRecorder`, so the files are byte-for-byte what the
in-process recorder writes. ``finish`` waits until the writer has closed and fsynced the file.

Durability is unchanged: the writer flushes and fsyncs on every failure and at the end of an
episode; if the actor is killed, the writer reads the end of the pipe, closes the open file
(index and footer) and exits, so at most the episode in flight is incomplete.

Example:
    >>> writer = RecordingWriter()
    >>> rec = writer.open(Path("ep.mcap"), header)      # same methods as EpisodeRecorder
    >>> rec.log_scene(0, 0.0, ego, scene, "IDLE", 1, probs, "v1"); rec.finish(summary)
    >>> writer.close()
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing as mp
import time
from pathlib import Path
from typing import Any

from corevla.episode.recording import CompactScene, EpisodeRecorder, RecordingError

log = logging.getLogger(__name__)


def _serve(conn) -> None:
    """The writer process: apply (op, recording id, args) messages until told to stop or the pipe ends."""
    open_: dict[int, EpisodeRecorder] = {}
    errors: dict[int, str] = {}
    while True:
        try:
            op, rid, args = conn.recv()
        except (EOFError, OSError):  # the actor is gone: close what is open, whole chunks survive
            for rec in open_.values():
                rec.abort()
            return
        if op == "stop":
            for rec in open_.values():
                rec.abort()
            conn.send(("ok", rid, None))
            return
        if op == "stats":
            conn.send(("ok", rid, {"cpu_s": time.process_time(), "open": len(open_)}))
            continue
        try:
            if rid in errors:
                pass  # that recording already failed: drop its messages until finish/abort reports it
            elif op == "open":
                path, key, lanes = args
                open_[rid] = EpisodeRecorder(path, key, lanes=lanes)
            elif op == "scene":
                open_[rid].log_scene(*args)
            elif op == "failure":
                open_[rid].log_failure(*args)
            elif op == "finish":
                open_.pop(rid).finish(*args)
            elif op == "abort":
                open_.pop(rid).abort()
        except Exception as exc:  # a bad message fails its recording, never the writer
            errors[rid] = f"{type(exc).__name__}: {exc}"
            rec = open_.pop(rid, None)
            if rec is not None:
                rec.abort()
        if op in ("finish", "abort"):
            err = errors.pop(rid, None)
            conn.send(("error", rid, err) if err else ("ok", rid, None))


class WriterRecorder:
    """The actor's handle on one recording in a :class:`RecordingWriter` (EpisodeRecorder's methods)."""

    def __init__(self, writer: RecordingWriter, rid: int, path: Path) -> None:
        self._writer, self._rid, self.path = writer, rid, path
        self._closed = False

    def log_scene(self, step: int, time: float, ego: dict, scene: CompactScene, action: str | None,
                  action_index: int | None, probs: list[float] | None, policy_version: str,
                  attention: list[list] | None = None) -> None:
        self._writer._send("scene", self._rid, (step, time, ego, scene, action, action_index, probs, policy_version,
                                                attention))

    def log_failure(self, step: int, time: float, reason: str, severity: float, score: float,
                    detail: dict | None = None) -> None:
        self._writer._send("failure", self._rid, (step, time, reason, severity, score, detail))

    def finish(self, summary: dict) -> None:
        """Write the summary and close; returns once the file is fsynced (raises what the writer hit)."""
        if not self._closed:
            self._closed = True
            self._writer._call("finish", self._rid, (summary,), self.path)

    def abort(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._writer._call("abort", self._rid, (), self.path)
            except RecordingError as exc:
                log.warning("%s", exc)


class RecordingWriter:
    """A writer process for one actor's recordings (started lazily, on the first :meth:`open`)."""

    def __init__(self, timeout: float = 60.0) -> None:
        self.timeout = timeout
        self._proc = None
        self._conn = None
        self._ids = itertools.count(1)

    def _start(self) -> None:
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child,), name="corevla-recording-writer", daemon=True)
        self._proc.start()
        child.close()
        self._conn = parent

    def _send(self, op: str, rid: int, args: tuple) -> None:
        try:
            self._conn.send((op, rid, args))
        except (BrokenPipeError, OSError, AttributeError) as exc:
            raise RecordingError(f"the recording writer process is gone ({exc})") from None

    def _call(self, op: str, rid: int, args: tuple, path: Path | None = None) -> Any:
        self._send(op, rid, args)
        if not self._conn.poll(self.timeout):
            raise RecordingError(f"the recording writer did not answer {op} within {self.timeout:g} s")
        try:
            status, got, detail = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise RecordingError(f"the recording writer process is gone ({exc})") from None
        if status == "error":
            raise RecordingError(f"recording {path}: {detail}")
        return detail

    def open(self, path: Path, replay_key: dict, lanes: list[dict] | None = None) -> WriterRecorder:
        """Start recording an episode to ``path`` (created/overwritten by the writer)."""
        if self._proc is None or not self._proc.is_alive():
            if self._proc is not None:
                log.warning("the recording writer exited (code %s); starting a new one", self._proc.exitcode)
            self._start()
        rid = next(self._ids)
        self._send("open", rid, (Path(path), replay_key, lanes))
        return WriterRecorder(self, rid, Path(path))

    def cpu_seconds(self) -> float:
        """CPU time the writer process has used so far [s]."""
        if self._proc is None:
            return 0.0
        return float(self._call("stats", 0, ())["cpu_s"])

    def close(self) -> None:
        if self._proc is None:
            return
        try:
            self._call("stop", 0, ())
        except RecordingError:
            pass
        self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.kill()
        self._conn.close()
        self._proc = None

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

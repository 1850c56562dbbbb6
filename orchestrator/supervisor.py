"""Role processes and their supervision, for the launcher (:mod:`orchestrator.launch`).

Each role runs in a spawned process whose target is one function of :mod:`orchestrator.wiring`
(:func:`role_main`): the same function ``corevla <role>`` runs on another machine. A role
process dies with the launcher (the kernel kills it when its parent goes), ignores the
terminal's Ctrl-C (the launcher stops it), and writes its output to its own log.
:class:`RoleProcesses` starts them, restarts those that exit (after a backoff), and kills and
restarts those whose progress heartbeat stops.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from corevla.config import CorevlaConfig
from corevla.errors import CorevlaError
from orchestrator import wiring

log = logging.getLogger(__name__)

Say = Callable[[str], None]


def _die_with_parent() -> None:
    """Ask the kernel to kill this process when its parent dies (Linux; elsewhere a watchdog thread):
    a launcher killed with SIGKILL leaves no role behind holding a store's lock. (Linux signals
    when the parent *thread* ends: the launcher starts every role from its main thread.)"""
    import signal
    import threading

    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, signal.SIGKILL, 0, 0, 0) == 0:  # PR_SET_PDEATHSIG
            return
    except (OSError, AttributeError):
        pass
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def role_main(target: str, cfg_doc: dict, log_path: str, kwargs: dict, nice: int = 0) -> None:
    """A role process: its output to its log file, then the role's function of :mod:`orchestrator.wiring`."""
    import signal

    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C in the terminal is the launcher's: it stops the roles
    if nice:
        os.nice(nice)
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    sys.stdout = open(1, "w", buffering=1, closefd=False)
    sys.stderr = open(2, "w", buffering=1, closefd=False)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = CorevlaConfig.model_validate(cfg_doc)
    try:
        getattr(wiring, target)(cfg, **kwargs)
    except CorevlaError as exc:
        print(f"error: {exc}", flush=True)
        sys.exit(int(exc.exit_code))


@dataclass
class Role:
    name: str
    target: str
    kwargs: dict
    heartbeat: tuple[str, str] | None  # (role, id) of its progress heartbeat
    nice: int = 0
    process: mp.Process | None = None
    started_at: float = 0.0
    restarts: int = 0
    next_start: float = 0.0  # when a crashed role may start again (backoff)
    backoff_s: float = 1.0


class RoleProcesses:
    """The role processes of one run, with their logs, and their supervision: a role that exits
    is started again after a backoff (1 s, doubling to ``loop.restart_max_s``); one that is alive
    but whose progress heartbeat is ``loop.hang_s`` late is killed, then started again."""

    def __init__(self, cfg: CorevlaConfig, logs: Path, say: Say | None = None) -> None:
        self.cfg = cfg
        self.cfg_doc = cfg.model_dump(mode="json")
        self.logs = logs
        self.roles: dict[str, Role] = {}
        self.ctx = mp.get_context("spawn")
        self.beats: dict[tuple[str, str], float] = {}
        self.say = say or log.info
        self.stopping = False
        self.events: list[str] = []  # restarts, as they happened

    @property
    def procs(self) -> dict[str, mp.Process]:
        return {name: r.process for name, r in self.roles.items()}

    def start(self, name: str, target: str, *, heartbeat: tuple[str, str] | None = None, nice: int = 0,
              **kwargs) -> mp.Process:
        role = self.roles.get(name) or Role(name, target, kwargs, heartbeat, nice)
        self.roles[name] = role
        role.process = self.ctx.Process(target=role_main, name=f"corevla-{name}",
                                        args=(target, self.cfg_doc, str(self.logs / f"{name}.log"), kwargs, nice))
        role.process.start()
        role.started_at = time.monotonic()
        return role.process

    def beat(self, role: str, ident: str) -> None:
        self.beats[(role, ident)] = time.monotonic()

    def supervise(self) -> None:
        """Restart what crashed (after its backoff) and what hangs."""
        if self.stopping:
            return
        now = time.monotonic()
        for r in self.roles.values():
            p = r.process
            if p is None:
                continue
            if p.exitcode is not None:
                if r.next_start == 0.0:
                    r.next_start = now + r.backoff_s
                    self._event(f"{r.name} exited (code {p.exitcode}): {self.tail(r.name, 2)}; restarting in "
                                f"{r.backoff_s:.0f} s")
                elif now >= r.next_start:
                    r.restarts += 1
                    r.backoff_s = min(r.backoff_s * 2, self.cfg.loop.restart_max_s)
                    r.next_start = 0.0
                    self.start(r.name, r.target, heartbeat=r.heartbeat, nice=r.nice, **r.kwargs)
                continue
            if r.heartbeat is not None:
                last = max(self.beats.get(r.heartbeat, 0.0), r.started_at)
                if now - last > self.cfg.loop.hang_s:
                    self._event(f"{r.name} is alive but its progress heartbeat is {now - last:.0f} s late: killing it")
                    p.kill()
                    p.join(timeout=5)
            if now - r.started_at > 2 * self.cfg.loop.restart_max_s:  # it ran a while: forgive earlier crashes
                r.backoff_s = 1.0

    def _event(self, line: str) -> None:
        self.events.append(line)
        self.say(line)

    def tail(self, name: str, n: int = 5) -> str:
        try:
            lines = (self.logs / f"{name}.log").read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(lines[-n:])

    def stop(self, names: list[str] | None = None) -> None:
        self.stopping = True
        names = list(self.roles) if names is None else names
        for name in names:
            p = self.roles[name].process
            if p is not None and p.is_alive():
                p.terminate()
        for name in names:
            p = self.roles[name].process
            if p is None:
                continue
            p.join(timeout=15)
            if p.is_alive():
                p.kill()
                p.join(timeout=5)

    def summary(self) -> dict[str, dict]:
        return {name: {"alive": bool(r.process and r.process.is_alive()), "restarts": r.restarts,
                       "pid": r.process.pid if r.process else None} for name, r in self.roles.items()}

"""The embedded launcher: every role on one machine, wired over a loopback zenoh router.

One code path, two wirings: here the launcher opens a router-mode session on loopback and
starts each role as a child process pointed at it (``corevla actor --connect ...``); on many
machines the same role commands are started by ``deploy/`` against a standalone router.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import subprocess
import sys
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from corevla.config import CorevlaConfig, dump_config
from corevla.errors import CorevlaError
from corevla.schemas import EpisodeSummary, FailureReport, WireError, decode
from corevla.transport import Keys, concrete_endpoints, open_session

log = logging.getLogger(__name__)


@dataclass
class RunReport:
    """What an embedded run collected over zenoh."""

    run_dir: Path
    endpoint: str
    episodes: list[EpisodeSummary] = field(default_factory=list)
    failures: list[FailureReport] = field(default_factory=list)
    rejected: int = 0  # malformed messages seen (logged, not fatal)
    actor_errors: dict[str, str] = field(default_factory=dict)
    queue_stats: dict | None = None  # the takeover queue's stats at the end (None: no queue in this run)

    def by_family(self) -> dict[str, dict]:
        table: dict[str, dict] = defaultdict(lambda: {"episodes": 0, "success": 0, "reasons": Counter()})
        for ep in self.episodes:
            row = table[ep.family]
            row["episodes"] += 1
            row["success"] += int(ep.success)
            if ep.failure_reason is not None:
                row["reasons"][ep.failure_reason.value] += 1
        return dict(table)

    def to_json(self) -> dict:
        return {"run_dir": str(self.run_dir), "endpoint": self.endpoint, "episodes": len(self.episodes),
                "successes": sum(e.success for e in self.episodes), "flagged": len(self.failures),
                "rejected_messages": self.rejected, "actor_errors": self.actor_errors,
                "queue": self.queue_stats,
                "by_family": {k: {**v, "reasons": dict(v["reasons"])} for k, v in self.by_family().items()}}


def actor_command(config_path: Path, endpoint: str, actor_id: str, index: int, episodes: int) -> list[str]:
    """The command line that starts one actor role (the same one ``deploy/`` uses)."""
    return [sys.executable, "-m", "orchestrator.cli", "actor", "--config", str(config_path), "--connect", endpoint,
            "--id", actor_id, "--index", str(index), "--episodes", str(episodes)]


def role_command(config_path: Path, endpoint: str, *role: str) -> list[str]:
    """The command line of a service or worker role (``corevla queue serve``, ``corevla takeover``)."""
    return [sys.executable, "-m", "orchestrator.cli", *role, "--config", str(config_path), "--connect", endpoint]


def run_embedded(cfg: CorevlaConfig, progress=None, say=None) -> RunReport:
    """Start the router, the takeover queue, its oracle workers and ``cfg.actor.count`` actors;
    collect until the actors finish and the workers have answered what they flagged (at most
    ``takeover.wait_s``).

    Args:
        progress: called with ``(report, total_episodes)`` after every message, for display.
        say: called with a line of text about the run's phases.
    """
    say = say or (lambda msg: log.info(msg))
    workdir = Path(cfg.run.workdir).resolve()
    run_dir = workdir / "runs" / time.strftime("%Y%m%d-%H%M%S")
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg = cfg.with_workdir(workdir)
    config_path = run_dir / "config.yaml"
    config_path.write_text(dump_config(cfg))
    keys = Keys(cfg.zenoh.prefix, cfg.run.name)
    if cfg.zenoh.connect:
        session = open_session("client", connect=cfg.zenoh.connect, scouting=cfg.zenoh.scouting)
        endpoint = cfg.zenoh.connect[0]
    else:
        listen = concrete_endpoints(cfg.zenoh.listen)
        session = open_session("router", listen=listen, scouting=cfg.zenoh.scouting)
        endpoint = listen[0]
    report = RunReport(run_dir=run_dir, endpoint=endpoint)
    inbox: queue.Queue = queue.Queue()
    # Never block inside a zenoh callback: hand the bytes to the main thread.
    subs = [session.declare_subscriber(keys.episode(), lambda s: inbox.put(("episode", s.payload.to_bytes()))),
            session.declare_subscriber(keys.failure(), lambda s: inbox.put(("failure", s.payload.to_bytes())))]
    time.sleep(0.3)
    total = cfg.actor.count * cfg.actor.episodes
    procs: dict[str, subprocess.Popen] = {}
    logs = run_dir / "logs"
    logs.mkdir(exist_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    roles: dict[str, subprocess.Popen] = {}
    client = None
    try:
        if cfg.queue.submit:
            from corevla.queue_client import QueueClient

            with open(logs / "queue.log", "wb") as out:
                roles["queue"] = subprocess.Popen(role_command(config_path, endpoint, "queue", "serve"), stdout=out,
                                                  stderr=subprocess.STDOUT, env=env)
            for i in range(cfg.takeover.workers):
                with open(logs / f"oracle-{i}.log", "wb") as out:
                    roles[f"oracle-{i}"] = subprocess.Popen(
                        role_command(config_path, endpoint, "takeover", "--worker", "oracle", "--id", f"oracle-{i}"),
                        stdout=out, stderr=subprocess.STDOUT, env=env)
            client = QueueClient(session, keys, timeout=cfg.queue.timeout)
            try:
                client.wait_ready(timeout=60.0)
            except CorevlaError as exc:
                tail = (logs / "queue.log").read_text(errors="replace").strip().splitlines()[-5:]
                raise CorevlaError(f"the takeover queue did not start: {exc} | " + " | ".join(tail)) from exc
            say(f"takeover queue up ({cfg.queue.db_path(workdir)}), {cfg.takeover.workers} oracle worker(s)")
        if cfg.actor.policy.startswith("registry:"):  # the actors load (and follow) a registry version
            _start_registry(roles, config_path, endpoint, logs, env, session, keys, cfg, say)
        for i in range(cfg.actor.count):
            actor_id = f"actor-{i}"
            with open(logs / f"{actor_id}.log", "wb") as out:
                procs[actor_id] = subprocess.Popen(actor_command(config_path, endpoint, actor_id, i, cfg.actor.episodes),
                                                   stdout=out, stderr=subprocess.STDOUT, env=env)
        while True:
            _drain(inbox, report, run_dir, progress, total, timeout=0.2)
            if all(p.poll() is not None for p in procs.values()):
                break
        _drain(inbox, report, run_dir, progress, total, timeout=1.0, until_empty=True)
        for actor_id, p in procs.items():
            if p.returncode != 0:
                tail = (logs / f"{actor_id}.log").read_text(errors="replace").strip().splitlines()[-5:]
                report.actor_errors[actor_id] = f"exit code {p.returncode}: " + " | ".join(tail)
        if client is not None:
            report.queue_stats = _await_takeovers(client, cfg, say)
    finally:
        for p in [*procs.values(), *reversed(list(roles.values()))]:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
        for s in subs:
            s.undeclare()
        session.close()
    (run_dir / "summary.json").write_text(json.dumps(report.to_json(), indent=2))
    return report


def _start_registry(roles, config_path, endpoint, logs, env, session, keys, cfg, say) -> None:
    """Start the registry service role on the workdir's store and wait until it resolves the actors' version."""
    from corevla.registry_client import RemoteRegistry
    from corevla.rpc import ServiceUnavailable

    with open(logs / "registry.log", "wb") as out:
        roles["registry"] = subprocess.Popen(role_command(config_path, endpoint, "registry", "serve"), stdout=out,
                                             stderr=subprocess.STDOUT, env=env)
    ref = cfg.actor.policy.split(":", 1)[1]
    reg = RemoteRegistry(session, keys, timeout=2.0)
    deadline = time.monotonic() + 60
    while True:
        try:
            rec = reg.resolve(ref)
            break
        except ServiceUnavailable as exc:
            if time.monotonic() > deadline or roles["registry"].poll() is not None:
                tail = (logs / "registry.log").read_text(errors="replace").strip().splitlines()[-5:]
                raise CorevlaError(f"the registry service did not start: {exc} | " + " | ".join(tail)) from exc
            time.sleep(0.3)
    say(f"registry up ({cfg.registry.store_root(cfg.run.workdir)}); actors drive {rec.label} ({ref})")


def _await_takeovers(client, cfg: CorevlaConfig, say) -> dict:
    """Wait (up to ``takeover.wait_s``) until nothing is pending or claimed; the queue's stats."""
    deadline, last = time.monotonic() + cfg.takeover.wait_s, None
    while True:
        stats = client.stats()
        open_items = stats["depth"]["pending"] + stats["depth"]["claimed"]
        if open_items == 0 or cfg.takeover.workers == 0 or time.monotonic() > deadline:
            break
        if open_items != last:
            say(f"waiting for the oracle: {open_items} takeover(s) open, {stats['depth']['answered']} answered")
            last = open_items
        time.sleep(0.5)
    say("takeover queue: " + ", ".join(f"{k} {v}" for k, v in stats["depth"].items()))
    return stats


def _drain(inbox: queue.Queue, report: RunReport, run_dir: Path, progress, total: int, timeout: float,
           until_empty: bool = False) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            kind, data = inbox.get(timeout=max(deadline - time.monotonic(), 0.01))
        except queue.Empty:
            return
        try:
            if kind == "episode":
                report.episodes.append(decode(data, EpisodeSummary))
            else:
                fr = decode(data, FailureReport)
                report.failures.append(fr)
                fdir = run_dir / "failures"
                fdir.mkdir(exist_ok=True)
                (fdir / f"{fr.episode_id}.json").write_text(fr.model_dump_json(by_alias=True, indent=1))
        except WireError as exc:
            report.rejected += 1
            log.warning("rejected a malformed %s message: %s", kind, exc)
        if progress is not None:
            progress(report, total)
        if not until_empty and time.monotonic() >= deadline:
            return


__all__ = ["CorevlaError", "RunReport", "actor_command", "run_embedded"]

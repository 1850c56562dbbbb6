"""The embedded launcher: every role on one machine, from the builders of :mod:`orchestrator.wiring`.

:func:`run_loop` is ``corevla run``: the unattended loop, every role in a supervised process
(:mod:`orchestrator.supervisor`) and the controller (:mod:`orchestrator.controller`) here;
:func:`run_loop_serial` (``corevla run --serial``) is the same loop with every role in this
process, no zenoh.

:func:`run_embedded` is ``corevla run --collect-only``, the Collect half, in two modes from the
same builders:

- **processes** (the default): a zenoh router on loopback (or a client of ``zenoh.connect``),
  and each role in a process of its own, started from the same function ``corevla <role>``
  runs (the queue service, its oracle workers, the registry service when actors follow a
  registry version, N actors); everything between them goes over zenoh.
- **serial** (``run.serial`` / ``corevla run --collect-only --serial``, after Sample Factory's serial mode):
  every role in this process, no zenoh: the actors drive their episodes one after another
  into the queue's store, then an oracle worker answers what they flagged. Handy for
  debugging (one process, one stack) and for fast tests; an actor's episodes have the same
  digests in both modes (each actor's plan depends only on the run seed and its index).
"""

from __future__ import annotations

import json
import logging
import queue
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from corevla.config import CorevlaConfig, dump_config
from corevla.durable import write_file_atomic
from corevla.errors import CorevlaError, ServiceUnavailable
from corevla.retry import retry
from corevla.schemas import EpisodeSummary, FailureReport, HeartbeatMessage, WireError, decode
from corevla.takeover import ItemState, QueueStats, TakeoverQueue, WorkerKind
from orchestrator import wiring
from orchestrator.supervisor import RoleProcesses

log = logging.getLogger(__name__)

MAX_HEARTBEAT_BYTES = 64 << 10  # a heartbeat larger than this is refused before it is parsed


def decode_heartbeat(data: bytes) -> HeartbeatMessage:
    """A heartbeat sample's payload (:class:`~corevla.transport.Heartbeat`); :class:`WireError`
    when it is over :data:`MAX_HEARTBEAT_BYTES`, not JSON, or lacks the role and id."""
    return decode(data, HeartbeatMessage, limit=MAX_HEARTBEAT_BYTES)

Say = Callable[[str], None]


@dataclass
class RunReport:
    """What an embedded run collected."""

    run_dir: Path
    endpoint: str  # the zenoh endpoint of the run, or "serial"
    episodes: list[EpisodeSummary] = field(default_factory=list)
    failures: list[FailureReport] = field(default_factory=list)
    rejected: int = 0  # malformed messages seen (logged, not fatal)
    actor_errors: dict[str, str] = field(default_factory=dict)
    queue_stats: QueueStats | None = None  # the takeover queue's stats at the end (None: no queue in this run)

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
                "queue": self.queue_stats.model_dump(mode="json") if self.queue_stats else None,
                "by_family": {k: {**v, "reasons": dict(v["reasons"])} for k, v in self.by_family().items()}}


def _new_run_dir(cfg: CorevlaConfig) -> tuple[CorevlaConfig, Path]:
    workdir = Path(cfg.run.workdir).resolve()
    run_dir = workdir / "runs" / time.strftime("%Y%m%d-%H%M%S")
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg = cfg.with_workdir(workdir)
    write_file_atomic(run_dir / "config.yaml", dump_config(cfg).encode())
    return cfg, run_dir


def _keep_failure(report: RunReport, fr: FailureReport) -> None:
    report.failures.append(fr)
    fdir = report.run_dir / "failures"
    fdir.mkdir(exist_ok=True)
    write_file_atomic(fdir / f"{fr.episode_id}.json", fr.model_dump_json(by_alias=True, indent=1).encode())


def _finish(report: RunReport) -> RunReport:
    write_file_atomic(report.run_dir / "summary.json", json.dumps(report.to_json(), indent=2).encode())
    return report


def run_embedded(cfg: CorevlaConfig, progress=None, say: Say | None = None) -> RunReport:
    """Run the embedded default: the takeover queue, its oracle workers and ``actor.count``
    actors (processes over loopback zenoh, or serially in this process with ``run.serial``);
    collect until the actors finish and the workers have answered what they flagged (at most
    ``takeover.wait_s``).

    Args:
        progress: called with ``(report, total_episodes)`` after every episode, for display.
        say: called with a line of text about the run's phases.
    """
    say = say or (lambda msg: log.info(msg))
    cfg, run_dir = _new_run_dir(cfg)
    if cfg.run.serial:
        return _finish(_run_serial(cfg, run_dir, progress, say))
    return _finish(_run_processes(cfg, run_dir, progress, say))


# -- serial: every role in this process -------------------------------------------------------
def _run_serial(cfg: CorevlaConfig, run_dir: Path, progress, say: Say) -> RunReport:
    report = RunReport(run_dir=run_dir, endpoint="serial")
    total = cfg.actor.count * cfg.actor.episodes
    store = wiring.open_queue_store(cfg) if cfg.queue.submit else None
    registry = wiring.open_registry_store(cfg, create=False) if cfg.actor.policy.startswith("registry:") else None
    try:
        if store is not None:
            say(f"takeover queue: {store.where} (in this process)")

        def publish(msg) -> None:
            if isinstance(msg, EpisodeSummary):
                report.episodes.append(msg)
                if progress is not None:
                    progress(report, total)
            else:  # a failure report, when the actors do not submit to the queue
                _keep_failure(report, msg)

        actors = [wiring.build_actor(cfg, f"actor-{i}", i, queue=store, registry=registry, publish=publish)
                  for i in range(cfg.actor.count)]
        try:
            for _ in range(cfg.actor.episodes):  # round robin: the actors take turns, one episode each
                for actor in actors:
                    if actor.ident in report.actor_errors:
                        continue
                    try:
                        actor.episode()
                    except CorevlaError as exc:  # this actor stops, as its process would; the others go on
                        report.actor_errors[actor.ident] = str(exc)
        finally:
            for actor in actors:
                actor.close()
        if store is not None:
            _collect_failures(store, report)
            if cfg.takeover.workers > 0:
                worker = wiring.build_worker(cfg, store, WorkerKind.ORACLE, "oracle-0", say=say)
                worker.run(until_empty=True)
            report.queue_stats = store.stats()
            say("takeover queue: " + ", ".join(f"{k} {v}" for k, v in report.queue_stats.depth.items()))
    finally:
        if store is not None:
            store.close()
        if registry is not None:
            registry.close()
    return report


# -- processes: each role in its own, over zenoh ------------------------------------------------
def _run_processes(cfg: CorevlaConfig, run_dir: Path, progress, say: Say) -> RunReport:
    from corevla.queue_client import QueueClient
    from corevla.transport import concrete_endpoints, open_session

    keys = wiring.keys_of(cfg)
    if cfg.zenoh.connect:
        session = open_session("client", connect=cfg.zenoh.connect, scouting=cfg.zenoh.scouting,
                               security=cfg.zenoh)
        endpoint = cfg.zenoh.connect[0]
    else:
        listen = concrete_endpoints(cfg.zenoh.listen)
        session = open_session("router", listen=listen, scouting=cfg.zenoh.scouting)
        endpoint = listen[0]
    cfg = cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update={"connect": [endpoint]})})
    report = RunReport(run_dir=run_dir, endpoint=endpoint)
    inbox: queue.Queue = queue.Queue()
    # Never block inside a zenoh callback: hand the bytes to the main thread.
    subs = [session.declare_subscriber(keys.episode(), lambda s: inbox.put(("episode", s.payload.to_bytes()))),
            session.declare_subscriber(keys.failure(), lambda s: inbox.put(("failure", s.payload.to_bytes())))]
    time.sleep(0.3)
    total = cfg.actor.count * cfg.actor.episodes
    logs = run_dir / "logs"
    logs.mkdir(exist_ok=True)
    roles = RoleProcesses(cfg, logs, say)
    services: list[str] = []
    actors: list[str] = []
    client = None
    try:
        if cfg.queue.submit:
            roles.start("queue", "serve_queue", connect=[endpoint])
            services.append("queue")
            for i in range(cfg.takeover.workers):
                roles.start(f"oracle-{i}", "run_worker_role", kind=WorkerKind.ORACLE.value, ident=f"oracle-{i}",
                            connect=[endpoint])
                services.append(f"oracle-{i}")
            client = QueueClient(session, keys, timeout=cfg.queue.timeout)
            try:
                client.wait_ready(timeout=60.0)
            except ServiceUnavailable as exc:
                raise CorevlaError(f"the takeover queue did not start: {exc} | {roles.tail('queue')}") from exc
            say(f"takeover queue up ({cfg.queue.db_path(cfg.run.workdir)}), {cfg.takeover.workers} oracle worker(s)")
        if cfg.actor.policy.startswith("registry:"):  # the actors load (and follow) a registry version
            _start_registry(roles, services, session, cfg, say)
        for i in range(cfg.actor.count):
            name = f"actor-{i}"
            roles.start(name, "run_actor_role", ident=name, index=i, connect=[endpoint], episodes=cfg.actor.episodes)
            actors.append(name)
        while True:
            _drain(inbox, report, progress, total, timeout=0.2)
            if not any(roles.procs[a].is_alive() for a in actors):
                break
        _drain(inbox, report, progress, total, timeout=1.0, until_empty=True)
        for name in actors:
            code = roles.procs[name].exitcode
            if code != 0:
                report.actor_errors[name] = f"exit code {code}: {roles.tail(name)}"
        if client is not None:
            _collect_failures(client, report)
            report.queue_stats = _await_takeovers(client, cfg, say)
    finally:
        roles.stop(actors + list(reversed(services)))
        for s in subs:
            s.undeclare()
        session.close()
    return report


def _start_registry(roles: RoleProcesses, services: list[str], session, cfg: CorevlaConfig, say: Say) -> None:
    """Start the registry service role on the workdir's store and wait until it resolves the actors' version."""
    from corevla.registry_client import RemoteRegistry

    roles.start("registry", "serve_registry", connect=[cfg.zenoh.connect[0]])
    services.append("registry")
    ref = cfg.actor.policy.split(":", 1)[1]
    reg = RemoteRegistry(session, wiring.keys_of(cfg), timeout=2.0)

    def resolve():
        if not roles.procs["registry"].is_alive():
            raise CorevlaError(f"the registry service stopped: {roles.tail('registry')}")
        return reg.resolve(ref)

    try:
        rec = retry(resolve, on=(ServiceUnavailable,), max_wait_s=60.0, cap_s=1.0, what="the registry service")
    except ServiceUnavailable as exc:
        raise CorevlaError(f"the registry service did not start: {exc} | {roles.tail('registry')}") from exc
    say(f"registry up ({cfg.registry.store_root(cfg.run.workdir)}); actors drive {rec.label} ({ref})")


def _collect_failures(queue_: TakeoverQueue, report: RunReport) -> None:
    """The failure reports of the run's flagged episodes, from the queue (each actor sent each once)."""
    for ep in report.episodes:
        if ep.flagged:
            try:
                item = queue_.show(ep.episode_id)
            except CorevlaError as exc:  # still in an actor's spool: it is resubmitted at its next start
                log.warning("flagged episode %s is not in the queue yet: %s", ep.episode_id, exc)
                continue
            if item.report is not None:
                _keep_failure(report, item.report)


def _await_takeovers(client: TakeoverQueue, cfg: CorevlaConfig, say: Say) -> QueueStats:
    """Wait (up to ``takeover.wait_s``) until nothing is pending or claimed; the queue's stats."""
    deadline, last = time.monotonic() + cfg.takeover.wait_s, None
    while True:
        stats = client.stats()
        if stats.open == 0 or cfg.takeover.workers == 0 or time.monotonic() > deadline:
            break
        if stats.open != last:
            say(f"waiting for the oracle: {stats.open} takeover(s) open, "
                f"{stats.depth.get(ItemState.ANSWERED, 0)} answered")
            last = stats.open
        time.sleep(0.5)
    say("takeover queue: " + ", ".join(f"{k} {v}" for k, v in stats.depth.items()))
    return stats


def _drain(inbox: queue.Queue, report: RunReport, progress, total: int, timeout: float,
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
                _keep_failure(report, decode(data, FailureReport))
        except WireError as exc:
            report.rejected += 1
            log.warning("rejected a malformed %s message: %s", kind, exc)
        if progress is not None:
            progress(report, total)
        if not until_empty and time.monotonic() >= deadline:
            return


# -- the loop: every role, supervised, and the controller ----------------------------------------
@dataclass
class LoopReport:
    """What a run of the loop did."""

    run_dir: Path
    endpoint: str
    rounds: list  # RoundState of every round in the workdir's record
    roles: dict[str, dict]
    restarts: list[str]
    episodes: int = 0
    wall_s: float = 0.0

    def to_json(self) -> dict:
        return {"run_dir": str(self.run_dir), "endpoint": self.endpoint, "episodes": self.episodes,
                "wall_s": self.wall_s, "roles": self.roles, "restarts": self.restarts,
                "rounds": [r.model_dump(mode="json") for r in self.rounds]}


class LoopStatus:
    """What the live view shows: per actor episodes, steps/s and failures; the controller's status;
    the roles and their restarts."""

    def __init__(self) -> None:
        self.actors: dict[str, dict] = {}
        self.controller: dict = {}
        self.queue: dict[str, int] = {}  # items per state
        self.answers_per_minute: dict[str, float] = {}  # per worker kind

    def episode(self, ep: EpisodeSummary) -> None:
        a = self.actors.setdefault(ep.sender, {"episodes": 0, "steps": 0, "wall_s": 0.0, "failures": 0,
                                               "policy": ep.policy_version})
        a["episodes"] += 1
        a["steps"] += ep.steps
        a["wall_s"] += ep.wall_s
        a["failures"] += int(not ep.success)
        a["policy"] = ep.policy_version


def _live_loop(cfg: CorevlaConfig):
    """The loop's live view when ``rerun.url`` is set (``corevla run --rerun``), else None."""
    if not cfg.rerun.url:
        return None
    from corevla.viz.live import LiveLoop, live_blueprint, open_stream

    rec = open_stream(cfg)
    rec.send_blueprint(live_blueprint([f"actor-{i}" for i in range(min(cfg.rerun.actors, cfg.actor.count))]))
    return LiveLoop(rec, Path(cfg.run.workdir) / "loop")


def _loop_roles(cfg: CorevlaConfig, endpoint: str) -> list[tuple[str, str, dict, tuple | None, int]]:
    """(name, wiring function, arguments, heartbeat, niceness) of every role the loop supervises,
    services first; the actors and the oracle workers yield the CPU to the learner and the gate."""
    conn = {"connect": [endpoint]}
    specs = [("queue", "serve_queue", conn, ("queue", "queue-0"), 0),
             ("registry", "serve_registry", conn, ("registry", "registry-0"), 0),
             ("learner", "run_learner_role", {**conn, "auto": False, "ident": "learner-0"},
              ("learner", "learner-0"), 0)]
    specs += [(f"oracle-{i}", "run_worker_role", {"kind": WorkerKind.ORACLE.value, "ident": f"oracle-{i}", **conn},
               ("takeover", f"oracle-{i}"), 5) for i in range(cfg.takeover.workers)]
    return specs


def _actor_specs(cfg: CorevlaConfig, endpoint: str) -> list[tuple[str, str, dict, tuple | None, int]]:
    return [(f"actor-{i}", "run_actor_role", {"ident": f"actor-{i}", "index": i, "connect": [endpoint],
                                             "episodes": None}, ("actor", f"actor-{i}"), 10)
            for i in range(cfg.actor.count)]


def run_loop(cfg: CorevlaConfig, *, say: Say | None = None, on_tick: Callable[[LoopStatus, dict], None] | None = None,
             stop=None) -> LoopReport:
    """The unattended loop on the embedded default: a loopback router, the queue and registry
    services, the learner, the oracle workers and the actors (on ``registry:@champion``), all
    supervised, and the controller (:mod:`orchestrator.controller`) in this process. Every second
    ``<run dir>/status.json`` says how the roles (pids, restarts), the actors and the round stand.

    Args:
        on_tick: called about once a second with the live status and the roles' summary.
        stop: an event that ends the run (SIGINT/SIGTERM set it too).
    """
    import threading

    from corevla.learner_api import LearnerClient
    from corevla.queue_client import QueueClient
    from corevla.registry_client import RemoteRegistry
    import zenoh

    from corevla.transport import concrete_endpoints, open_session
    from orchestrator.controller import Controller

    say = say or (lambda msg: log.info(msg))
    stop = stop or wiring.stop_on_signals()
    t0 = time.monotonic()
    cfg = cfg.model_copy(update={"actor": cfg.actor.model_copy(update={"policy": "registry:@champion"})})
    cfg, run_dir = _new_run_dir(cfg)
    listen = concrete_endpoints(cfg.zenoh.listen)
    session = open_session("router", listen=listen, scouting=cfg.zenoh.scouting)
    endpoint = listen[0]
    cfg = cfg.model_copy(update={"zenoh": cfg.zenoh.model_copy(update={"connect": [endpoint]})})
    keys = wiring.keys_of(cfg)
    status = LoopStatus()
    live = _live_loop(cfg)
    inbox: queue.Queue = queue.Queue()
    logs = run_dir / "logs"
    logs.mkdir(exist_ok=True)
    roles = RoleProcesses(cfg, logs, say)
    subs = [session.declare_subscriber(keys.episode(), lambda s: inbox.put(("episode", s.payload.to_bytes()))),
            session.declare_subscriber(keys.heartbeat(), lambda s: inbox.put(("beat", s.payload.to_bytes())))]
    episodes = 0
    controller_error: list[BaseException] = []
    try:
        for name, target, kwargs, beat, nice in _loop_roles(cfg, endpoint):
            roles.start(name, target, heartbeat=beat, nice=nice, **kwargs)
        registry = RemoteRegistry(session, keys, timeout=cfg.registry.timeout, chunk_bytes=cfg.registry.chunk_kib * 1024)
        queue_client = QueueClient(session, keys, timeout=cfg.queue.timeout)
        learner = LearnerClient(session, keys, timeout=cfg.registry.timeout)
        queue_client.wait_ready(60.0)
        learner.wait_ready(120.0)
        say(f"services up on {endpoint}: queue, registry, learner, {cfg.takeover.workers} oracle worker(s)")
        controller = Controller(cfg, registry, queue_client, learner, say=say,
                                on_status=lambda st: setattr(status, "controller", dict(st)))
        champion_ready = threading.Event()

        def drive() -> None:
            try:
                controller.bootstrap(stop)
                champion_ready.set()  # the main thread starts the actors (a role's parent must outlive it)
                if not stop.is_set():
                    controller.run(stop=stop)
            except BaseException as exc:  # reported by the launcher
                controller_error.append(exc)
            finally:
                stop.set()

        thread = threading.Thread(target=drive, name="controller", daemon=True)
        thread.start()
        last_stats = 0.0
        while not stop.is_set():
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:
                try:
                    kind, data = inbox.get(timeout=max(deadline - time.monotonic(), 0.01))
                except queue.Empty:
                    break
                try:
                    if kind == "episode":
                        ep = decode(data, EpisodeSummary)
                        status.episode(ep)
                        controller.note_episode(ep.flagged)
                        episodes += 1
                    else:
                        beat = decode_heartbeat(data)
                        roles.beat(beat.role, beat.id)
                except (WireError, ValueError, KeyError, TypeError) as exc:
                    log.warning("ignored a malformed %s message: %s", kind, exc)
            if stop.is_set():
                break
            if time.monotonic() - last_stats >= 2.0:
                last_stats = time.monotonic()
                try:
                    stats = queue_client.stats()
                    status.queue, status.answers_per_minute = dict(stats.depth), dict(stats.answers_per_minute)
                except CorevlaError:
                    pass
            if champion_ready.is_set() and not any(n.startswith("actor-") for n in roles.roles):
                for name, target, kwargs, beat, nice in _actor_specs(cfg, endpoint):
                    roles.start(name, target, heartbeat=beat, nice=nice, **kwargs)
                say(f"{cfg.actor.count} actor(s) drive registry:@champion")
            try:  # the actors wait while the controller drives episodes (loop.pause_actors)
                session.put(keys.loop_phase(), str(status.controller.get("phase", "idle")).encode())
            except zenoh.ZError as exc:  # a closing session: the actors stop waiting after 5 s
                log.debug("loop phase not published: %s", exc)
            roles.supervise()
            summary = roles.summary()
            write_file_atomic(run_dir / "status.json", json.dumps(
                {"at": time.time(), "roles": summary, "controller": status.controller, "actors": status.actors,
                 "queue": status.queue, "restarts": roles.events}, default=str).encode())
            if on_tick:
                on_tick(status, summary)
            if live is not None:
                live.tick(status, status.answers_per_minute)
        thread.join(timeout=5 if controller_error else 1)
        if on_tick:  # the last frame shows how the run ended
            on_tick(status, roles.summary())
    finally:
        roles.stop()
        for s in subs:
            s.undeclare()
        session.close()
    if controller_error:
        raise controller_error[0]
    rounds = Controller.load_state(cfg).rounds
    report = LoopReport(run_dir=run_dir, endpoint=endpoint, rounds=rounds, roles=roles.summary(),
                        restarts=roles.events, episodes=episodes, wall_s=time.monotonic() - t0)
    write_file_atomic(run_dir / "summary.json", json.dumps(report.to_json(), indent=1, default=str).encode())
    return report


def run_loop_serial(cfg: CorevlaConfig, *, say: Say | None = None,
                    on_tick: Callable[[LoopStatus, dict], None] | None = None, stop=None) -> LoopReport:
    """The loop with every role in this process and no zenoh (``run.serial``): the controller's
    collect phase drives the actors one episode at a time (in turns, on ``registry:@champion``)
    and has the oracle answer what each flagged; the learner runs its jobs when the controller
    waits for them. The same controller, builders and durable record as :func:`run_loop` (a
    workdir may be resumed in either mode); one process, one stack: for benchmarks that run
    several loops side by side, for debugging and for fast tests. Every episode is a line of
    ``<run dir>/episodes.jsonl`` with the round it collected for."""
    from orchestrator.controller import Controller

    say = say or (lambda msg: log.info(msg))
    stop = stop or wiring.stop_on_signals()
    t0 = time.monotonic()
    cfg = cfg.model_copy(update={"actor": cfg.actor.model_copy(update={"policy": "registry:@champion"})})
    cfg, run_dir = _new_run_dir(cfg)
    status = LoopStatus()
    store = wiring.open_queue_store(cfg)
    registry = wiring.open_registry_store(cfg)
    actors: list = []
    controllers: list = []  # the controller, once built (the actors' episodes count towards its round)
    turn = [0]
    try:
        learner = wiring.build_local_learner(cfg, store, registry, say=say)
        worker = wiring.build_worker(cfg, store, WorkerKind.ORACLE, "oracle-serial", say=log.debug)

        def publish(msg) -> None:  # every episode, with the round it collected for, in <run dir>/episodes.jsonl
            if isinstance(msg, EpisodeSummary):
                status.episode(msg)
                if controllers:
                    controllers[0].note_episode(msg.flagged)
                with open(run_dir / "episodes.jsonl", "a") as f:
                    f.write(json.dumps({"round": status.controller.get("round"), "episode_id": msg.episode_id,
                                        "family": msg.family, "seed": msg.seed, "policy": msg.policy_version,
                                        "success": msg.success, "flagged": msg.flagged,
                                        "reason": msg.failure_reason.value if msg.failure_reason else None}) + "\n")

        def collect_step() -> None:
            if not actors:
                actors.extend(wiring.build_actor(cfg, f"actor-{i}", i, queue=store, registry=registry,
                                                 publish=publish) for i in range(cfg.actor.count))
                say(f"{cfg.actor.count} actor(s) drive registry:@champion (in turns, in this process)")
            actors[turn[0] % len(actors)].episode()
            turn[0] += 1
            worker.run(until_empty=True)
            status.queue = dict(store.stats().depth)
            if on_tick:
                on_tick(status, {})

        live = _live_loop(cfg)

        def on_status(st: dict) -> None:
            status.controller = dict(st)
            status.queue = dict(store.stats().depth) if live is not None else status.queue
            if on_tick:
                on_tick(status, {})
            if live is not None:
                live.tick(status)

        controller = Controller(cfg, registry, store, learner, say=say, on_status=on_status,
                                collect_step=collect_step)
        controllers.append(controller)
        controller.run(stop=stop)
    finally:
        for actor in actors:
            actor.close()
        store.close()
        registry.close()
    rounds = Controller.load_state(cfg).rounds
    episodes = sum(a["episodes"] for a in status.actors.values())
    report = LoopReport(run_dir=run_dir, endpoint="serial", rounds=rounds, roles={}, restarts=[],
                        episodes=episodes, wall_s=time.monotonic() - t0)
    write_file_atomic(run_dir / "summary.json", json.dumps(report.to_json(), indent=1, default=str).encode())
    return report


__all__ = ["LoopReport", "RunReport", "run_embedded", "run_loop", "run_loop_serial"]

"""The wiring: every role built from the config, in one place.

Roles never import each other; this module is the one place that knows them all (a test
checks it). The CLI, the embedded launcher (processes or serial), the benchmarks and the
tests build roles through it, so one config gives the same role however it is started.

=================================  ===========================================================
builder                            builds
=================================  ===========================================================
:func:`open_registry`              a :class:`~corevla.registry_api.Registry`: the local store,
                                   or the registry service's zenoh client
:func:`open_queue`                 a :class:`~corevla.takeover.TakeoverQueue`: the queue's store
                                   (its single owner), or the queue service's zenoh client
:func:`open_queue_store`           the queue's store, with its re-simulation verifier
:func:`build_queue_service`        the queue service on a zenoh session
:func:`build_registry_service`     the registry service on a zenoh session
:func:`build_actor`                an :class:`~actors.service.Actor` (zenoh or in-process outlets)
:func:`build_worker`               a :class:`~takeover.worker.TakeoverWorker` (oracle or human)
:func:`build_learner`              a :class:`~learner.worker.LearnerWorker`
=================================  ===========================================================

The ``serve_*`` / ``run_*_role`` functions are what one role process runs: a session from
the config (a client of ``--connect``, or a router of its own), the role, its heartbeat,
until it is stopped. ``corevla <role> …`` calls them, and so do the launcher's processes.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator

from corevla.config import CorevlaConfig
from corevla.errors import BadInputError
from corevla.registry_api import Registry
from corevla.takeover import TakeoverQueue, WorkerKind
from corevla.transport import Heartbeat, Keys, concrete_endpoints, open_client, open_session

if TYPE_CHECKING:  # the suite imports highway-env: a role or a CLI command that needs none starts faster
    from corevla.scenarios.suite import ScenarioSuite

log = logging.getLogger(__name__)

Say = Callable[[str], None]


def keys_of(cfg: CorevlaConfig) -> Keys:
    return Keys(cfg.zenoh.prefix, cfg.run.name)


def suite_of(cfg: CorevlaConfig) -> ScenarioSuite:
    from corevla.scenarios.suite import ScenarioSuite

    return ScenarioSuite.default(cfg.scenarios.extra)


# -- sessions ---------------------------------------------------------------------------------
def client_session(cfg: CorevlaConfig, connect: list[str] | None = None, *, wait_s: float = 60.0):
    """A client session of ``connect`` (default ``zenoh.connect``), waiting for a router that is
    still starting; a clear error when there is nothing to connect to."""
    eps = list(connect or cfg.zenoh.connect)
    if not eps:
        raise BadInputError("no zenoh endpoint to talk to: give --connect ENDPOINT (the one a service printed) "
                            "or set zenoh.connect")
    return open_client(eps, timeout=wait_s, scouting=cfg.zenoh.scouting, security=cfg.zenoh)


def service_session(cfg: CorevlaConfig, listen: list[str] | None = None, connect: list[str] | None = None):
    """The session of a service role: a client of ``connect``; with ``listen`` too, a router on
    ``listen`` linked to ``connect`` (a replica beside its site's clients); else a router on
    ``listen`` (default ``zenoh.listen``; port 0 → a free port). Returns (session, endpoints, how)."""
    if connect and listen:
        eps = concrete_endpoints(list(listen))
        session = open_session("router", listen=eps, connect=list(connect), scouting=cfg.zenoh.scouting,
                               security=cfg.zenoh)
        return session, eps, f"linked to {', '.join(connect)}, listening on"
    if connect:
        return (open_client(list(connect), scouting=cfg.zenoh.scouting, security=cfg.zenoh), list(connect),
                "connected to")
    eps = concrete_endpoints(list(listen or cfg.zenoh.listen))
    return open_session("router", listen=eps, scouting=cfg.zenoh.scouting, security=cfg.zenoh), eps, "listening on"


# -- the durable services ---------------------------------------------------------------------
def open_postgres(section, schema):
    """The :class:`corevla.sql.PostgresDatabase` of a store's ``postgres`` section (its schema
    must be migrated: ``corevla db migrate``)."""
    from corevla.sql import PostgresDatabase

    pg = section.postgres
    return PostgresDatabase(pg.url, pg.db_schema, schema, password_env=pg.password_env, pool_size=pg.pool_size)


def open_blob_store(cfg: CorevlaConfig):
    """The registry's blob store: files under ``registry.root`` or the ``registry.s3`` bucket
    (credentials from the environment)."""
    from registry.blobs import LocalBlobStore

    root = cfg.registry.store_root(cfg.run.workdir)
    if cfg.registry.blobs == "local":
        return LocalBlobStore(root)
    try:
        from registry.s3 import S3BlobStore
    except ImportError as exc:
        raise BadInputError(f"registry.blobs=s3 needs the S3 client ({exc}); install it with "
                            "pip install 'corevla[s3]'") from None

    s3 = cfg.registry.s3
    return S3BlobStore(s3.bucket, prefix=s3.prefix, endpoint_url=s3.endpoint_url, region=s3.region,
                       staging=root / "tmp")


def open_registry_store(cfg: CorevlaConfig, *, create: bool = True):
    """The registry store of this config: metadata in ``<registry.root>/registry.db`` (default
    ``<workdir>/registry``) or PostgreSQL (``registry.backend``), blobs as ``registry.blobs``
    says."""
    from registry.store import SCHEMA, RegistryStore

    reg = cfg.registry
    blobs = open_blob_store(cfg)
    db = open_postgres(reg, SCHEMA) if reg.backend == "postgres" else None
    return RegistryStore(reg.store_root(cfg.run.workdir), keep_days=reg.keep_days, create=create, db=db, blobs=blobs)


@contextlib.contextmanager
def open_registry(cfg: CorevlaConfig, connect: list[str] | None = None, *, create: bool = True,
                  session=None) -> Iterator[Registry]:
    """The registry of this config: the service's client when ``connect`` (default
    ``zenoh.connect``) or ``session`` is given, else the workdir's store (``create`` off: a
    missing store is an error, for read-only commands)."""
    from corevla.registry_client import RemoteRegistry

    connect = list(connect or cfg.zenoh.connect)
    if connect or session is not None:
        own = session is None
        session = session if session is not None else client_session(cfg, connect)
        reg = RemoteRegistry(session, keys_of(cfg), timeout=cfg.registry.timeout,
                             chunk_bytes=cfg.registry.chunk_kib * 1024)
        try:
            yield reg
        finally:
            reg.close()
            if own:
                session.close()
        return
    store = open_registry_store(cfg, create=create)
    try:
        yield store
    finally:
        store.close()


def answer_verifier(cfg: CorevlaConfig, suite: ScenarioSuite | None = None):
    """The queue's check of an answer: re-simulate the record (raises ``AnswerRejected``)."""
    from corevla.episode.takeover import verify_record

    suite = suite or suite_of(cfg)
    return lambda record, report: verify_record(record, report, suite, cfg.detectors)


def open_queue_store(cfg: CorevlaConfig, *, create: bool = True):
    """The queue store of this config, with the re-simulation verifier: the workdir's SQLite file
    (``queue.path``, default ``<workdir>/queue/queue.db``) opened as its single owner, or the
    PostgreSQL schema every replica shares (``queue.backend``)."""
    from takeover.queue_store import SCHEMA, QueueStore

    q = cfg.queue
    db = open_postgres(q, SCHEMA) if q.backend == "postgres" else None
    return QueueStore(q.db_path(cfg.run.workdir), lease_s=q.lease_s, max_attempts=q.max_attempts,
                      budgets={"human": q.budget_human, "oracle": q.budget_oracle},
                      takeover_before_s=q.takeover_before_s, verifier=answer_verifier(cfg), create=create, db=db)


@contextlib.contextmanager
def open_queue(cfg: CorevlaConfig, connect: list[str] | None = None, *, create: bool = True, session=None,
               wait_s: float | None = None) -> Iterator[TakeoverQueue]:
    """The takeover queue of this config: the service's client when ``connect`` (default
    ``zenoh.connect``) or ``session`` is given, else the workdir's store itself (refused while a
    service owns it; ``create`` off: a missing database is an error, for read-only commands). A
    client first waits up to ``wait_s`` (default ``queue.timeout``) for the service to answer."""
    from corevla.queue_client import QueueClient

    connect = list(connect or cfg.zenoh.connect)
    if connect or session is not None:
        own = session is None
        session = session if session is not None else client_session(cfg, connect)
        client = QueueClient(session, keys_of(cfg), timeout=cfg.queue.timeout)
        try:
            client.wait_ready(timeout=cfg.queue.timeout if wait_s is None else wait_s)
            yield client
        finally:
            if own:
                session.close()
        return
    store = open_queue_store(cfg, create=create)
    try:
        yield store
    finally:
        store.close()


def build_queue_service(cfg: CorevlaConfig, session, store=None):
    """The queue service on ``session``, over ``store`` (default: the workdir's)."""
    from takeover.service import QueueService

    return QueueService(store or open_queue_store(cfg), session, keys_of(cfg), families=suite_of(cfg).names())


def build_registry_service(cfg: CorevlaConfig, session, store=None):
    """The registry service on ``session``, over ``store`` (default: the workdir's)."""
    from registry.service import RegistryService

    return RegistryService(store or open_registry_store(cfg), session, keys_of(cfg))


# -- actors, workers, the learner -------------------------------------------------------------
def build_actor(cfg: CorevlaConfig, ident: str, index: int, *, session=None, queue: TakeoverQueue | None = None,
                registry: Registry | None = None, publish=None):
    """An actor.

    Over zenoh (``session`` given): its reports are spooled under ``<workdir>/spool/<id>/`` and
    sent once to the queue service (when ``queue.submit``), its summaries (and, without the
    queue, its reports) published on its keys, its policy loaded from the registry service.
    In-process (``session`` None): reports go to ``queue`` directly, summaries to ``publish``,
    the policy comes from ``registry``.
    """
    from actors.service import Actor, PolicySource
    from corevla.episode.writer import RecordingWriter
    from corevla.policy.builtin import REGISTRY_PREFIX

    keys = keys_of(cfg)
    if session is None:
        if publish is None:
            raise BadInputError("an in-process actor needs somewhere to publish its summaries")
        if cfg.queue.submit and queue is None:
            raise BadInputError("an in-process actor with queue.submit on needs the takeover queue")
    elif registry is None and cfg.actor.policy.startswith(REGISTRY_PREFIX):
        from corevla.registry_client import RemoteRegistry

        registry = RemoteRegistry(session, keys, timeout=cfg.registry.timeout, chunk_bytes=cfg.registry.chunk_kib * 1024)
    policy = PolicySource(cfg.actor.policy, registry)  # may wait for the registry: before anything is started
    submit = queue.submit if (session is None and cfg.queue.submit) else None
    submitter = beat = None
    if session is not None:
        from corevla.queue_client import QueueClient, Spool, SpoolingSubmitter
        from corevla.schemas import EpisodeSummary, encode
        from corevla.transport import put_reliable

        if cfg.queue.submit:
            submitter = SpoolingSubmitter(QueueClient(session, keys, timeout=cfg.queue.timeout),
                                          Spool(Path(cfg.run.workdir) / "spool" / ident))
            submit = submitter.submit

        def publish(msg) -> None:
            key = keys.episode(ident) if isinstance(msg, EpisodeSummary) else keys.failure(ident)
            put_reliable(session, key, encode(msg))

        beat = Heartbeat(session, keys, "actor", ident)
    hold = None
    if session is not None and cfg.loop.pause_actors:  # the embedded run's controller says when it gates
        from corevla.transport import PhaseListener

        hold = PhaseListener(session, keys)
    writer = RecordingWriter() if cfg.actor.record and cfg.actor.record_writer else None
    return Actor(cfg, ident, index, policy, submit=submit, publish=publish, writer=writer, heartbeat=beat,
                 submitter=submitter, hold=hold)


def build_worker(cfg: CorevlaConfig, queue: TakeoverQueue, kind: WorkerKind | str, ident: str, *,
                 answer_fn=None, heartbeat: Heartbeat | None = None, say: Say | None = None):
    """A takeover worker on ``queue``: the lookahead oracle, or ``answer_fn`` (a human console)."""
    from takeover.worker import TakeoverWorker, oracle_answer_fn

    kind = WorkerKind(kind)
    if answer_fn is None:
        if kind != WorkerKind.ORACLE:
            raise BadInputError("a human worker needs its console (answer_fn)")
        answer_fn = oracle_answer_fn(cfg, ident)
    on_progress = (lambda state, counts: heartbeat.beat(state=state, **counts)) if heartbeat else None
    return TakeoverWorker(queue, kind, ident, answer_fn, idle_poll_s=cfg.takeover.idle_poll_s,
                          on_progress=on_progress, say=say)


def build_learner(cfg: CorevlaConfig, queue: TakeoverQueue, registry: Registry, *, method=None,
                  say: Say | None = None, auto: bool = True, ident: str | None = None):
    """The learner worker on ``queue`` and ``registry`` (``auto`` off: rounds only when asked, as
    the loop's controller does)."""
    from learner.worker import LearnerWorker

    return LearnerWorker(cfg, queue, registry, method=method, say=say, auto=auto, ident=ident)


def build_local_learner(cfg: CorevlaConfig, queue: TakeoverQueue, registry: Registry, *, say: Say | None = None):
    """The learner worker in this process behind the learner client's face (the serial loop)."""
    from learner.worker import LocalLearner

    return LocalLearner(build_learner(cfg, queue, registry, say=say, auto=False, ident="learner-serial"))


# -- role processes ---------------------------------------------------------------------------
def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM: a role stops cleanly (and exits 0) when asked to."""
    import signal

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _serve(cfg: CorevlaConfig, store, serve, what: str, *, listen, connect, stop, on_ready, ident) -> None:
    """Serve ``store`` (opened before the session: a second owner is refused at once) until ``stop``."""
    stop = stop or stop_on_signals()
    try:
        session, where, how = service_session(cfg, listen, connect)
        try:
            serve(store, session, keys_of(cfg), stop=stop, ident=ident,
                  on_ready=lambda svc: on_ready and on_ready(f"{what}, {how} {', '.join(where)}, id {ident}"))
        finally:
            session.close()
    finally:
        store.close()


def service_id(role: str, ident: str) -> str:
    """A service replica's id: ``auto`` is ``<role>-<hostname>`` (each replica of a Deployment or a
    compose service gets its own)."""
    import socket

    return f"{role}-{socket.gethostname()}" if ident == "auto" else ident


def serve_queue(cfg: CorevlaConfig, *, listen: list[str] | None = None, connect: list[str] | None = None,
                stop: threading.Event | None = None, on_ready: Callable[[str], None] | None = None,
                ident: str = "queue-0") -> None:
    """The queue service role: own the workdir's queue (or be one replica over PostgreSQL), serve it
    until ``stop`` (or a signal)."""
    import functools

    from takeover.service import serve

    store = open_queue_store(cfg)
    serve = functools.partial(serve, families=suite_of(cfg).names())  # the bank refuses other families
    _serve(cfg, store, serve, f"queue service: database {store.where}, keys {keys_of(cfg).queue.base}/**",
           listen=listen, connect=connect, stop=stop, on_ready=on_ready, ident=ident)


def serve_registry(cfg: CorevlaConfig, *, listen: list[str] | None = None, connect: list[str] | None = None,
                   stop: threading.Event | None = None, on_ready: Callable[[str], None] | None = None,
                   ident: str = "registry-0") -> None:
    """The registry service role: serve the workdir's store (or be one replica over PostgreSQL and
    an object store) until ``stop`` (or a signal)."""
    from registry.service import serve

    store = open_registry_store(cfg)
    _serve(cfg, store, serve, f"registry service: metadata {store.where}, blobs {store.blobs.describe()}, keys "
           f"{keys_of(cfg).registry.base}/**", listen=listen, connect=connect, stop=stop, on_ready=on_ready,
           ident=ident)


def run_actor_role(cfg: CorevlaConfig, ident: str, index: int, connect: list[str] | None,
                   episodes: int | None, stop: threading.Event | None = None) -> int:
    """One actor process over zenoh: drive ``episodes`` (forever when None); returns how many."""
    import time

    session = client_session(cfg, connect) if (connect or cfg.zenoh.connect) else open_session(
        "peer", scouting=cfg.zenoh.scouting)
    actor = None
    try:
        actor = build_actor(cfg, ident, index, session=session)
        done = actor.run(episodes, stop=stop)
        actor.flush(cfg.queue.flush_s)
        actor.beat(state="finished")
        time.sleep(0.2)  # let the last puts leave before the session closes
        return done
    finally:
        if actor is not None:
            actor.close()
        session.close()


def run_worker_role(cfg: CorevlaConfig, kind: WorkerKind | str, ident: str, connect: list[str] | None, *,
                    max_items: int | None = None, until_empty: bool = False, answer_fn=None,
                    say: Say | None = None, stop: threading.Event | None = None) -> dict[str, int]:
    """One takeover worker process over zenoh; returns its counts."""
    session = client_session(cfg, connect)
    beat = Heartbeat(session, keys_of(cfg), "takeover", ident)
    try:
        with open_queue(cfg, session=session, wait_s=60.0) as queue:
            worker = build_worker(cfg, queue, kind, ident, answer_fn=answer_fn, heartbeat=beat, say=say)
            return worker.run(max_items=max_items, until_empty=until_empty, stop=stop)
    finally:
        beat.close()
        session.close()


def run_learner_role(cfg: CorevlaConfig, connect: list[str] | None, *, method=None, once: bool = False,
                     stop: threading.Event | None = None, say: Say | None = None, auto: bool = True,
                     ident: str | None = None) -> list[dict]:
    """The learner worker process over zenoh: rounds until ``stop`` (or a signal); returns them."""
    stop = stop or stop_on_signals()
    say = say or log.info
    session = client_session(cfg, connect)
    try:
        with open_queue(cfg, session=session, wait_s=60.0) as queue, open_registry(cfg, session=session) as registry:
            worker = build_learner(cfg, queue, registry, method=method, say=say, auto=auto, ident=ident)
            worker.serve(session, keys_of(cfg))
            try:
                when = (f"a round at {cfg.learner.trigger_takeovers} answered takeovers" if auto
                        else "rounds when the controller asks")
                say(f"learner worker {worker.ident}: method {worker.method.value}, base {cfg.learner.base}, {when}; "
                    f"keys {keys_of(cfg).learner.rpc()}; ready")
                return worker.run(once=once, stop=stop)
            finally:
                worker.close()
    finally:
        session.close()


def actor_identity(ident: str, index: int | None) -> tuple[str, int]:
    """An actor's id and plan index: ``auto`` is ``actor-<hostname>`` (replicas of one
    Deployment or compose service each get their own); the index defaults to N of ``actor-N``,
    else a stable hash of the id, so replicas drive different episode plans."""
    import re
    import socket
    import zlib

    if ident == "auto":
        ident = f"actor-{socket.gethostname()}"
    if index is None:
        m = re.fullmatch(r"actor-(\d+)", ident)
        index = int(m.group(1)) if m else zlib.crc32(ident.encode()) % 1_000_000
    return ident, index


def worker_id(kind: WorkerKind | str, ident: str | None = None) -> str:
    return ident or f"{WorkerKind(kind).value}-{os.getpid()}"

"""The scale-out backends' own behaviour, against the real PostgreSQL server of the machine (the
contract suites of the queue and the registry run on it too: tests/test_takeover.py and
tests/test_registry.py): configuration, `corevla db`, versioned schemas, the database-enforced
append-only history, and what replicas share (the sweeper's lock, idempotent submits, gap-free
versions)."""

from __future__ import annotations

import json
import threading

import pytest

from corevla.config import load_config
from corevla.episode.rollout import run_episode
from corevla.errors import ConfigError, IntegrityError, NotFoundError
from corevla.policy.builtin import make_policy
from corevla.scenarios.suite import ScenarioSuite
from corevla.sql import PostgresDatabase, migrate, redact, to_pg
from corevla.takeover import WorkerKind
from tests.conftest import REPO, squash
from tests.test_registry import publish
from tests.test_takeover import DETECTORS, synthetic


REPO_CONFIG = REPO / "configs" / "test-profile.yaml"


@pytest.fixture(scope="module")
def failure():
    res = run_episode(ScenarioSuite.default().get("cut-in"), 0, make_policy("idm"), DETECTORS)
    assert res.failure_report is not None
    return res.failure_report


# -- configuration and helpers (no server needed) ------------------------------------------------
def test_config_names_every_backend_problem():
    with pytest.raises(ConfigError) as info:
        load_config(None, ["queue.backend=postgres", "registry.backend=postgres", "registry.blobs=s3"])
    text = str(info.value)
    assert "queue.postgres.url: required with queue.backend=postgres" in text
    assert "registry.postgres.url: required" in text and "registry.s3.bucket: required" in text
    with pytest.raises(ConfigError, match="the URL carries a password"):
        load_config(None, ["queue.postgres.url=postgresql://corevla:hunter2@db:5432/corevla"])
    with pytest.raises(ConfigError, match="not a postgresql:// URL"):
        load_config(None, ["queue.postgres.url=mysql://db/corevla"])
    cfg = load_config(None, ["queue.postgres.pool_size=3"])  # one key set: the others keep their defaults
    assert cfg.queue.postgres.db_schema == "corevla_queue" and cfg.registry.postgres.db_schema == "corevla_registry"


def test_sql_translation_and_redaction():
    assert to_pg("SELECT * FROM t WHERE a=? AND b LIKE ?") == "SELECT * FROM t WHERE a=%s AND b LIKE %s"
    assert to_pg("SELECT 100 % 7, ?") == "SELECT 100 %% 7, %s"
    assert redact("postgresql://u:secret@h:5432/db") == "postgresql://u:***@h:5432/db"
    assert redact("postgresql://u@h/db") == "postgresql://u@h/db"


# -- schemas and `corevla db` -----------------------------------------------------------------
def test_db_migrate_and_status(pg_schema, cli, tmp_path):
    # the queue and the registry each in a schema of its own (as the defaults are)
    sets = ["--set", "queue.backend=postgres", "--set", f"queue.postgres.url={pg_schema.url}",
            "--set", f"queue.postgres.db_schema={pg_schema.name}",
            "--set", "registry.backend=postgres", "--set", f"registry.postgres.url={pg_schema.url}",
            "--set", f"registry.postgres.db_schema={pg_schema.name}_r"]
    try:
        res = cli("db", "status", *sets)
        assert res.returncode == 2 and "version 0" in squash(res.stdout) and "corevla db migrate" in squash(res.stdout)
        dry = cli("db", "migrate", "--dry-run", *sets)
        assert dry.returncode == 0 and "would apply 1 items, events, meta, 2 regression bank" in squash(dry.stdout)
        assert cli("db", "status", *sets).returncode == 2  # a dry run applied nothing
        res = cli("db", "migrate", "--json", *sets)
        assert res.returncode == 0, res.stderr
        doc = json.loads(res.stdout)
        assert [(d["store"], d["before"], d["after"]) for d in doc] == [("queue", 0, 2), ("registry", 0, 1)]
        again = cli("db", "migrate", *sets)
        assert again.returncode == 0 and squash(again.stdout).count("up to date") == 2
        assert cli("db", "status", *sets).returncode == 0
        assert cli("db", "migrate", "--store", "queue", *sets[:6]).returncode == 0
        res = cli("db", "migrate")
        assert res.returncode == 2 and "nothing to migrate" in squash(res.stderr)
        res = cli("db", "migrate", "--store", "registry", *sets[:6])
        assert res.returncode == 2 and "registry.backend is 'sqlite'" in squash(res.stderr)
    finally:
        from corevla.sql import drop_schema

        drop_schema(pg_schema.url, f"{pg_schema.name}_r")


def test_a_store_on_an_unmigrated_or_tampered_schema_is_refused(pg_schema):
    from takeover.queue_store import SCHEMA

    with pytest.raises(NotFoundError, match="run `corevla db migrate`"):
        PostgresDatabase(pg_schema.url, pg_schema.name, SCHEMA)
    assert migrate(pg_schema.url, pg_schema.name, SCHEMA).applied == ["1 items, events, meta", "2 regression bank"]
    db = PostgresDatabase(pg_schema.url, pg_schema.name, SCHEMA)
    with db.tx() as tx:  # another corevla changed an applied step
        tx.execute("UPDATE corevla_migrations SET checksum='0000' WHERE version=1")
    with pytest.raises(IntegrityError, match="was applied with checksum 0000"):
        migrate(pg_schema.url, pg_schema.name, SCHEMA)
    with db.tx() as tx:  # a schema newer than this code
        tx.execute("INSERT INTO corevla_migrations VALUES (99, 'future', 'x', 0)")
    with pytest.raises(IntegrityError, match="newer than this corevla knows"):
        PostgresDatabase(pg_schema.url, pg_schema.name, SCHEMA)
    db.close()


def test_an_unreachable_database_is_a_clear_error():
    from corevla.errors import ServiceUnavailable
    from corevla.transport import free_port
    from takeover.queue_store import SCHEMA

    url = f"postgresql://corevla@127.0.0.1:{free_port()}/corevla"
    with pytest.raises(ServiceUnavailable, match=r"did not answer within .*is PostgreSQL running"):
        PostgresDatabase(url, "corevla_queue", SCHEMA, connect_timeout_s=2)


# -- what the database enforces -----------------------------------------------------------------
def test_versions_and_alias_history_are_append_only_in_postgres(pg_schema, tmp_path):
    import psycopg

    from registry.store import SCHEMA, RegistryStore

    store = RegistryStore(tmp_path / "registry", db=pg_schema.open(SCHEMA))
    try:
        publish(store, 0)
        store.set_alias("staging", "v1")
    finally:
        store.close()
    with psycopg.connect(pg_schema.url, options=f"-c search_path={pg_schema.name}", autocommit=True) as conn:
        for sql in ("UPDATE versions SET producer='me'", "DELETE FROM versions", "TRUNCATE versions",
                    "UPDATE alias_history SET why='rewritten'", "DELETE FROM alias_history"):
            with pytest.raises(psycopg.errors.IntegrityConstraintViolation, match="immutable|append-only"):
                conn.execute(sql)
        assert conn.execute("SELECT COUNT(*) FROM versions").fetchone()[0] == 1
        assert conn.execute("SELECT COUNT(*) FROM alias_history").fetchone()[0] == 1


# -- what replicas share ------------------------------------------------------------------------
def test_one_sweeper_at_a_time_across_replicas(pg_schema, failure):
    import time

    from takeover.queue_store import SCHEMA, QueueStore

    a = QueueStore(db=pg_schema.open(SCHEMA), lease_s=60)
    b = QueueStore(db=pg_schema.open(SCHEMA), lease_s=60)
    try:
        a.submit(failure)
        assert b.claim("w", WorkerKind.ORACLE) is not None
        later = time.time() + 3600
        with a.db.tx() as tx:  # replica a is sweeping (holds the sweeper's lock) ...
            assert tx.try_lock("queue:sweep")
            assert b.sweep(now=later) == []  # ... so replica b skips this round
        assert b.sweep(now=later) == [failure.episode_id]  # the lock is free again: b returns the lease
        assert a.sweep(now=later) == []  # nothing expired is left
    finally:
        a.close()
        b.close()


def test_concurrent_submits_of_the_same_reports_through_two_replicas_create_each_once(pg_schema, failure):
    from takeover.queue_store import SCHEMA, QueueStore

    stores = [QueueStore(db=pg_schema.open(SCHEMA)) for _ in range(2)]
    reports = [synthetic(failure, i) for i in range(60)]
    acks: list = []
    lock = threading.Lock()

    def submit(store, order):
        for r in order:
            ack = store.submit(r)
            with lock:
                acks.append(ack)

    threads = [threading.Thread(target=submit, args=(stores[i % 2], reports if i % 2 else reports[::-1]))
               for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        assert len(acks) == 240 and sum(a.created for a in acks) == 60
        assert sorted({a.item_id for a in acks if a.created}) == sorted(r.episode_id for r in reports)
        assert len(stores[0].ls(limit=1000)) == 60
        hist = stores[1].show(reports[0].episode_id).history
        assert [h["state"] for h in hist] == ["pending"]  # one submitted event, however many retries
    finally:
        for s in stores:
            s.close()


def test_concurrent_publishers_in_two_replicas_get_gap_free_versions(pg_schema, tmp_path):
    from registry.store import SCHEMA, RegistryStore

    stores = [RegistryStore(tmp_path / "registry", db=pg_schema.open(SCHEMA)) for _ in range(2)]
    got: list[int] = []
    lock = threading.Lock()

    def publish_from(i: int) -> None:
        rec = publish(stores[i % 2], i)
        with lock:
            got.append(rec.number)

    threads = [threading.Thread(target=publish_from, args=(i,)) for i in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        assert sorted(got) == list(range(1, 13))
        winners, losers = [], []

        def move(i: int) -> None:  # every replica races to create the alias: one wins
            from corevla.registry_api import AliasConflictError

            try:
                stores[i % 2].set_alias("staging", f"v{i + 1}", expect="none")
                winners.append(i)
            except AliasConflictError:
                losers.append(i)

        threads = [threading.Thread(target=move, args=(i,)) for i in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert len(winners) == 1 and len(losers) == 7
        assert len(stores[0].alias_history("staging")) == 1
        assert stores[1].resolve("@staging").number == winners[0] + 1
    finally:
        for s in stores:
            s.close()


# -- the project on the scale-out backends, by configuration alone --------------------------------
def _sets(pg_schema, s3=None) -> list[str]:
    kv = ["queue.backend=postgres", f"queue.postgres.url={pg_schema.url}", f"queue.postgres.db_schema={pg_schema.name}",
          "registry.backend=postgres", f"registry.postgres.url={pg_schema.url}",
          f"registry.postgres.db_schema={pg_schema.name}_r"]
    if s3 is not None:
        kv += ["registry.blobs=s3", f"registry.s3.bucket={s3.bucket}", f"registry.s3.endpoint_url={s3.endpoint_url}"]
    return [x for item in kv for x in ("--set", item)]


def test_collect_only_on_postgres(pg_schema, cli, tmp_path):
    """`corevla run --collect-only` with the queue on PostgreSQL: the actors' failures land in the
    database, the oracle answers them there; the workdir holds no queue file."""
    from corevla.sql import drop_schema

    sets = _sets(pg_schema)
    try:
        assert cli("db", "migrate", *sets).returncode == 0
        res = cli("run", "--collect-only", "--actors", "1", "--episodes", "2", "--set", "scenarios.mix={cut-in: 1}",
                  "--workdir", tmp_path / "wd", *sets, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
        assert f"PostgreSQL schema {pg_schema.name}" in squash(res.stdout)
        ls = cli("queue", "ls", "--json", "--workdir", tmp_path / "wd", *sets)
        items = json.loads(ls.stdout)
        assert len(items) == 2 and {i["state"] for i in items} == {"answered"} and {i["family"] for i in items} == {"cut-in"}
        assert not (tmp_path / "wd" / "queue" / "queue.db").exists()
    finally:
        drop_schema(pg_schema.url, f"{pg_schema.name}_r")


@pytest.mark.slow
def test_the_loop_on_postgres_and_s3(pg_schema, cli, tmp_path):
    """The whole loop (bootstrap pre-stage, collection, a DPO round, the gate) with the queue and
    the registry on PostgreSQL and the blobs in an S3 bucket (about 4 minutes here)."""
    from corevla.sql import drop_schema
    from tests.s3_server import S3Server, moto_missing

    if moto_missing():
        pytest.skip(moto_missing())
    with S3Server() as s3:
        sets = _sets(pg_schema, s3)
        try:
            assert cli("db", "migrate", *sets, env=s3.env).returncode == 0
            res = cli("run", "--config", REPO_CONFIG, "--workdir", tmp_path / "wd", *sets, env=s3.env, timeout=900)
            assert res.returncode == 0, res.stderr[-2000:]
            assert "round 1: done" in res.stdout
            ls = json.loads(cli("registry", "ls", "--json", "--workdir", tmp_path / "wd", *sets, env=s3.env).stdout)
            assert [v["number"] for v in ls["versions"]] == [1, 2]
            assert ls["aliases"]["policy@champion"] in ("policy@v1", "policy@v2")  # promoted or not, by the gate
            verify = cli("registry", "verify", "--workdir", tmp_path / "wd", *sets, env=s3.env)
            assert verify.returncode == 0 and "verify: ok" in verify.stdout
            assert s3.client().list_objects_v2(Bucket=s3.bucket)["KeyCount"] == 4  # 2 versions × (weights, sidecar)
            assert not (tmp_path / "wd" / "registry" / "blobs").exists()
        finally:
            drop_schema(pg_schema.url, f"{pg_schema.name}_r")

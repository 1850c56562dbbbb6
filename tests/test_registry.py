"""The registry: one contract suite run against the local store and the zenoh service,
plus concurrency, integrity, retention and bad-input tests on real files and sessions."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from corevla.policy.checkpoint import save_checkpoint, weights_bytes
from corevla.policy.network import PolicySpec, build_policy
from corevla.errors import BadInputError, CorevlaError, IntegrityError, NotFoundError, ServiceUnavailable
from corevla.registry_api import (
    AliasConflictError,
    AliasMove,
    GateAnnotation,
    ProtectedAliasError,
    SearchQuery,
    VersionDraft,
    load_policy,
    parse_ref,
)
from corevla.registry_client import RemoteRegistry
from corevla.transport import Keys, free_port, open_session
from registry.service import RegistryService
from registry.store import RegistryStore, export_version, read_checkpoint_dir
from tests import s3_server as s3fix
from tests.conftest import REPO, squash

s3_server, s3_env = s3fix.s3_server, s3fix.s3_env  # the fixtures, for this module

SPEC = PolicySpec()


def weights(seed: int) -> bytes:
    return weights_bytes(build_policy(SPEC, seed=seed))


def spec_doc() -> dict:
    return SPEC.model_dump(mode="json")


class Service:
    """A registry service on a loopback router, and a client session beside it."""

    def __init__(self, root: Path, **client_kw) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.keys = Keys("corevla", f"t{free_port()}")
        self.store = RegistryStore(root)
        self.server = open_session("router", listen=[self.endpoint])
        self.svc = RegistryService(self.store, self.server, self.keys)
        self.client_session = open_session("client", connect=[self.endpoint])
        self.client = RemoteRegistry(self.client_session, self.keys, timeout=10.0, **client_kw)
        deadline = time.time() + 10
        while True:  # the client's link to the router comes up asynchronously
            try:
                self.client.ping()
                break
            except ServiceUnavailable:
                if time.time() > deadline:
                    raise
                time.sleep(0.05)

    def close(self) -> None:
        self.client.close()
        self.client_session.close()
        self.svc.close()
        self.server.close()
        self.store.close()


@pytest.fixture
def service(tmp_path):
    s = Service(tmp_path / "registry")
    yield s
    s.close()


@pytest.fixture(params=["local", "zenoh", "postgres-s3"])
def reg(request, tmp_path):
    """The same contract, against the local store, the zenoh client of the service, and the store
    on PostgreSQL (a fresh schema of the test server) with its blobs in an S3 bucket (a local
    S3-compatible server)."""
    if request.param == "local":
        store = RegistryStore(tmp_path / "registry")
        yield store
        store.close()
    elif request.param == "postgres-s3":
        from registry.s3 import S3BlobStore
        from registry.store import SCHEMA

        db = request.getfixturevalue("pg_schema").open(SCHEMA)
        s3 = request.getfixturevalue("s3_env")
        blobs = S3BlobStore(s3.bucket, prefix=f"t{free_port()}/", endpoint_url=s3.endpoint_url,
                            staging=tmp_path / "staging")
        store = RegistryStore(tmp_path / "registry", db=db, blobs=blobs)
        yield store
        store.close()
    else:
        s = Service(tmp_path / "registry")
        yield s.client
        s.close()


def publish(r, seed: int, **draft) -> object:
    return r.publish(weights(seed), spec_doc(), VersionDraft(**draft))


# -- references -----------------------------------------------------------------------------
@pytest.mark.parametrize("text, expected", [
    ("7", ("policy", 7, None, None)), ("v7", ("policy", 7, None, None)),
    ("@champion", ("policy", None, "champion", None)), ("other@candidate", ("other", None, "candidate", None)),
    ("other@v3", ("other", 3, None, None)), ("sha256:ABCD12", ("policy", None, None, "abcd12")),
])
def test_parse_ref(text, expected):
    r = parse_ref(text)
    assert (r.name, r.number, r.alias, r.sha_prefix) == expected


@pytest.mark.parametrize("text", ["", "x7", "@", "sha256:zz", "sha256:ab", "Bad Name@v1", "a@B!"])
def test_parse_ref_refuses_garbage(text):
    with pytest.raises(BadInputError):
        parse_ref(text)


# -- the contract, on both backends ---------------------------------------------------------
def test_publish_resolve_and_load(reg):
    v1 = publish(reg, 0, producer="pretrain", metrics={"success": 0.9}, tags={"stage": "pre"},
                 data_manifest={"demonstrations": {"episodes": 10}}, hyperparams={"lr": 1e-3})
    v2 = publish(reg, 1, producer="dpo", round=1, parents=["v1"], metrics={"success": 0.95})
    assert (v1.label, v2.label) == ("policy@v1", "policy@v2")
    assert v2.parents == ["policy@v1"] and v2.round == 1 and v2.producer == "dpo"
    assert v1.code_version and v1.created_at <= v2.created_at
    for ref in ("1", "v1", "policy@v1", f"sha256:{v1.weights_sha256[:10]}"):
        assert reg.resolve(ref).label == "policy@v1", ref
    net, rec = load_policy(reg, "v2")
    assert rec == reg.resolve("v2")
    reference = build_policy(SPEC, seed=1).state_dict()
    assert all((net.state_dict()[k] == t).all() for k, t in reference.items())
    assert [r.label for r in reg.versions()] == ["policy@v1", "policy@v2"]


def test_publish_refuses_weights_that_do_not_fit_the_spec(reg):
    other = weights_bytes(build_policy(PolicySpec(hidden=32), seed=0))
    with pytest.raises(BadInputError, match="do not match the spec"):
        reg.publish(other, spec_doc(), VersionDraft())
    with pytest.raises(BadInputError, match="spec"):
        reg.publish(weights(0), {"arch": "nope"}, VersionDraft())
    assert reg.versions() == []


def test_unknown_reference_lists_the_closest(reg):
    publish(reg, 0)
    publish(reg, 1)
    reg.set_alias("champion", "v1", by="test")
    with pytest.raises(NotFoundError) as info:
        reg.resolve("v12")
    assert "policy@v1" in str(info.value) and "policy@v2" in str(info.value)
    with pytest.raises(NotFoundError, match="did you mean policy@champion"):
        reg.resolve("@champoin")
    with pytest.raises(NotFoundError):
        reg.resolve("sha256:00000000")


def test_alias_compare_and_set(reg):
    for seed in range(3):
        publish(reg, seed)
    first = reg.set_alias("candidate", "v1", expect="none", by="a", why="first")
    assert first.from_version is None and first.to_version == "policy@v1"
    with pytest.raises(AliasConflictError) as info:  # an existing alias moves only with expect
        reg.set_alias("candidate", "v2", by="b")
    assert info.value.current == "policy@v1"
    move = reg.set_alias("candidate", "v2", expect="v1", by="b", why="better")
    assert (move.from_version, move.to_version) == ("policy@v1", "policy@v2")
    with pytest.raises(AliasConflictError) as info:  # a stale expect is a conflict, not an overwrite
        reg.set_alias("candidate", "v3", expect="v1", by="c")
    assert info.value.current == "policy@v2" and info.value.exit_code == 4
    with pytest.raises(AliasConflictError):
        reg.set_alias("candidate", "v3", expect="none")
    assert reg.aliases() == {"policy@candidate": "policy@v2"}
    again = reg.set_alias("candidate", "v2", expect="v1")  # a retried request is a no-op
    assert again.seq == move.seq


def test_champion_is_protected(reg):
    for seed in range(3):
        publish(reg, seed)
    reg.set_alias("champion", "v1", by="learner", why="first version")  # setting it the first time is free
    with pytest.raises(ProtectedAliasError, match="protected"):
        reg.set_alias("champion", "v2", expect="v1")
    with pytest.raises(ProtectedAliasError, match="gate verdict"):
        reg.set_alias("champion", "v2", expect="v1", via_promotion=True)
    reg.annotate_gate("v2", GateAnnotation(verdict="promote", report="gate/v2.json", at=time.time()))
    promoted = reg.set_alias("champion", "v2", expect="v1", via_promotion=True, by="orchestrator", why="gate passed")
    assert promoted.via_promotion and not promoted.forced
    forced = reg.set_alias("champion", "v3", force=True, by="alice", why="hotfix")
    assert forced.forced and forced.from_version == "policy@v2"
    assert reg.resolve("@champion").label == "policy@v3"
    assert reg.resolve("v2").gate.verdict == "promote"


def test_alias_history_answers_champion_at_time_t(reg):
    for seed in range(3):
        publish(reg, seed)
    t0 = time.time()
    time.sleep(0.02)
    reg.set_alias("champion", "v1", by="learner")
    time.sleep(0.02)
    t1 = time.time()
    time.sleep(0.02)
    reg.set_alias("champion", "v2", expect="v1", force=True, by="ops", why="test")
    time.sleep(0.02)
    t2 = time.time()
    time.sleep(0.02)
    reg.set_alias("champion", "v3", expect="v2", force=True, by="ops", why="test")
    history = reg.alias_history("champion")
    assert [(m.from_version, m.to_version) for m in history] == [
        (None, "policy@v1"), ("policy@v1", "policy@v2"), ("policy@v2", "policy@v3")]
    assert [m.by for m in history] == ["learner", "ops", "ops"]
    assert reg.alias_at("champion", t0) is None
    assert reg.alias_at("champion", t1).label == "policy@v1"
    assert reg.alias_at("champion", t2).label == "policy@v2"
    assert reg.alias_at("champion", time.time()).label == "policy@v3"


def test_lineage_search_and_diff(reg):
    publish(reg, 0, producer="pretrain", metrics={"success": 0.80}, tags={"stage": "pre"})
    publish(reg, 1, producer="dpo", round=1, parents=["v1"], metrics={"success": 0.90}, hyperparams={"beta": 0.1})
    publish(reg, 2, producer="bc", round=1, parents=["v1"], metrics={"success": 0.85})
    publish(reg, 3, producer="dpo", round=2, parents=["v2"], metrics={"success": 0.95}, hyperparams={"beta": 0.2},
            tags={"stage": "refine"})
    lin = reg.lineage("v2")
    assert lin.ancestors == ["policy@v1"] and lin.descendants == ["policy@v4"]
    assert reg.lineage("v4").ancestors == ["policy@v2", "policy@v1"]
    assert set(reg.lineage("v1").descendants) == {"policy@v2", "policy@v3", "policy@v4"}
    labels = lambda q: [r.label for r in reg.search(q)]  # noqa: E731
    assert labels(SearchQuery(producer="dpo")) == ["policy@v2", "policy@v4"]
    assert labels(SearchQuery(metrics=["success>=0.9"])) == ["policy@v2", "policy@v4"]
    assert labels(SearchQuery(metrics=["success>0.82", "success<0.92"])) == ["policy@v2", "policy@v3"]
    assert labels(SearchQuery(tags={"stage": "refine"})) == ["policy@v4"]
    v3_time = reg.resolve("v3").created_at
    assert labels(SearchQuery(since=v3_time)) == ["policy@v3", "policy@v4"]
    assert labels(SearchQuery(until=v3_time, producer="dpo")) == ["policy@v2"]
    with pytest.raises(BadInputError, match="expected NAME OP NUMBER"):
        reg.search(SearchQuery(metrics=["success ~ 3"]))
    d = reg.diff("v2", "v4")
    assert d["hyperparams"] == {"beta": {"a": 0.1, "b": 0.2}}
    assert d["metrics"]["success"]["delta"] == pytest.approx(0.05)
    assert d["tags"] == {"stage": {"a": None, "b": "refine"}}


class StoredBlob:
    """The stored bytes of one blob behind the registry's back: a file under the local store, or
    the object in the S3 bucket."""

    def __init__(self, reg, tmp_path: Path, sha: str) -> None:
        blobs = getattr(reg, "blobs", None)
        self.s3 = blobs if blobs is not None and hasattr(blobs, "client") else None
        self.path = tmp_path / "registry" / "blobs" / "sha256" / sha[:2] / sha
        self.sha = sha

    def read_bytes(self) -> bytes:
        if self.s3 is None:
            return self.path.read_bytes()
        return self.s3.client.get_object(Bucket=self.s3.bucket, Key=self.s3.key(self.sha))["Body"].read()

    def write_bytes(self, data: bytes) -> None:
        if self.s3 is None:
            self.path.write_bytes(data)
        else:  # a plain overwrite, as a faulty disk or a careless hand would do it
            self.s3.client.put_object(Bucket=self.s3.bucket, Key=self.s3.key(self.sha), Body=data)

    def unlink(self) -> None:
        if self.s3 is None:
            self.path.unlink()
        else:
            self.s3.client.delete_object(Bucket=self.s3.bucket, Key=self.s3.key(self.sha))


def test_flipped_byte_is_caught_by_load_and_verify(reg, tmp_path):
    rec = publish(reg, 0)
    assert reg.verify().ok
    blob = StoredBlob(reg, tmp_path, rec.weights_sha256)
    data = bytearray(blob.read_bytes())
    data[len(data) // 2] ^= 0x01
    blob.write_bytes(bytes(data))
    with pytest.raises(IntegrityError) as info:
        load_policy(reg, "v1")
    assert "policy@v1" in str(info.value) and rec.weights_sha256 in str(info.value)
    assert info.value.expected == rec.weights_sha256 and info.value.found not in ("", rec.weights_sha256)
    report = reg.verify()
    assert not report.ok and len(report.problems) == 1
    assert "policy@v1 weights" in report.problems[0] and "corrupt" in report.problems[0]
    blob.unlink()
    assert "missing" in reg.verify().problems[0]


def test_gc_keeps_alias_targets_and_their_ancestors(reg):
    for seed in range(5):  # v1 <- v2 <- v3 (champion); v4 and v5 (candidate) are side branches
        publish(reg, seed, parents=[] if seed == 0 else ([f"v{seed}"] if seed < 3 else ["v1"]))
    reg.set_alias("champion", "v3")
    reg.set_alias("candidate", "v5")
    dry = reg.gc(dry_run=True, keep_days=0)
    assert dry.dry_run and dry.pruned == ["policy@v4"] and len(dry.blobs_removed) == 2
    assert reg.verify().ok and reg.resolve("v4").pruned_at is None
    assert reg.gc(dry_run=True, keep_days=30).pruned == []  # everything is recent
    done = reg.gc(dry_run=False, keep_days=0)
    assert done.pruned == ["policy@v4"] and done.bytes_freed > 0
    assert set(done.kept) == {"policy@v1", "policy@v2", "policy@v3", "policy@v5"}
    for ref in ("v1", "v2", "v3", "v5"):
        load_policy(reg, ref)
    assert reg.resolve("v4").pruned_at is not None  # the record and its lineage stay
    with pytest.raises(CorevlaError, match="garbage-collected"):
        load_policy(reg, "v4")
    assert reg.verify().ok


def test_export_and_import_round_trip(reg, tmp_path):
    rec = publish(reg, 0, producer="pretrain", metrics={"success": 0.9})
    out = export_version(reg, "v1", tmp_path / "exported")
    w, spec, meta, version = read_checkpoint_dir(out)
    assert version["number"] == 1 and meta["producer"] == "pretrain"
    from corevla.policy.checkpoint import load_checkpoint

    net, _ = load_checkpoint(out)  # an export is an ordinary checkpoint folder
    assert net.spec == SPEC
    again = reg.publish(w, spec, VersionDraft(producer="import", tags={"imported_from": rec.label}))
    assert again.weights_sha256 == rec.weights_sha256 and again.number == 2
    with pytest.raises(BadInputError, match="not empty"):
        export_version(reg, "v1", out)


# -- zenoh-only -----------------------------------------------------------------------------
def test_subscriber_sees_alias_move_events(service):
    seen: list[AliasMove] = []
    got = threading.Event()
    watcher_session = open_session("client", connect=[service.endpoint])
    try:
        watcher = RemoteRegistry(watcher_session, service.keys)
        watcher.on_alias_move(lambda m: (seen.append(m), got.set()), alias="champion")
        time.sleep(0.5)  # let the subscription propagate
        publish(service.client, 0)
        service.client.set_alias("champion", "v1", why="first")
        assert got.wait(10), "no alias event arrived"
        assert seen[0].alias == "champion" and seen[0].to_version == "policy@v1" and seen[0].why == "first"
        watcher.close()
    finally:
        watcher_session.close()


def test_service_survives_malformed_queries(service):
    s, keys = service.client_session, service.keys

    def err_of(selector, payload=None):
        replies = list(s.get(selector, payload=payload, timeout=5))
        assert len(replies) == 1 and replies[0].err is not None, selector
        return json.loads(replies[0].err.payload.to_bytes())

    assert err_of(keys.registry.rpc("resolve"), b"\xff not json")["type"] == "bad_request"
    assert err_of(keys.registry.rpc("resolve"), b"[1, 2]")["type"] == "bad_request"
    assert err_of(keys.registry.rpc("resolve"), b'{"ref": 5}')["type"] == "bad_request"
    assert err_of(keys.registry.rpc("resolve"), b'{"ref": "v99"}')["type"] == "not_found"
    assert "known:" in err_of(keys.registry.rpc("frobnicate"), b"{}")["message"]
    assert err_of(keys.registry.rpc("search"), b'{"limit": "many"}')["type"] == "bad_request"
    assert err_of(keys.registry.rpc("publish"), b'{"sha256": "00", "size": 1}')["type"] == "bad_request"
    assert err_of(keys.registry.endpoint("blob", "nothex"))["type"] == "bad_request"
    assert err_of(keys.registry.endpoint("blob", "0" * 64))["type"] == "not_found"
    assert err_of(keys.registry.endpoint("upload", "0" * 64) + "?offset=5;size=2", b"abc")["type"] == "bad_request"
    assert err_of(keys.registry.endpoint("blob", "0" * 64) + "?offset=x")["type"] == "bad_request"
    rec = publish(service.client, 0)  # and it still serves
    assert service.client.resolve("v1") == rec


def test_a_publish_whose_upload_the_service_lost_uploads_again(service):
    """An upload is staged by the replica that received it; when another answers the publish (the
    first died), the client uploads again, once."""
    import hashlib

    real, calls = service.client.upload, []

    def lost_once(data: bytes) -> str:
        calls.append(len(data))
        return hashlib.sha256(data).hexdigest() if len(calls) == 1 else real(data)  # the first reached no one

    service.client.upload = lost_once
    rec = publish(service.client, 3)
    assert len(calls) == 2 and service.store.blob(rec.weights_sha256) == weights(3)


def test_large_blob_moves_in_chunks(tmp_path):
    s = Service(tmp_path / "registry", chunk_bytes=64 * 1024, window=4)
    try:
        big = PolicySpec(embed_dim=256, hidden=512)
        data = weights_bytes(build_policy(big, seed=0))
        assert len(data) > 10 * 64 * 1024
        rec = s.client.publish(data, big.model_dump(mode="json"), VersionDraft(name="big"))
        assert s.store.blob(rec.weights_sha256) == data
        assert s.client.blob(rec.weights_sha256) == data
        net, _ = load_policy(s.client, "big@v1")
        assert net.spec == big
    finally:
        s.close()


# -- concurrency ----------------------------------------------------------------------------
PUBLISHER = textwrap.dedent("""
    import sys, json
    from corevla.policy.checkpoint import weights_bytes
    from corevla.policy.network import PolicySpec, build_policy
    from corevla.registry_api import VersionDraft
    mode, where, tag, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    if mode == "local":
        from registry.store import RegistryStore
        reg = RegistryStore(where)
    else:
        import time
        from corevla.registry_client import RemoteRegistry
        from corevla.transport import Keys, open_session
        session = open_session("client", connect=[where])
        reg = RemoteRegistry(session, Keys("corevla", sys.argv[5]))
        for _ in range(100):
            try:
                reg.ping(); break
            except Exception:
                time.sleep(0.05)
    spec = PolicySpec(embed_dim=8, heads=2, hidden=8)
    numbers = []
    for i in range(n):
        w = weights_bytes(build_policy(spec, seed=hash((tag, i)) % 10000))
        rec = reg.publish(w, spec.model_dump(mode="json"), VersionDraft(producer="bc", tags={"writer": tag}))
        numbers.append(rec.number)
    print(json.dumps(numbers))
""")


def _run_publishers(args_a: list[str], args_b: list[str]) -> list[list[int]]:
    procs = [subprocess.Popen([sys.executable, "-c", PUBLISHER, *args], cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for args in (args_a, args_b)]
    results = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=300)
        assert p.returncode == 0, stderr
        results.append(json.loads(stdout.strip().splitlines()[-1]))
    return results


def test_two_processes_publish_concurrently_to_one_store(tmp_path):
    root = tmp_path / "registry"
    RegistryStore(root).close()
    n = 25
    a, b = _run_publishers(["local", str(root), "a", str(n)], ["local", str(root), "b", str(n)])
    assert sorted(a + b) == list(range(1, 2 * n + 1))  # distinct and gap-free
    assert a == sorted(a) and b == sorted(b)
    with RegistryStore(root) as store:
        records = store.versions()
        assert [r.number for r in records] == list(range(1, 2 * n + 1))
        assert {r.number for r in records if r.tags["writer"] == "a"} == set(a)
        assert store.verify().ok


def test_two_processes_publish_concurrently_over_zenoh(service):
    n = 15
    common = [service.endpoint]
    a, b = _run_publishers(["zenoh", *common, "a", str(n), service.keys.run],
                           ["zenoh", *common, "b", str(n), service.keys.run])
    assert sorted(a + b) == list(range(1, 2 * n + 1))
    assert service.store.verify().ok


# -- the store's files ----------------------------------------------------------------------
def test_truncated_or_foreign_database_is_an_error(tmp_path):
    root = tmp_path / "registry"
    with RegistryStore(root) as store:
        store.publish(weights(0), spec_doc(), VersionDraft())
    db = root / "registry.db"
    assert not (root / "registry.db-wal").exists()  # closed cleanly: everything is in the main file
    original = db.read_bytes()
    db.write_bytes(original[: len(original) // 3])
    with pytest.raises(IntegrityError, match="registry.db"):
        RegistryStore(root)
    db.write_bytes(b"this is not sqlite at all" * 100)
    with pytest.raises(IntegrityError, match="not a usable corevla registry database"):
        RegistryStore(root)
    db.unlink()
    foreign = sqlite3.connect(db)
    foreign.execute("CREATE TABLE stuff (x)")
    foreign.commit()
    foreign.close()
    with pytest.raises(IntegrityError, match="not a registry"):
        RegistryStore(root)
    db.unlink()
    with pytest.raises(IntegrityError, match="database is missing but 2 blob"):
        RegistryStore(root)  # blobs without their database: never a silently empty registry


def test_versions_are_immutable_in_the_database(tmp_path):
    with RegistryStore(tmp_path / "registry") as store:
        store.publish(weights(0), spec_doc(), VersionDraft())
        store.set_alias("champion", "v1")
    conn = sqlite3.connect(tmp_path / "registry" / "registry.db")
    for sql in ("UPDATE versions SET producer='x'", "DELETE FROM versions", "DELETE FROM alias_history"):
        with pytest.raises(sqlite3.DatabaseError, match="immutable|append-only"):
            conn.execute(sql)
    conn.close()


def test_store_refuses_to_create_when_told_not_to(tmp_path):
    with pytest.raises(NotFoundError, match="no registry here"):
        RegistryStore(tmp_path / "nothing", create=False)


# -- the CLI --------------------------------------------------------------------------------
REGISTRY_COMMANDS = ["ls", "show", "lineage", "search", "diff", "alias", "at", "verify", "gc", "publish", "export",
                     "import", "serve"]


def test_registry_help_documents_every_command(cli):
    """The group's help through the installed command; each command's own help in-process (the
    same typer app, without a process start per command)."""
    from typer.testing import CliRunner

    from cli import app

    r = cli("registry", "--help")
    assert r.returncode == 0
    for cmd in REGISTRY_COMMANDS:
        assert f" {cmd} " in squash(r.stdout), cmd
    for sub in (*REGISTRY_COMMANDS, "alias set", "alias history"):
        h = CliRunner().invoke(app, ["registry", *sub.split(), "--help"], env={"COLUMNS": "200", "NO_COLOR": "1"})
        assert h.exit_code == 0 and "Usage" in h.output, sub


def test_registry_cli_local_store(cli, tmp_path):
    save_checkpoint(tmp_path / "ck1", build_policy(SPEC, seed=0))
    save_checkpoint(tmp_path / "ck2", build_policy(SPEC, seed=1))
    wd = ["--workdir", str(tmp_path / "wd")]
    r = cli("registry", "publish", tmp_path / "ck1" / "weights.safetensors", "--producer", "pretrain",
            "--alias", "champion", "--json", *wd)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["number"] == 1
    r = cli("registry", "publish", tmp_path / "ck2" / "weights.safetensors", "--producer", "dpo", "--parent", "v1",
            "--tag", "round=1", *wd)
    assert r.returncode == 0 and "policy@v2" in r.stdout, r.stderr
    conflict = cli("registry", "alias", "set", "candidate", "v2", "--expect", "v1", *wd)
    assert conflict.returncode == 4 and "points to nothing" in squash(conflict.stderr)
    protected = cli("registry", "alias", "set", "champion", "v2", "--expect", "v1", *wd)
    assert protected.returncode == 6 and "protected" in protected.stderr
    forced = cli("registry", "alias", "set", "champion", "v2", "--expect", "v1", "--force", "--why", "test", *wd)
    assert forced.returncode == 0 and "forced" in forced.stdout
    hist = json.loads(cli("registry", "alias", "history", "champion", "--json", *wd).stdout)
    assert [h["to_version"] for h in hist] == ["policy@v1", "policy@v2"] and hist[1]["forced"]
    at = json.loads(cli("registry", "at", "champion", str(hist[0]["at"]), "--json", *wd).stdout)
    assert at["version"] == "policy@v1"
    lin = json.loads(cli("registry", "lineage", "v2", "--json", *wd).stdout)
    assert lin["ancestors"] == ["policy@v1"]
    found = json.loads(cli("registry", "search", "--tag", "round=1", "--json", *wd).stdout)
    assert [f["number"] for f in found] == [2]
    unknown = cli("registry", "show", "v9", *wd)
    assert unknown.returncode == 2 and "did you mean" in unknown.stderr and "Traceback" not in unknown.stderr
    assert cli("registry", "export", "@champion", tmp_path / "exp", *wd).returncode == 0
    imp = cli("registry", "import", tmp_path / "exp", "--json", *wd)
    assert imp.returncode == 0 and json.loads(imp.stdout)["tags"]["imported_from"] == "policy@v2"
    store = tmp_path / "wd" / "registry" / "blobs" / "sha256"
    blob = next(p for p in store.glob("*/*") if p.stat().st_size > 10000)
    blob.write_bytes(b"\0" + blob.read_bytes()[1:])
    bad = cli("registry", "verify", *wd)
    assert bad.returncode == 5 and "corrupt" in bad.stdout
    dry = json.loads(cli("registry", "gc", "--dry-run", "--keep-days", "0", "--json", *wd).stdout)
    assert dry["dry_run"] and "policy@v2" in dry["kept"]


def test_registry_cli_against_a_running_service(cli, cli_popen, tmp_path):
    port = free_port()
    wd = ["--workdir", str(tmp_path / "wd")]
    srv = cli_popen("registry", "serve", "--listen", f"tcp/127.0.0.1:{port}", *wd)
    deadline = time.time() + 60
    save_checkpoint(tmp_path / "ck", build_policy(SPEC, seed=0))
    while True:
        r = cli("registry", "ls", "--json", "--connect", f"tcp/127.0.0.1:{port}", "--set", "registry.timeout=2")
        if r.returncode == 0 or time.time() > deadline:
            break
        time.sleep(0.5)
    assert r.returncode == 0, r.stderr
    conn = ["--connect", f"tcp/127.0.0.1:{port}"]
    r = cli("registry", "publish", tmp_path / "ck" / "weights.safetensors", "--json", *conn)
    assert r.returncode == 0, r.stderr
    assert json.loads(cli("registry", "show", "v1", "--json", *conn).stdout)["number"] == 1
    conflict = cli("registry", "alias", "set", "candidate", "v1", "--expect", "v1", *conn)
    assert conflict.returncode == 4
    # The service's store is the one in its workdir.
    with RegistryStore(tmp_path / "wd" / "registry") as store:
        assert [v.label for v in store.versions()] == ["policy@v1"]
    srv.terminate()
    srv.wait(timeout=20)
    assert srv.returncode == 0, srv.stderr.read()


# -- actors follow the champion -------------------------------------------------------------
def test_actor_hot_swaps_when_the_champion_moves(service, cli_popen):
    from corevla.schemas import EpisodeSummary, decode

    publish(service.client, 0)
    publish(service.client, 1)
    service.client.set_alias("champion", "v1")
    seen: list[str] = []
    watcher = open_session("client", connect=[service.endpoint])
    sub = watcher.declare_subscriber(service.keys.episode(), lambda s: seen.append(
        decode(s.payload.to_bytes(), EpisodeSummary).policy_version))
    try:
        actor = cli_popen("actor", "--connect", service.endpoint, "--episodes", "400",
                          "--set", f"run.name={service.keys.run}", "--set", "actor.policy=registry:@champion",
                          "--set", "actor.record=false", "--set", "actor.max_steps=2",
                          "--set", "scenarios.mix={highway-dense: 1}")
        deadline = time.time() + 120
        while not seen and time.time() < deadline and actor.poll() is None:
            time.sleep(0.1)
        assert seen and seen[0] == "policy@v1", (seen, actor.poll())
        service.client.set_alias("champion", "v2", expect="v1", force=True, why="hot-swap test")
        while "policy@v2" not in seen and time.time() < deadline and actor.poll() is None:
            time.sleep(0.1)
        versions = list(seen)
        assert "policy@v2" in versions, (versions[-5:], actor.poll())
        first_v2 = versions.index("policy@v2")
        assert set(versions[:first_v2]) == {"policy@v1"} and set(versions[first_v2:]) == {"policy@v2"}
        actor.kill()
    finally:
        sub.undeclare()
        watcher.close()

"""Hostile input: a crafted pickle, a decompression bomb and an oversized payload, sent to every
decoder of bytes from outside. Each is refused with a clear error, nothing is ever unpickled
(the pickle would create a marker file), and every service still answers ``ping`` afterwards.

The services are the real ones (queue, registry, learner) on a loopback router; the file
decoders are their public loaders on real files.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import pickle
import queue
import re
import time
from pathlib import Path

import pytest
import torch
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.records import Chunk, Header

from corevla.config import MAX_CONFIG_BYTES, CorevlaConfig, load_config
from corevla.episode.recording import (MAX_CHUNK_BYTES, MAX_RECORDING_BYTES, EpisodeRecorder, RecordingError,
                                       read_episode)
from corevla.errors import BadInputError, ConfigError, CorevlaError, IntegrityError, ReplayError, ServiceUnavailable, WireError
from corevla.policy.checkpoint import (MAX_SAFETENSORS_HEADER_BYTES, MAX_SIDECAR_BYTES, MAX_WEIGHTS_BYTES, SIDECAR_FILE,
                                       WEIGHTS_FILE, load_checkpoint, save_checkpoint)
from corevla.policy.network import PolicySpec, build_policy
from corevla.registry_client import blob_size
from corevla.replay_source import MAX_KEY_FILE_BYTES, load_replay_source
from corevla.rpc import MAX_REQUEST_BYTES
from corevla.transport import Keys, free_port, open_session
from learner.rounds import MAX_TAKEOVERS_FILE_BYTES, read_takeovers
from learner.worker import LearnerWorker
from orchestrator.launch import MAX_HEARTBEAT_BYTES, RunReport, _drain, decode_heartbeat
from registry.service import MAX_CHUNK_BYTES as MAX_UPLOAD_CHUNK_BYTES
from registry.service import RegistryService
from registry.store import RegistryStore
from takeover.queue_store import QueueStore
from takeover.service import QueueService
from tests import wire_docs
from tests.conftest import REPO

GIB = 1 << 30


class Evil:
    """Unpickling this creates the file ``path`` (``open(path, "w")``): proof that something unpickled."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.fixture(scope="module")
def marker(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("hostile") / "unpickled"


@pytest.fixture(scope="module")
def evil(marker, tmp_path_factory) -> bytes:
    """The crafted pickle; shown to be live: unpickling its twin creates the twin's marker."""
    proof = tmp_path_factory.mktemp("proof") / "unpickled"
    pickle.loads(pickle.dumps(Evil(proof))).close()
    assert proof.exists()
    return pickle.dumps(Evil(marker))


@pytest.fixture(scope="module")
def bombs() -> dict[str, bytes]:
    """About 1 GiB of zeros, compressed a MiB at a time (cheap to build, never inflated here)."""
    member = gzip.compress(bytes(1 << 20), 9)
    assert len(gzip.decompress(member)) == 1 << 20
    gz = member * 1024  # concatenated gzip members inflate to their concatenation: 1 GiB
    z = zstandard.ZstdCompressor(level=1).compressobj(size=GIB)
    zero = bytes(1 << 20)
    zs = b"".join([*(z.compress(zero) for _ in range(1024)), z.flush()])
    assert zstandard.get_frame_parameters(zs).content_size == GIB  # one frame announcing 1 GiB
    assert len(gz) < 2 << 20 and len(zs) < 1 << 20
    return {"gzip": gz, "zstd": zs}


def _unpickled(marker: Path) -> bool:
    return marker.exists()


# -- the services over zenoh -------------------------------------------------------------------
class Services:
    """The queue, registry and learner services on one loopback router, and a client session."""

    def __init__(self, root: Path) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.keys = Keys("corevla", f"h{free_port()}")
        self.server = open_session("router", listen=[self.endpoint])
        self.queue_store = QueueStore(root / "queue.db")
        self.queue = QueueService(self.queue_store, self.server, self.keys, sweep_s=0.5, workers=4)
        self.registry_store = RegistryStore(root / "registry")
        self.registry = RegistryService(self.registry_store, self.server, self.keys)
        cfg = CorevlaConfig().with_workdir(root / "work")
        self.learner = LearnerWorker(cfg, self.queue_store, self.registry_store, auto=False, ident="learner-h")
        self.learner.serve(self.server, self.keys)
        self.session = open_session("client", connect=[self.endpoint])
        self.services = {"queue": (self.keys.queue, self.queue.rpc),
                         "registry": (self.keys.registry, self.registry.rpc),
                         "learner": (self.keys.learner, self.learner.rpc)}
        deadline = time.time() + 20
        for name in self.services:  # the client's link to the router comes up asynchronously
            while self.answer(name, "ping") is None:
                assert time.time() < deadline, f"the {name} service did not answer ping"
                time.sleep(0.05)

    def query(self, key: str, payload: bytes | None = None):
        replies = list(self.session.get(key, payload=payload, timeout=10))
        assert len(replies) == 1, f"{key}: {len(replies)} replies"
        return replies[0]

    def answer(self, service: str, op: str, payload: bytes = b"{}"):
        """The result of an op, or None when there was no reply."""
        replies = list(self.session.get(self.services[service][0].rpc(op), payload=payload, timeout=2))
        if not replies:
            return None
        assert replies[0].ok is not None, replies[0].err.payload.to_bytes()
        return json.loads(replies[0].ok.payload.to_bytes())["result"]

    def error(self, key: str, payload: bytes | None = None) -> dict:
        reply = self.query(key, payload)
        assert reply.ok is None, f"{key}: answered {reply.ok.payload.to_bytes()[:200]!r}, expected an error"
        return json.loads(reply.err.payload.to_bytes())

    def close(self) -> None:
        self.session.close()
        self.learner.close()
        self.registry.close()
        self.queue.close()
        self.server.close()
        self.registry_store.close()
        self.queue_store.close()


@pytest.fixture(scope="module")
def services(tmp_path_factory):
    s = Services(tmp_path_factory.mktemp("services"))
    yield s
    s.close()


def test_the_documents_cover_every_op(services):
    for name, (_, rpc) in services.services.items():
        assert set(rpc.ops) == set(wire_docs.REQUESTS[name]), name


@pytest.mark.parametrize("kind", ["pickle", "gzip", "zstd", "oversized"])
def test_every_op_refuses_hostile_payloads_and_keeps_serving(services, evil, bombs, marker, kind):
    payload = {"pickle": evil, **bombs, "oversized": b'{"x": "' + b"a" * MAX_REQUEST_BYTES + b'"}'}[kind]
    expected = (f"over the {MAX_REQUEST_BYTES}-byte limit" if kind == "oversized"
                else "the payload must be a JSON object of arguments")
    served = 0
    for name, (keys, rpc) in services.services.items():
        for op in rpc.ops:
            err = services.error(keys.rpc(op), payload)
            assert err["type"] == "bad_request" and err["exit_code"] == 2, (name, op, err)
            assert err["message"].startswith(f"op {op}: ") and expected in err["message"], (name, op, err)
            served += 1
        assert services.answer(name, "ping") is not None, f"the {name} service stopped answering"
    assert served == sum(len(r.ops) for _, r in services.services.values()) >= 30
    assert not _unpickled(marker)


def test_unknown_ops_and_endpoints_are_refused(services, evil):
    err = services.error(services.keys.queue.rpc("__reduce__"), evil)
    assert err["type"] == "bad_request" and "unknown op '__reduce__'; known: " in err["message"]
    assert "submit" in err["message"]
    assert services.answer("queue", "ping") is not None


def test_messages_carrying_nan_or_a_path_are_refused(services):
    """A report the queue would store with NaN (read back as null: unreadable) or name a file by."""
    report = wire_docs.failure_report()
    nan = json.dumps({"report": {**report, "severity": 0.5, "trigger_score": float("nan")}}).encode()
    err = services.error(services.keys.queue.rpc("submit"), nan)
    assert err["type"] == "bad_request" and "report.trigger_score: Input should be a finite number" in err["message"]
    bad_id = json.dumps({"report": {**report, "episode_id": "../../escape"}}).encode()
    err = services.error(services.keys.queue.rpc("submit"), bad_id)
    assert err["type"] == "bad_request" and "report.episode_id: String should match pattern" in err["message"]
    answer = {"record": {**wire_docs.takeover_record(), "timings": {"wall_s": float("inf")}}}
    err = services.error(services.keys.queue.rpc("answer"), json.dumps(answer).encode())
    assert err["type"] == "bad_request" and "record.timings.wall_s: Input should be a finite number" in err["message"]
    gate = {"ref": "v1", "gate": {**wire_docs.gate_annotation(), "at": float("nan")}}
    err = services.error(services.keys.registry.rpc("annotate_gate"), json.dumps(gate).encode())
    assert err["type"] == "bad_request" and "gate.at: Input should be a finite number" in err["message"]
    assert services.queue_store.stats().depth.get("pending", 0) == 0  # nothing was stored
    assert services.answer("queue", "ping") is not None


@pytest.mark.parametrize("kind", ["pickle", "gzip", "zstd"])
def test_an_uploaded_blob_is_never_unpickled_nor_inflated(services, evil, bombs, marker, kind):
    """The upload endpoint stores bytes as they come; publishing them parses safetensors only."""
    data = {"pickle": evil, **bombs}[kind]
    sha = hashlib.sha256(data).hexdigest()
    keys = services.keys.registry
    reply = services.query(keys.endpoint("upload", sha) + f"?offset=0;size={len(data)}", data)
    assert reply.ok is not None and json.loads(reply.ok.payload.to_bytes())["received"] == len(data)
    publish = {**wire_docs.request("registry", "publish"), "sha256": sha, "size": len(data),
               "spec": PolicySpec().model_dump(mode="json")}
    publish["draft"]["parents"] = []
    err = services.error(keys.rpc("publish"), json.dumps(publish).encode())
    assert err["type"] == "bad_input", err
    assert re.search(r"the safetensors header declares \d+ bytes; the limit is " f"{MAX_SAFETENSORS_HEADER_BYTES}",
                     err["message"]), err
    assert services.registry_store.versions() == []
    assert not _unpickled(marker)
    assert services.answer("registry", "ping") is not None


def test_raw_endpoints_refuse_oversized_and_malformed_queries(services):
    keys = services.keys.registry
    big = b"\0" * (MAX_UPLOAD_CHUNK_BYTES + 1)
    sha = hashlib.sha256(big).hexdigest()
    err = services.error(keys.endpoint("upload", sha) + f"?offset=0;size={len(big)}", big)
    assert err["type"] == "bad_request"
    assert f"a chunk of {len(big)} bytes is over the {MAX_UPLOAD_CHUNK_BYTES}-byte limit" in err["message"]
    err = services.error(keys.endpoint("upload", sha) + "?offset=0;size=99999999999999", b"x")
    assert err["type"] == "bad_request" and "0 <= offset <= size <= " in err["message"]
    err = services.error(keys.endpoint("blob", "a" * 64) + f"?offset=0;length={GIB}")
    assert err["type"] == "bad_request" and f"expected 1..{MAX_UPLOAD_CHUNK_BYTES} bytes per query" in err["message"]
    err = services.error(keys.endpoint("blob", "a" * 64) + "?offset=0;length=" + "9" * 5000)
    assert err["type"] == "bad_request" and "is not an integer" in err["message"]
    err = services.error(keys.endpoint("blob", "..%2F..%2Fetc"))
    assert err["type"] == "bad_request" and "is not a SHA-256" in err["message"]
    err = services.error(keys.endpoint("blob", "a" * 64))
    assert err["type"] == "not_found"
    assert services.answer("registry", "ping") is not None


@pytest.mark.parametrize("attachment, why", [
    (None, "is missing"), (b"\x80\x04K\x01.", "not JSON"), (b"[" * 5000, "over the 4096-byte limit"),
    (b"[" * 3000, "nested too deeply"), (b'{"size": -1}', "announces size -1"),
    (b'{"size": 1e30}', "announces size 1e+30"), (b'{"size": "12"}', "announces size '12'"),
])
def test_a_blob_reply_attachment_is_checked(attachment, why):
    with pytest.raises(ServiceUnavailable, match=re.escape(why)):
        blob_size(attachment, "a" * 64)
    assert blob_size(b'{"size": 12, "offset": 0}', "a" * 64) == 12


# -- the launcher's subscribers ------------------------------------------------------------------
def test_the_launcher_counts_and_skips_garbage(tmp_path, evil, bombs, marker):
    """Episode and failure samples as the embedded run drains them; heartbeats as the loop reads them."""
    garbage = [evil, bombs["gzip"], bombs["zstd"], b"{" * 100_000, b"[" * 100_000, b"\xff\xfe",
               b"x" * (600 << 10), json.dumps({**wire_docs.failure_report(), "episode_id": "../../escape"}).encode()]
    inbox: queue.Queue = queue.Queue()
    for data in garbage:
        inbox.put(("episode", data))
        inbox.put(("failure", data))
    inbox.put(("failure", json.dumps(wire_docs.failure_report()).encode()))  # the good one still counts
    report = RunReport(run_dir=tmp_path / "run", endpoint="test")
    report.run_dir.mkdir()
    _drain(inbox, report, None, 0, timeout=0.5, until_empty=True)
    assert report.rejected == 2 * len(garbage)
    assert [f.episode_id for f in report.failures] == [wire_docs.failure_report()["episode_id"]]
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == [
        f"{wire_docs.failure_report()['episode_id']}.json"]  # nothing escaped the run folder
    for data in [*garbage, b"x" * (MAX_HEARTBEAT_BYTES + 1), b'{"role": "actor"}', b'{"role": 3, "id": "a"}']:
        with pytest.raises(WireError, match="HeartbeatMessage"):
            decode_heartbeat(data)
    beat = decode_heartbeat(json.dumps({**wire_docs.heartbeat(), "added_later": 1}).encode())
    assert (beat.role, beat.id) == ("actor", "actor-0")
    assert not _unpickled(marker)


# -- the file decoders ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "c", build_policy(PolicySpec(), seed=0))


def _forged(src: Path, dst: Path, weights: bytes | None = None, sidecar: bytes | None = None) -> Path:
    """A copy of the checkpoint ``src`` with other weights (the sidecar names their hash) or another sidecar."""
    dst.mkdir()
    doc = json.loads((src / SIDECAR_FILE).read_text())
    if weights is not None:
        (dst / WEIGHTS_FILE).write_bytes(weights)
        doc["sha256"][WEIGHTS_FILE] = hashlib.sha256(weights).hexdigest()
    else:
        (dst / WEIGHTS_FILE).write_bytes((src / WEIGHTS_FILE).read_bytes())
    (dst / SIDECAR_FILE).write_bytes(sidecar if sidecar is not None else json.dumps(doc).encode())
    return dst


def test_a_checkpoint_is_never_unpickled(checkpoint, tmp_path, evil, bombs, marker):
    net, _ = load_checkpoint(checkpoint)  # the real one loads
    assert net is not None
    torch_pickle = tmp_path / "torch.pt"
    torch.save({"state": Evil(marker)}, torch_pickle)  # what torch.load would run
    header = (2 << 40).to_bytes(8, "little") + b"{}"
    cases = {"pickle": evil, "torch-save": torch_pickle.read_bytes(), **bombs, "header": header}
    for name, weights in cases.items():
        with pytest.raises(IntegrityError, match="the safetensors header declares") as info:
            load_checkpoint(_forged(checkpoint, tmp_path / name, weights=weights))
        assert re.search(rf"the limit is {MAX_SAFETENSORS_HEADER_BYTES}|only \d+ follow", str(info.value)), name
    with pytest.raises(IntegrityError, match="too short for safetensors"):
        load_checkpoint(_forged(checkpoint, tmp_path / "short", weights=b"\x01"))
    assert not _unpickled(marker)


def test_a_checkpoint_sidecar_is_size_limited_json(checkpoint, tmp_path, evil, bombs, marker):
    cases = {"pickle": (evil, "cannot read sidecar|invalid JSON"),
             "gzip": (bombs["gzip"], "cannot read sidecar|over the"),
             "zstd": (bombs["zstd"], "cannot read sidecar"), "deep": (b"[" * 100_000, "nested too deeply"),
             "big": (b" " * MAX_SIDECAR_BYTES + b"{}", f"over the {MAX_SIDECAR_BYTES}-byte limit")}
    for name, (sidecar, why) in cases.items():
        with pytest.raises(IntegrityError, match=why):
            load_checkpoint(_forged(checkpoint, tmp_path / name, sidecar=sidecar))
    huge = _forged(checkpoint, tmp_path / "huge")
    os.truncate(huge / WEIGHTS_FILE, MAX_WEIGHTS_BYTES + 1)  # sparse: refused before it is read
    with pytest.raises(IntegrityError, match=f"over the {MAX_WEIGHTS_BYTES}-byte limit"):
        load_checkpoint(huge)
    assert not _unpickled(marker)


_MAGIC = b"\x89MCAP0\r\n"


def _mcap_with_chunk(path: Path, compression: str, data: bytes, declared: int) -> Path:
    """An MCAP file: a header, then one chunk record as given (what a hostile file holds)."""
    b = RecordBuilder()
    Header(profile="", library="hostile").write(b)
    Chunk(compression=compression, data=data, message_start_time=0, message_end_time=0, uncompressed_crc=0,
          uncompressed_size=declared).write(b)
    path.write_bytes(_MAGIC + b.end())
    return path


def test_an_mcap_bomb_is_refused_before_it_is_inflated(tmp_path, bombs):
    small = zstandard.ZstdCompressor().compress(bytes(1000))
    lz4_frame = bytes.fromhex("04224d18") + bytes(32)
    cases = {
        "declares-1GiB": ("zstd", bombs["zstd"], GIB,
                          f"declares {GIB} uncompressed bytes; the limit is {MAX_CHUNK_BYTES}"),
        "frame-holds-1GiB": ("zstd", bombs["zstd"], 1000,
                             f"declares 1000 uncompressed bytes but its zstd frame holds {GIB}"),
        "declares-more-than-frame": ("zstd", small, GIB, "but its zstd frame holds 1000"),
        "lz4": ("lz4", lz4_frame, 10, "is compressed with 'lz4'; expected zstd or none"),
        "not-zstd": ("zstd", bombs["gzip"][:4096], 10, "not a zstd frame"),
    }
    for name, (compression, data, declared, why) in cases.items():
        path = _mcap_with_chunk(tmp_path / f"{name}.mcap", compression, data, declared)
        t0 = time.monotonic()
        ep = read_episode(path)
        assert time.monotonic() - t0 < 5.0, name
        assert not ep.complete and ep.steps == [] and why in ep.problem, (name, ep.problem)
        with pytest.raises(ReplayError, match="no replay key could be recovered") as info:
            load_replay_source(path)
        assert why in str(info.value), name


def test_an_indexed_mcap_chunk_is_checked_too(tmp_path):
    """A finished recording whose first chunk declares another size than its frame holds."""
    path = tmp_path / "ep.mcap"
    with EpisodeRecorder(path, {"seed": 1}, chunk_size=256) as rec:
        for i in range(5):
            rec.log_step(i, 0.1 * i, {"x": float(i), "speed": 20.0}, [], "IDLE", 1, [0.2, 0.8], "pv")
        rec.finish({"ok": True})
    assert read_episode(path).complete
    data = bytearray(path.read_bytes())
    at = len(_MAGIC)
    while data[at] != 0x06:  # top-level records (opcode, length, body) up to the first chunk
        at += 1 + 8 + int.from_bytes(data[at + 1: at + 9], "little")
    data[at + 25: at + 33] = GIB.to_bytes(8, "little")  # after opcode, length, start and end time
    path.write_bytes(bytes(data))
    ep = read_episode(path)
    assert not ep.complete and f"declares {GIB} uncompressed bytes" in ep.problem


def test_files_that_are_not_recordings_are_refused(tmp_path, evil, bombs, marker):
    for name, data in {"pickle": evil, **bombs}.items():
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(data)
        with pytest.raises(RecordingError, match="not an MCAP episode recording"):
            read_episode(path)
        with pytest.raises(ReplayError, match="not an MCAP episode recording"):
            load_replay_source(path)
    huge = tmp_path / "huge.mcap"
    huge.write_bytes(_MAGIC)
    os.truncate(huge, MAX_RECORDING_BYTES + 1)
    with pytest.raises(RecordingError, match=f"over the {MAX_RECORDING_BYTES}-byte limit"):
        read_episode(huge)
    assert not _unpickled(marker)


def _each_refused(folder: Path, cases: dict, suffix: str, load, error: type) -> None:
    """Each case's bytes, written to a file, are refused by ``load`` with ``error`` matching its why."""
    for name, (data, why) in cases.items():
        path = folder / f"{name}{suffix}"
        path.write_bytes(data)
        with pytest.raises(error, match=why):
            load(path)


def _oversized_refused(path: Path, limit: int, load, error: type) -> None:
    """A (sparse) file one byte over ``limit`` is refused before it is read."""
    path.write_bytes(b" ")
    os.truncate(path, limit + 1)
    with pytest.raises(error, match=f"over the {limit}-byte limit"):
        load(path)


def test_a_replay_key_file_is_size_limited_json(tmp_path, evil, bombs, marker):
    cases = {"pickle": (evil, "as JSON"), "gzip": (bombs["gzip"], "as JSON"), "zstd": (bombs["zstd"], "as JSON"),
             "deep": (b"[" * 100_000, "nested too deeply"),
             "deep-object": (b'{"a":' * 100_000, "nested too deeply"),
             "not-a-key": (json.dumps({"replay_key": {**wire_docs.replay_key(), "seed": "x"}}).encode(),
                           "not a replay key, failure report or rollout output: seed: Input should be a valid integer")}
    _each_refused(tmp_path, cases, ".json", load_replay_source, ReplayError)
    _oversized_refused(tmp_path / "big.json", MAX_KEY_FILE_BYTES, load_replay_source, ReplayError)
    with pytest.raises(ReplayError, match="cannot read"):
        load_replay_source(tmp_path)  # a folder
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"failure_report": wire_docs.failure_report()}))
    assert load_replay_source(good).key.seed == 7
    assert not _unpickled(marker)


def test_a_config_file_is_size_limited_safe_yaml(tmp_path, evil, bombs, marker):
    bomb = "\n".join(["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
                     + [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 9)])  # 10**9 strings
    cases = {"pickle": (evil, "not UTF-8|not valid YAML"), "gzip": (bombs["gzip"], "not UTF-8|over the"),
             "zstd": (bombs["zstd"], "not UTF-8"),
             "python-tag": (f"run: !!python/object/apply:builtins.open [{str(marker)!r}, w]".encode(),
                            "not valid YAML"),
             "deep": (b"[" * 50_000, "nested too deeply"),
             "alias-bomb": (bomb.encode(), "a8: unknown key"),
             "nul-path": (b'actor: {policy: "a\\0b"}', r"actor.policy: 'a\\x00b' is neither")}
    for name, (data, why) in cases.items():
        path = tmp_path / f"{name}.yaml"
        path.write_bytes(data)
        t0 = time.monotonic()
        with pytest.raises(ConfigError, match=why) as info:
            load_config(path)
        assert time.monotonic() - t0 < 10 and len(str(info.value)) < 20_000, name
    big = tmp_path / "big.yaml"
    big.write_bytes(b"#")
    os.truncate(big, MAX_CONFIG_BYTES + 1)
    with pytest.raises(ConfigError, match=f"over the {MAX_CONFIG_BYTES}-byte limit"):
        load_config(big)
    for item, why in [("actor.count=" + "[" * 50_000, "nested too deeply|over the"),
                      ("actor.count=" + "[" * 5000, "nested too deeply"),
                      ("actor.policy=" + "p" * 5000, "is neither one of"),
                      ("run.name=!!python/object/apply:builtins.open [x, w]", "not valid YAML")]:
        with pytest.raises(ConfigError, match=why):
            load_config(None, [item])
    assert not _unpickled(marker)


def test_a_takeovers_file_is_size_limited_json(tmp_path, evil, bombs, marker):
    cases = {"pickle": (evil, "not UTF-8"), "gzip": (bombs["gzip"], "not UTF-8"), "zstd": (bombs["zstd"], "not UTF-8"),
             "deep": (b"[" * 100_000, "nested too deeply"),
             "deep-line": (b"{}\n" + b"[" * 100_000, "nested too deeply"),
             "not-answered": (json.dumps({"report": wire_docs.failure_report(), "record": wire_docs.takeover_record()}
                                         ).encode(), "entry 1 is not an answered takeover")}
    _each_refused(tmp_path, cases, ".jsonl", read_takeovers, BadInputError)
    _oversized_refused(tmp_path / "big.jsonl", MAX_TAKEOVERS_FILE_BYTES, read_takeovers, BadInputError)
    good = tmp_path / "good.jsonl"
    good.write_text(json.dumps(wire_docs.answered_takeover()) + "\n")
    assert len(read_takeovers(good)) == 1
    assert not _unpickled(marker)


# -- nothing can reach an unpickler ------------------------------------------------------------------
_UNSAFE = re.compile(r"\bpickle\.loads?\(|\bUnpickler\b|\btorch\.load\(|\byaml\.(unsafe_)?load\(|\bmarshal\.loads?\("
                     r"|allow_pickle\s*=\s*True|\b(dill|cloudpickle|jsonpickle|joblib)\b|\byaml\.(Unsafe|Full)?Loader\b"
                     r"|weights_only\s*=\s*False")


def test_no_code_of_the_project_can_unpickle():
    """The roles' code: no unpickler, no torch.load, no unsafe YAML anywhere (the tests aside)."""
    packages = ["corevla", "actors", "cli", "learner", "orchestrator", "registry", "takeover"]
    files = [p for pkg in packages for p in (REPO / pkg).rglob("*.py")]
    assert len(files) > 50
    hits = [f"{p.relative_to(REPO)}:{n}: {line.strip()}" for p in files
            for n, line in enumerate(p.read_text().splitlines(), 1) if _UNSAFE.search(line)]
    assert hits == [], "code that can unpickle:\n" + "\n".join(hits)


def test_a_handler_that_breaks_gets_an_error_reply_and_the_server_keeps_serving(tmp_path):
    from corevla.rpc import Empty, RpcClient, RpcServer, op
    from corevla.transport import ServiceKeys

    ep = f"tcp/127.0.0.1:{free_port()}"
    server = open_session("router", listen=[ep])
    keys = ServiceKeys(f"corevla/h{free_port()}/svc")
    rpc = RpcServer(server, keys, {"boom": op(Empty, lambda r: 1 / 0),
                                   "ping": op(Empty, lambda r: "pong")}, workers=1)
    client = open_session("client", connect=[ep])
    try:
        c = RpcClient(client, keys, timeout=5)
        deadline = time.time() + 20
        while True:
            try:
                assert c.call("ping") == "pong"
                break
            except ServiceUnavailable:
                assert time.time() < deadline
        with pytest.raises(CorevlaError, match="internal error .*ZeroDivisionError"):
            c.call("boom")
        assert c.call("ping") == "pong"  # one worker thread, still serving
    finally:
        rpc.close()
        client.close()
        server.close()


@pytest.mark.parametrize("doc", [
    {"type": "not_found", "message": "m", "known": 5},
    {"type": "config", "message": "m", "problems": 7},
    {"type": "integrity", "message": "m", "where": None},
    {"type": "bad_request", "message": ["not", "text"]},
])
def test_a_hostile_error_reply_becomes_an_error_not_a_crash(doc):
    from corevla.errors import error_from_wire

    exc = error_from_wire(doc)
    assert isinstance(exc, CorevlaError) and str(exc)


def test_queue_submit_refuses_a_huge_or_deep_file(tmp_path, cli):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    res = cli("queue", "submit", deep, "--workdir", tmp_path / "wd")
    assert res.returncode == 2 and "nested too deeply" in res.stderr, res.stderr
    huge = tmp_path / "huge.json"
    with open(huge, "wb") as f:
        f.truncate((16 << 20) + 1)  # sparse: cheap to make
    res = cli("queue", "submit", huge, "--workdir", tmp_path / "wd")
    assert res.returncode == 2 and "over the 16777216-byte limit" in " ".join(res.stderr.split()), res.stderr

"""Fuzzing every decoder of bytes from outside, with hypothesis.

Generated inputs start from a valid document of each message and op request
(:mod:`tests.wire_docs`) and are broken: fields dropped, added, retyped or replaced with
huge numbers, NaN, odd unicode or deep nesting, then the JSON text is flipped, truncated and
spliced; raw random bytes besides. They go to :func:`corevla.schemas.decode` for every wire
model, to :func:`corevla.rpc.parse_request` with the ops of the real queue, registry and
learner services, to the replay-key loader (JSON and MCAP files), to the takeover-record
import and to the config loader (YAML text and ``--set`` overrides).

The property: a decoder returns a valid value or raises the project's error for it (a
:class:`~corevla.errors.CorevlaError` of the expected class) with a message; anything else
is a crash. A message it accepts encodes again and reads back to the same bytes. The run
is deterministic (``derandomize``, no example database) and counts what it fed:
:func:`test_zz_enough_inputs_ran` asks for at least :data:`MIN_INPUTS` in all.
"""

from __future__ import annotations

import copy
import json
import random
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any, Callable

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from corevla.config import CorevlaConfig, load_config
from corevla.episode.recording import EpisodeRecorder
from corevla.errors import BadInputError, ConfigError, CorevlaError, ReplayError, WireError
from corevla.rpc import parse_request
from corevla.schemas import decode, encode
from corevla.transport import Keys, free_port, open_session
from corevla.replay_source import load_replay_source
from learner.rounds import read_takeovers
from learner.worker import LearnerWorker
from registry.service import RegistryService
from registry.store import RegistryStore
from takeover.queue_store import QueueStore
from takeover.service import QueueService
from tests import wire_docs

MIN_INPUTS = 10_000
COUNTS: Counter[str] = Counter()  # inputs fed, by decoder


def fuzz(examples: int):
    """Deterministic hypothesis settings: ``examples`` inputs, no deadline, no example database."""
    return settings(max_examples=examples, derandomize=True, database=None, deadline=None, print_blob=False,
                    suppress_health_check=list(HealthCheck))


def outcome(target: str, expected: type[CorevlaError], call: Callable[[], Any]) -> Any:
    """``call()``'s value, or None when it raised ``expected`` with a message; any other exception
    propagates (a crash)."""
    COUNTS[target] += 1
    try:
        return call()
    except expected as exc:
        assert str(exc).strip(), f"{target}: {type(exc).__name__} without a message"
        return None


# -- generating and breaking documents -----------------------------------------------------------
ODD_TEXT = ["", "\x00", "../../etc/passwd", "a" * 300, "\ud800", "\udfff", "ÿ", "𝄞", "\u202e", "null", "NaN",
            "-1", "1e999", "v1", "@champion", "sha256:", wire_docs.SHA, "corevla.replay_key/1", " ", "\n"]
ODD_NUMBERS = [0, -1, 2**31, 2**53 + 1, 2**63, -(2**63) - 1, 2**64, 10**30, 0.5, -0.0, 1e308, 5e-324,
               float("nan"), float("inf"), float("-inf")]
LEAF = st.one_of(st.none(), st.booleans(), st.integers(min_value=-(2**70), max_value=2**70),
                 st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=24),
                 st.sampled_from(ODD_TEXT), st.sampled_from(ODD_NUMBERS))
JSON = st.recursive(LEAF, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                 st.dictionaries(st.text(max_size=8), kids, max_size=4)),
                    max_leaves=8)
TOKENS = [b"NaN", b"Infinity", b"-Infinity", b"1" * 5000, b"1e999", b"-0", b"0x10", b'"\\ud800"', b'"\\u0000"',
          b"\xff", b"\xc0\x80", b"\xed\xa0\x80", b"[" * 300, b'{"a":' * 300, b"[" * 5000, b'{"a":[' * 2000,
          b",", b"}", b"]", b'"', b"\\", b"null",
          b'"schema":"corevla.x/9",', b'"episode_id":"dup",', b"\x80\x04\x95", b"\x1f\x8b\x08", b"\x28\xb5\x2f\xfd"]


def _paths(doc: Any) -> list[tuple]:
    """Every path (keys and indices from the root) into ``doc``, the root's ``()`` first."""
    out, stack = [], [((), doc)]
    while stack:
        prefix, node = stack.pop()
        out.append(prefix)
        if isinstance(node, dict):
            stack += [((*prefix, k), v) for k, v in node.items()]
        elif isinstance(node, list):
            stack += [((*prefix, i), v) for i, v in enumerate(node)]
    return out


def _nested(value: Any, depth: int, as_list: bool) -> Any:
    for _ in range(depth):
        value = [value] if as_list else {"n": value}
    return value


@st.composite
def mutated(draw, base: Callable[[], Any], max_depth: int = 250) -> Any:
    """A document from ``base()`` with 0 to 3 structural mutations (at most one nesting, up to
    ``max_depth`` deep: past the JSON parser's limit of 200, within the interpreter's)."""
    doc = copy.deepcopy(base())
    nested = False
    for _ in range(draw(st.integers(0, 3))):
        paths = _paths(doc)
        path = paths[draw(st.integers(0, len(paths) - 1))]
        parent = doc
        for part in path[:-1]:
            parent = parent[part]
        node = parent[path[-1]] if path else doc
        how = draw(st.sampled_from(["drop", "replace", "insert", "retype", "nest"]))
        if how == "drop" and path:
            del parent[path[-1]]
            continue
        if how == "insert" and isinstance(node, (dict, list)):
            value = draw(JSON)
            if isinstance(node, dict):
                node[draw(st.one_of(st.text(max_size=12), st.sampled_from(list(node) or ["x"])))] = value
            else:
                node.insert(draw(st.integers(0, len(node))), value)
            continue
        if how == "retype":
            new = draw(st.sampled_from([str(node), [node], {"v": node}, not node, len(str(node))]))
        elif how == "nest" and not nested:
            new, nested = _nested(node, draw(st.integers(1, max_depth)), draw(st.booleans())), True
        else:
            new = draw(JSON)
        if path:
            parent[path[-1]] = new
        else:
            doc = new
    return doc


def _break(rng: random.Random, data: bytes, edits: int) -> bytes:
    """``data`` with ``edits`` byte-level mutations: flip, truncate, splice a token, cut a span."""
    buf = bytearray(data)
    for _ in range(edits):
        at = rng.randint(0, len(buf))
        how = rng.choice(["flip", "truncate", "splice", "cut"])
        if how == "flip" and at < len(buf):
            buf[at] ^= rng.randint(1, 255)
        elif how == "truncate":
            del buf[at:]
        elif how == "splice":
            buf[at:at] = rng.choice(TOKENS)
        else:
            del buf[at:at + rng.randint(1, 64)]
    return bytes(buf)


@st.composite
def inputs(draw, base: Callable[[], Any], variants: int = 3) -> list[bytes]:
    """A batch of inputs: the JSON text of a :func:`mutated` document (or, sometimes, raw
    random bytes), then ``variants`` copies of it with 1 to 3 byte-level mutations each (a
    seeded generator makes those: cheap, and as reproducible as the draw)."""
    if draw(st.integers(0, 4)) == 0:
        first = draw(st.binary(max_size=512))
    else:
        first = json.dumps(draw(mutated(base)), allow_nan=True, ensure_ascii=draw(st.booleans())).encode(
            "utf-8", "surrogatepass")
    rng = random.Random(draw(st.integers(0, 2**32 - 1)))
    return [first, *(_break(rng, first, rng.randint(1, 3)) for _ in range(variants))]


# -- the wire decoders ---------------------------------------------------------------------------
def test_the_valid_documents_are_valid():
    """The starting points are valid (the mutations start from something the decoders accept)."""
    for model in wire_docs.MESSAGES:
        assert isinstance(decode(json.dumps(wire_docs.doc(model)), model), model)


def _stable(msg) -> None:
    """An accepted message encodes again, and that reads back to the same bytes."""
    try:
        data = encode(msg)
    except WireError:  # the defaults it was filled in with took it over the limit: refused, clearly
        return
    assert encode(decode(data, type(msg))) == data, type(msg).__name__


@pytest.mark.parametrize("model", list(wire_docs.MESSAGES), ids=lambda m: m.__name__)
@fuzz(250)
@given(batch=st.data())
def test_decode_accepts_or_refuses_clearly(model, batch):
    for raw in batch.draw(inputs(lambda: wire_docs.doc(model))):
        msg = outcome(f"decode {model.__name__}", WireError, lambda: decode(raw, model))
        if msg is not None:
            assert isinstance(msg, model)
            _stable(msg)


ODD_VALUES = [*ODD_TEXT, *ODD_NUMBERS, None, True, [], {}, [[[]]], {"a": None}, "x" * (600 << 10)]


@pytest.mark.parametrize("model", list(wire_docs.MESSAGES), ids=lambda m: m.__name__)
def test_decode_sweep_accepts_or_refuses_clearly(model):
    """Systematically: every field of a valid message dropped, and replaced by each odd value."""
    base = wire_docs.doc(model)
    for path in _paths(base)[1:]:
        for value in [*ODD_VALUES, "<drop>"]:
            doc = copy.deepcopy(base)
            parent = doc
            for part in path[:-1]:
                parent = parent[part]
            if value == "<drop>":
                del parent[path[-1]]
            else:
                parent[path[-1]] = value
            raw = json.dumps(doc, allow_nan=True, ensure_ascii=False).encode("utf-8", "surrogatepass")
            msg = outcome(f"decode {model.__name__} (sweep)", WireError, lambda: decode(raw, model))
            if msg is not None:
                _stable(msg)


# -- the op requests of the real services --------------------------------------------------------
@pytest.fixture(scope="module")
def op_tables(tmp_path_factory) -> dict[str, dict]:
    """The op tables of the real services (built on a loopback router, as they are deployed)."""
    root = tmp_path_factory.mktemp("services")
    keys = Keys("corevla", f"f{free_port()}")
    server = open_session("router", listen=[f"tcp/127.0.0.1:{free_port()}"])
    queue_store, registry_store = QueueStore(root / "queue.db"), RegistryStore(root / "registry")
    queue, registry = QueueService(queue_store, server, keys, workers=1), RegistryService(registry_store, server, keys)
    learner = LearnerWorker(CorevlaConfig().with_workdir(root / "work"), queue_store, registry_store, auto=False)
    learner.serve(server, keys)
    yield {"queue": queue.rpc.ops, "registry": registry.rpc.ops, "learner": learner.rpc.ops}
    for closing in (learner, registry, queue, server, registry_store, queue_store):
        closing.close()


@pytest.mark.parametrize("service", list(wire_docs.REQUESTS))
def test_the_valid_requests_are_valid(op_tables, service):
    assert set(op_tables[service]) == set(wire_docs.REQUESTS[service])
    for name in op_tables[service]:
        entry, request = parse_request(op_tables[service], name, json.dumps(wire_docs.request(service, name)).encode())
        assert isinstance(request, entry.request)


@pytest.mark.parametrize("service", list(wire_docs.REQUESTS))
@fuzz(250)
@given(data=st.data())
def test_every_op_parses_or_refuses_clearly(op_tables, service, data):
    ops = op_tables[service]
    name = data.draw(st.sampled_from(sorted(ops)))
    for raw in data.draw(inputs(lambda: wire_docs.request(service, name))):
        parsed = outcome(f"{service} ops", WireError, lambda: parse_request(ops, name, raw))
        if parsed is not None:
            assert isinstance(parsed[1], ops[name].request)


# -- the file decoders ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scratch() -> Path:
    with tempfile.TemporaryDirectory(prefix="corevla-fuzz-") as d:
        yield Path(d)


def _key_documents() -> list[Callable[[], Any]]:
    return [wire_docs.replay_key, wire_docs.failure_report, lambda: {"failure_report": wire_docs.failure_report()},
            lambda: {"replay_key": wire_docs.replay_key(), "metrics": {}}]


@fuzz(200)
@given(data=st.data())
def test_a_replay_key_file_loads_or_refuses_clearly(scratch, data):
    base = data.draw(st.sampled_from(_key_documents()))
    path = scratch / "key.json"
    for raw in data.draw(inputs(base)):
        path.write_bytes(raw)
        src = outcome("replay-key file (JSON)", ReplayError, lambda: load_replay_source(path))
        if src is not None:
            assert src.complete and src.key.family


@pytest.fixture(scope="module")
def recording(scratch) -> bytes:
    path = scratch / "source.mcap"
    key = wire_docs.replay_key()
    with EpisodeRecorder(path, {k: v for k, v in key.items() if k not in ("actions", "digest", "step_digests")},
                         chunk_size=512) as rec:
        for i in range(4):
            rec.log_step(i, 0.5 * i, {"x": float(i), "speed": 20.0, "digest": wire_docs.SHA},
                         [{"id": "v1", "kind": "vehicle", "x": 5.0 + i, "y": 0.0, "heading": 0.0, "speed": 20.0,
                           "length": 5.0, "width": 2.0}], "IDLE", 1, [0.1, 0.9], "idm")
        rec.finish({"replay_key": key})
    return path.read_bytes()


@fuzz(300)
@given(data=st.data())
def test_a_recording_loads_or_refuses_clearly(scratch, recording, data):
    """An episode MCAP with flipped bytes, huge 8-byte fields, cuts and splices."""
    buf = bytearray(recording)
    for _ in range(data.draw(st.integers(1, 3))):
        at = data.draw(st.integers(0, len(buf) - 1))
        how = data.draw(st.sampled_from(["flip", "u64", "truncate", "splice"]))
        if how == "flip":
            buf[at] ^= data.draw(st.integers(1, 255))
        elif how == "u64":  # a length or size field, made huge
            buf[at:at + 8] = data.draw(st.sampled_from([2**30, 2**40, 2**63, 2**64 - 1])).to_bytes(8, "little")
        elif how == "truncate":
            del buf[max(at, 8):]
        else:
            buf[at:at] = data.draw(st.sampled_from(TOKENS))
    path = scratch / "episode.mcap"
    path.write_bytes(bytes(buf))
    src = outcome("replay-key file (MCAP)", ReplayError, lambda: load_replay_source(path))
    if src is not None:
        assert src.key.family


def _queue_item() -> dict[str, Any]:
    answered = {k: v for k, v in wire_docs.answered_takeover().items() if k != "schema"}
    return {"id": answered["report"]["episode_id"], "state": "answered", "family": "cut-in", "reason": "collision",
            "severity": 0.9, "priority": 1.2, "cluster": "c", "attempts": 1, "submitted_at": 1.7e9,
            "updated_at": 1.7e9, "history": [], **answered}


def test_the_valid_takeover_files_are_valid(scratch):
    path = scratch / "good.jsonl"
    path.write_text("\n".join(json.dumps(d) for d in (wire_docs.answered_takeover(), _queue_item())))
    assert len(read_takeovers(path)) == 2


@fuzz(150)
@given(data=st.data())
def test_a_takeover_record_file_reads_or_refuses_clearly(scratch, data):
    base = data.draw(st.sampled_from([wire_docs.answered_takeover, _queue_item,
                                      lambda: [wire_docs.answered_takeover()]]))
    path = scratch / "takeovers.jsonl"
    good = json.dumps(wire_docs.answered_takeover()).encode()
    for raw in data.draw(inputs(base)):
        path.write_bytes(raw + b"\n" + good if data.draw(st.booleans()) else raw)  # a bad entry among good ones
        got = outcome("takeover records", BadInputError, lambda: read_takeovers(path))
        if got is not None:
            assert all(t.record.answers(t.report) for t in got)


# -- the config loader ---------------------------------------------------------------------------
_SAFE_EXTRA = ["", "x", "nope:x", "corevla_fuzz_missing:family", "json:loads", "..:x",
               "corevla.scenarios.suite:BUILTIN_FAMILIES"]  # importable names that are harmless to call


def _config_doc() -> dict[str, Any]:
    return CorevlaConfig().model_dump(mode="json")


def _harmless(doc: Any) -> Any:
    """``doc`` with anything under ``scenarios.extra`` (imported and called by the loader) replaced
    by a known harmless name."""
    if isinstance(doc, dict) and isinstance(doc.get("scenarios"), dict) and "extra" in doc["scenarios"]:
        extra = doc["scenarios"]["extra"]
        doc["scenarios"]["extra"] = ([_SAFE_EXTRA[len(str(x)) % len(_SAFE_EXTRA)] for x in extra]
                                     if isinstance(extra, list) else extra if not isinstance(extra, str) else "x")
    return doc


KEYS = sorted(".".join(map(str, p)) for p in _paths(_config_doc()) if p and p != ("scenarios", "extra"))
HOT_KEYS = ["actor.policy", "actor", "scenarios.mix", "scenarios.mix.cut-in", "scenarios.mix.nope", "run.workdir",
            "run.name", "zenoh.listen", "loop.gate_families", "registry.root", "learner.base", "a.b.c", "run..name"]
ODD_SETTINGS = ["3", "-1", "0", "1e999", "9" * 5000, ".nan", ".inf", "-.inf", "[]", "{}", "[1, 2]", "{a: 1}", "null",
                "~", "true", "'x'", "2020-01-01", "0x1F", "!!binary aGk=", "&a [*a]",
                "!!python/object/apply:os.getcwd []",
                "[" * 400, "{a: 1", '"\\0"', '"a\\0b"', '"\\ud800"', "p" * 5000, '"' + "a/" * 3000 + '"',
                "registry:@champion", "registry:Bad Ref", "idm"]
SET_VALUES = st.one_of(st.sampled_from(ODD_SETTINGS), st.text(max_size=20))


@fuzz(100)
@given(data=st.data())
def test_a_config_file_loads_or_refuses_clearly(scratch, data):
    doc = _harmless(data.draw(mutated(_config_doc, max_depth=60)))
    text = yaml.safe_dump(doc, allow_unicode=data.draw(st.booleans()))
    if data.draw(st.booleans()):  # and break the text itself
        at = data.draw(st.integers(0, len(text)))
        text = text[:at] + data.draw(st.sampled_from([":", "- ", "[", "{", "&a", "*a", "!!binary", "\t", "\x00",
                                                       "\n  ", "'", '"', "%YAML 9\n", "? "])) + text[at:]
    path = scratch / "config.yaml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    sets = [f"{data.draw(st.sampled_from(KEYS))}={data.draw(SET_VALUES)}" for _ in range(data.draw(st.integers(0, 2)))]
    sets = [s for s in sets if not s.startswith("scenarios.extra")]
    cfg = outcome("config loader", ConfigError, lambda: load_config(path, sets))
    if cfg is not None:
        assert isinstance(cfg, CorevlaConfig)


@fuzz(500)
@given(data=st.data())
def test_config_overrides_load_or_refuse_clearly(data):
    key = data.draw(st.one_of(st.sampled_from(KEYS), st.sampled_from(HOT_KEYS), st.text(max_size=16)))
    sets = [f"{key}={data.draw(SET_VALUES)}", data.draw(st.sampled_from(["", "=", "a", "a.b.c.d=1", ".=x",
                                                                          "actor..count=1", "actor.count=2"]))]
    sets = [s for s in sets if not s.startswith("scenarios.extra") and s]
    cfg = outcome("config overrides", ConfigError, lambda: load_config(None, sets))
    if cfg is not None:
        assert isinstance(cfg, CorevlaConfig)


def test_config_override_sweep_loads_or_refuses_clearly():
    """Systematically: every key of the config, and a few that are not, set to each odd value."""
    deep = "[" * 400  # slow to refuse (PyYAML composes recursively): for a few keys only
    for key in [*KEYS, *HOT_KEYS]:
        for value in [v for v in ODD_SETTINGS if v != deep or key in HOT_KEYS[:2]]:
            cfg = outcome("config overrides (sweep)", ConfigError, lambda: load_config(None, [f"{key}={value}"]))
            if cfg is not None:
                assert isinstance(cfg, CorevlaConfig)


# -- the count -----------------------------------------------------------------------------------
def test_zz_enough_inputs_ran():
    """Every decoder was fed, and at least MIN_INPUTS inputs in all (the tests above feed them:
    this one runs last, and asks for the whole file)."""
    targets = ({f"decode {m.__name__}{s}" for m in wire_docs.MESSAGES for s in ("", " (sweep)")}
               | {f"{s} ops" for s in wire_docs.REQUESTS}
               | {"replay-key file (JSON)", "replay-key file (MCAP)", "takeover records", "config loader",
                  "config overrides", "config overrides (sweep)"})
    assert set(COUNTS) == targets, f"decoders not fed: {sorted(targets - set(COUNTS))} (run the whole file)"
    print(f"fuzz inputs: {sum(COUNTS.values())} ({dict(sorted(COUNTS.items()))})")
    assert sum(COUNTS.values()) >= MIN_INPUTS, (
        f"only {sum(COUNTS.values())} fuzz inputs ran ({dict(COUNTS)}); expected at least {MIN_INPUTS}")

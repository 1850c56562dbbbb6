"""MCAP recording and reading of single driving episodes (one file per episode).

Messages are JSON (message encoding ``json``) described by JSON-schema schemas.
Topics: ``/replay_key``, ``/lanes`` (``foxglove.SceneUpdate``: the lane markings as line
strips, once, at time 0), ``/ego``, ``/vehicles`` (``foxglove.SceneUpdate``: one cube per road
object), ``/action``, ``/failure`` plus ``/log`` (``foxglove.Log``) and ``/summary``, so
Foxglove draws the scene and lists the log with its own panels. Message log/publish times
are the simulation time in ns from the episode's start (not wall-clock time: a viewer shows
the episode starting at 1970-01-01 00:00:00), and the MCAP ``sequence`` of step messages is
the step number, so files are byte-identical for identical episodes. Chunks only ever break
between steps, so a linear read of a truncated file recovers whole steps only.
"""

from __future__ import annotations

import io
import json

import orjson
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

log = logging.getLogger(__name__)

__all__ = ["CompactScene", "EpisodeRecorder", "RecordedEpisode", "RecordingError", "read_episode"]

METADATA_NAME = "corevla.replay_key"
# Reading a file from outside: it is refused before it is read when larger than
# MAX_RECORDING_BYTES, and a chunk is refused, not decompressed (nor allocated), when it declares
# (or its zstd frame holds) more than MAX_CHUNK_BYTES, when the file's chunks together would
# decompress to more than MAX_DECOMPRESSED_BYTES, or when it is compressed other than with zstd.
MAX_RECORDING_BYTES = 512 << 20
MAX_CHUNK_BYTES = 16 << 20  # the recorder closes a chunk after the first step past 64 KiB
MAX_DECOMPRESSED_BYTES = 256 << 20
_COMPRESSIONS = ("zstd", "")
_ZSTD_UNKNOWN_SIZES = (zstandard.CONTENTSIZE_UNKNOWN, zstandard.CONTENTSIZE_ERROR)
_MAGIC = b"\x89MCAP0\r\n"
_MSG_OVERHEAD = 31  # opcode + length + channel id + sequence + log/publish time
_COLORS = {"ego": (0.1, 0.8, 0.2), "obstacle": (0.9, 0.25, 0.1), "vehicle": (0.2, 0.45, 0.95)}
_LANE_COLORS = {"continuous": {"r": 0.9, "g": 0.9, "b": 0.9, "a": 1.0},
                "striped": {"r": 0.6, "g": 0.6, "b": 0.6, "a": 0.8}}
_LANE_THICKNESS = 0.15  # m
_VEHICLE_HEIGHT = 1.5  # m


class RecordingError(Exception):
    """Raised by :func:`read_episode` when nothing at all is readable from a file."""


def _obj(props: dict[str, Any], required: bool = True) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "object", "properties": props}
    if required:
        out["required"] = list(props)
    return out


_NUM, _INT, _STR, _BOOL = ({"type": t} for t in ("number", "integer", "string", "boolean"))
_TIME = _obj({"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}})
_VEC3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM})
_ANY_LIST = {"type": "array", "items": {"type": "object"}}
_CUBE = _obj({"pose": _obj({"position": _VEC3, "orientation": _obj({k: _NUM for k in "xyzw"})}),
              "size": _VEC3, "color": _obj({k: _NUM for k in "rgba"})})
_ENTITY = _obj({"timestamp": _TIME, "frame_id": _STR, "id": _STR,
                "lifetime": _obj({"sec": _INT, "nsec": _INT}), "frame_locked": _BOOL,
                "metadata": {"type": "array", "items": _obj({"key": _STR, "value": _STR})},
                "arrows": _ANY_LIST, "cubes": {"type": "array", "items": _CUBE},
                **{k: _ANY_LIST for k in ("spheres", "cylinders", "lines", "triangles",
                                          "texts", "models")}})
_ACTION = {"step": _INT, "action": _STR, "action_index": {"type": ["integer", "null"]},
           "probs": {"type": ["array", "null"], "items": _NUM}, "policy_version": _STR}
# topic -> (schema name, JSON schema)
_CHANNELS: dict[str, tuple[str, dict[str, Any]]] = {
    "/replay_key": ("corevla.ReplayKey", {"type": "object"}),
    "/lanes": ("foxglove.SceneUpdate", _obj({"deletions": _ANY_LIST,
                                             "entities": {"type": "array", "items": _ENTITY}})),
    "/ego": ("corevla.EgoState", _obj({
        "step": _INT, "time": _NUM, "x": _NUM, "y": _NUM, "heading": _NUM, "speed": _NUM,
        "acceleration": _NUM, "lane": _INT, "crashed": _BOOL, "on_road": _BOOL}, False)),
    "/vehicles": ("foxglove.SceneUpdate", _obj({"deletions": _ANY_LIST,
                                                "entities": {"type": "array", "items": _ENTITY}})),
    "/action": ("corevla.Action", {**_obj(_ACTION), "properties": {  # attention: optional (network policies)
        **_ACTION, "attention": {"type": "array", "items": {"type": "array"}}}}),
    "/failure": ("corevla.FailureEvent", _obj({
        "step": _INT, "time": _NUM, "reason": _STR, "severity": _NUM, "score": _NUM,
        "detail": {"type": "object"}})),
    "/log": ("foxglove.Log", _obj({"timestamp": _TIME, "level": _INT, "message": _STR,
                                   "name": _STR, "file": _STR, "line": _INT})),
    "/summary": ("corevla.EpisodeSummary", {"type": "object"}),
}


def _to_builtin(value: Any) -> Any:
    """JSON fallback for numpy scalars/arrays (anything with ``tolist``/``item``)."""
    for attr in ("tolist", "item"):
        if hasattr(value, attr):
            return getattr(value, attr)()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _dumps_bytes(obj: Any) -> bytes:
    """Compact JSON bytes (orjson: about ten times faster than the json module on the step path)."""
    return orjson.dumps(obj, default=_to_builtin, option=orjson.OPT_SERIALIZE_NUMPY)


def _dumps(obj: Any, **kw: Any) -> str:
    if kw:
        return json.dumps(obj, default=_to_builtin, separators=(",", ":"), **kw)
    return _dumps_bytes(obj).decode()


def _meta_value(val: Any) -> str:
    """A metadata value as JSON text; plain numbers skip the encoder (the actor's hot path)."""
    if isinstance(val, bool):
        return "true" if val else "false"
    if isinstance(val, int):
        return str(val)
    if isinstance(val, float) and math.isfinite(val):
        return float.__repr__(val)  # also for numpy float64, whose own repr is "np.float64(…)"
    return _dumps(val)


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _time_ns(time: float) -> int:
    """Convert simulation time [s] to MCAP log time [ns]; rejects negative/non-finite."""
    if not math.isfinite(time) or time < 0:
        raise ValueError(f"simulation time must be finite and >= 0 s, got {time!r}")
    return int(round(time * 1e9))


# carried exactly by the entity itself (id) or its cube (position x/y, size x/y)
_SKIP_META = frozenset(("id", "kind", "x", "y", "length", "width"))
_NO_LIFETIME = {"sec": 0, "nsec": 0}
_COLOR_DICTS = {k: {"r": r, "g": g, "b": b, "a": 1.0} for k, (r, g, b) in _COLORS.items()}


def _scene_entity(v: dict[str, Any], stamp: dict[str, int]) -> dict[str, Any]:
    """Build a foxglove SceneEntity (one cube) for a vehicle dict.

    The cube carries x, y, length and width exactly; every other field (kind, heading, speed,
    anything the caller adds) goes to metadata as JSON text. On the actor's step path (one call per road object per step): constant parts are shared
    dicts (they are only ever serialised) and float metadata skips the JSON encoder.
    """
    try:
        kind = str(v["kind"])
        x, y, heading, length, width = (float(v["x"]), float(v["y"]), float(v["heading"]),
                                        float(v["length"]), float(v["width"]))
    except KeyError as exc:
        raise ValueError(f"vehicle {v.get('id')!r} lacks field {exc.args[0]!r}") from None
    meta = [{"key": "kind", "value": kind}]
    for k, val in v.items():
        if k not in _SKIP_META:
            meta.append({"key": k, "value": float.__repr__(val) if type(val) is float and math.isfinite(val)
                         else _meta_value(val)})
    half = heading / 2
    cube = {"pose": {"position": {"x": x, "y": y, "z": _VEHICLE_HEIGHT / 2},
                     "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}},
            "size": {"x": length, "y": width, "z": _VEHICLE_HEIGHT},
            "color": _COLOR_DICTS.get(kind, _COLOR_DICTS["vehicle"])}
    return {"timestamp": stamp, "frame_id": "world", "id": str(v["id"]),
            "lifetime": _NO_LIFETIME, "frame_locked": False, "metadata": meta,
            "arrows": [], "cubes": [cube], "spheres": [], "cylinders": [], "lines": [],
            "triangles": [], "texts": [], "models": []}


def _lane_entities(lanes: list[dict]) -> list[dict[str, Any]]:
    """Foxglove SceneEntities for lane markings (one per style, a LINE_STRIP per marking)."""
    out = []
    for style in ("continuous", "striped"):
        lines = [{"type": 0, "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                                      "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                  "thickness": _LANE_THICKNESS, "scale_invariant": False,
                  "points": [{"x": float(x), "y": float(y), "z": 0.0} for x, y in ln["points"]],
                  "color": _LANE_COLORS[style], "colors": [], "indices": []}
                 for ln in lanes if ln.get("style", "continuous") == style]
        if lines:
            out.append({"timestamp": _stamp(0), "frame_id": "world", "id": f"lanes/{style}",
                        "lifetime": _NO_LIFETIME, "frame_locked": False, "metadata": [],
                        "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": lines,
                        "triangles": [], "texts": [], "models": []})
    return out


def _lanes_from_entities(entities: list[dict[str, Any]]) -> list[dict]:
    return [{"points": [[p["x"], p["y"]] for p in ln["points"]], "style": e["id"].rsplit("/", 1)[-1]}
            for e in entities for ln in e.get("lines", [])]


def _vehicle_from_entity(entity: dict[str, Any]) -> dict[str, Any]:
    """Rebuild the vehicle dict given to ``log_step`` from a SceneEntity (cube and metadata)."""
    out: dict[str, Any] = {"id": entity["id"]}
    cubes = entity.get("cubes") or []
    if cubes:
        cube = cubes[0]
        out.update(x=cube["pose"]["position"]["x"], y=cube["pose"]["position"]["y"],
                   length=cube["size"]["x"], width=cube["size"]["y"])
    for kv in entity.get("metadata", []):
        out[kv["key"]] = kv["value"] if kv["key"] == "kind" else json.loads(kv["value"])
    return out


@dataclass(frozen=True)
class CompactScene:
    """Every road object of one step as arrays: ``ids``, ``kinds`` and ``values`` (n, 6) float64
    of x, y, heading, speed, length, width. Cheap to build and to send to another process;
    :meth:`vehicles` gives the dicts :meth:`EpisodeRecorder.log_step` takes, same floats."""

    ids: tuple[str, ...]
    kinds: tuple[str, ...]
    values: Any  # numpy array (n, 6)

    FIELDS = ("x", "y", "heading", "speed", "length", "width")

    def vehicles(self) -> list[dict[str, Any]]:
        return [{"id": i, "kind": k, **dict(zip(self.FIELDS, row))}
                for i, k, row in zip(self.ids, self.kinds, self.values.tolist())]


class EpisodeRecorder:
    """Write one driving episode to an MCAP file (zstd chunks, JSON messages).

    Args:
        path: output file; created/overwritten.
        replay_key: JSON-serialisable dict identifying how to replay the episode; stored as
            metadata ``corevla.replay_key`` and as the first ``/replay_key`` message.
        chunk_size: approximate uncompressed chunk size [bytes]; a chunk is closed after the
            first complete step that exceeds it (chunks never split a step).
        lanes: the lane markings (:func:`corevla.scenarios.geometry.lane_lines`), written once on
            ``/lanes``; none when omitted.
    """

    def __init__(self, path: str | os.PathLike, replay_key: dict, *,
                 chunk_size: int = 64 * 1024, lanes: list[dict] | None = None) -> None:
        self.path = Path(path)
        self._chunk_size = int(chunk_size)
        self._pending = 0  # approx. uncompressed bytes in the open chunk
        self._last_ns = 0
        self._closed = False
        key_json = _dumps(replay_key, sort_keys=True)
        self._file = open(self.path, "wb")
        try:
            # Chunking is driven by us (huge writer chunk_size) so chunks end on step borders.
            self._writer = Writer(self._file, chunk_size=1 << 62, compression=CompressionType.ZSTD)
            self._chunk_out = self._find_chunk_flush()
            self._writer.start(profile="", library=f"corevla.recording/{LIBRARY_IDENTIFIER}")
            self._writer.add_metadata(METADATA_NAME, {"replay_key": key_json})
            self._ids: dict[str, int] = {}
            for topic, (name, schema) in _CHANNELS.items():
                sid = self._writer.register_schema(name, "jsonschema", _dumps(schema).encode())
                self._ids[topic] = self._writer.register_channel(topic, "json", sid)
            self._add("/replay_key", 0, key_json)
            if lanes:
                self._add("/lanes", 0, {"deletions": [], "entities": _lane_entities(lanes)})
            self._flush(sync=True)
        except BaseException:
            self._file.close()
            raise

    def _find_chunk_flush(self):
        """Return the writer's callable that closes the open chunk and writes it out."""
        for name in ("flush", "_Writer__finalize_chunk"):  # public API, else the private one
            if callable(fn := getattr(self._writer, name, None)):
                return fn
        raise RuntimeError("mcap.writer.Writer has neither flush() nor _Writer__finalize_chunk:"
                           " EpisodeRecorder cannot force chunks out with this mcap version")

    def _add(self, topic: str, ns: int, payload: Any, sequence: int = 0) -> None:
        data = payload.encode() if isinstance(payload, str) else _dumps_bytes(payload)
        self._writer.add_message(self._ids[topic], log_time=ns, data=data, publish_time=ns,
                                 sequence=sequence)
        self._pending += len(data) + _MSG_OVERHEAD
        self._last_ns = max(self._last_ns, ns)

    def _flush(self, sync: bool) -> None:
        """Close the open chunk, push it to the OS and, if ``sync``, fsync the file."""
        self._chunk_out()
        self._file.flush()
        if sync:
            os.fsync(self._file.fileno())
        self._pending = 0

    def _begin(self, step: int, time: float) -> int:
        """Validate recorder state and step; return the simulation time [s] in ns."""
        if self._closed:
            raise ValueError(f"recorder for {self.path} is already closed")
        if not 0 <= step < 2**32:
            raise ValueError(f"step must be in [0, 2**32), got {step}")
        return _time_ns(time)

    def log_step(self, step: int, time: float, ego: dict, vehicles: list[dict],
                 action: str | None, action_index: int | None, probs: list[float] | None,
                 policy_version: str, attention: list[list] | None = None) -> None:
        """Record one simulation step on ``/ego``, ``/vehicles`` and (if given) ``/action``.

        Args:
            step: step index (0 <= step < 2**32).
            time: simulation time [s].
            ego: ego state (x, y [m], heading [rad], speed [m/s], acceleration [m/s^2], lane,
                crashed, on_road, ...); keys ``step``/``time`` are taken from the arguments.
            vehicles: dicts {id, kind ("vehicle"|"obstacle"|"ego"), x, y [m], heading [rad],
                speed [m/s], length, width [m], ...}.
            action: action name, or None when no action was taken (no ``/action`` message).
            action_index: index of the action in the action space.
            probs: action probabilities.
            policy_version: version string of the policy that chose the action.
            attention: the policy's attention over the road objects it observed, as
                ``[[uid, weight], ...]`` (a network policy; None otherwise).
        """
        ns = self._begin(step, time)
        ego_msg = {"step": int(step), "time": float(time),
                   **{k: v for k, v in ego.items() if k not in ("step", "time")}}
        stamp = _stamp(ns)
        scene = {"deletions": [], "entities": [_scene_entity(v, stamp) for v in vehicles]}
        self._add("/ego", ns, ego_msg, step)
        self._add("/vehicles", ns, scene, step)
        if action is not None:
            msg = {"step": int(step), "action": str(action),
                   "action_index": None if action_index is None else int(action_index),
                   "probs": None if probs is None else [float(p) for p in probs],
                   "policy_version": str(policy_version)}
            if attention is not None:  # a network policy's: [[uid, weight], ...]
                msg["attention"] = [[str(u), float(w)] for u, w in attention]
            self._add("/action", ns, msg, step)
        if self._pending > self._chunk_size:
            self._flush(sync=False)

    def log_scene(self, step: int, time: float, ego: dict, scene: "CompactScene", action: str | None,
                  action_index: int | None, probs: list[float] | None, policy_version: str,
                  attention: list[list] | None = None) -> None:
        """:meth:`log_step` with the road objects in compact form (see :class:`CompactScene`)."""
        self.log_step(step, time, ego, scene.vehicles(), action, action_index, probs, policy_version, attention)

    def log_failure(self, step: int, time: float, reason: str, severity: float, score: float,
                    detail: dict | None = None) -> None:
        """Record a failure on ``/failure`` and ``/log`` (WARNING), then flush and fsync.

        Args:
            step: step index of the failure.
            time: simulation time [s].
            reason: short machine-readable reason (e.g. "collision").
            severity: severity in the caller's units (higher is worse).
            score: failure-detector score.
            detail: extra JSON-serialisable information.
        """
        ns = self._begin(step, time)
        event = {"step": int(step), "time": float(time), "reason": str(reason),
                 "severity": float(severity), "score": float(score), "detail": dict(detail or {})}
        self._add("/failure", ns, event, step)
        self._add("/log", ns, {
            "timestamp": _stamp(ns), "level": 3, "name": "corevla.actor", "file": "", "line": 0,
            "message": f"failure at step {step}: {reason} (severity={severity!r}, "
                       f"score={score!r}) {_dumps(event['detail'])}"}, step)
        self._flush(sync=True)

    def finish(self, summary: dict) -> None:
        """Write ``/summary``, the index/footer, fsync and close; no-op when already closed.

        Args:
            summary: JSON-serialisable episode summary.
        """
        if self._closed:
            return
        self._add("/summary", self._last_ns, summary)
        self._close()

    def abort(self) -> None:
        """Finish the index and close without a summary; no-op when already closed."""
        if not self._closed:
            log.warning("recording %s aborted without summary", self.path)
            self._close()

    def _close(self) -> None:
        self._closed = True
        try:
            self._writer.finish()  # last chunk, index, footer
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.abort()


@dataclass(frozen=True)
class RecordedEpisode:
    """Content of one episode file as returned by :func:`read_episode`."""

    path: Path
    replay_key: dict | None  # from the metadata record, else the /replay_key message
    steps: list[dict]  # {"step", "time" [s], "ego", "vehicles", "action" (dict or None)}
    failures: list[dict]  # the /failure messages, as logged
    summary: dict | None  # the /summary message, None when missing
    complete: bool  # valid footer/index and a summary
    problem: str | None  # what was wrong (truncated, corrupt, no summary); None when fine
    lanes: tuple[dict, ...] = ()  # the lane markings from /lanes ({"points", "style"}); empty when none


class _Collector:
    """Accumulate decoded messages into steps, failures, summary and replay key."""

    def __init__(self) -> None:
        self.steps: list[dict] = []
        self.failures: list[dict] = []
        self.summary: dict | None = None
        self.key_msg: dict | None = None
        self.key_meta: dict | None = None
        self.lanes: list[dict] = []

    def metadata(self, rec: Metadata) -> None:
        if rec.name == METADATA_NAME and "replay_key" in rec.metadata:
            self.key_meta = json.loads(rec.metadata["replay_key"])

    def message(self, topic: str, msg: Message) -> None:
        data = json.loads(msg.data)
        last = self.steps[-1] if self.steps else None
        if topic == "/ego":
            ego = {k: v for k, v in data.items() if k not in ("step", "time")}
            self.steps.append({"step": data["step"], "time": data["time"], "ego": ego,
                               "vehicles": None, "action": None})
        elif topic == "/vehicles" and last is not None and last["step"] == msg.sequence:
            last["vehicles"] = [_vehicle_from_entity(e) for e in data["entities"]]
        elif topic == "/action" and last is not None and last["step"] == msg.sequence:
            last["action"] = {k: v for k, v in data.items() if k != "step"}
        elif topic == "/failure":
            self.failures.append(data)
        elif topic == "/summary":
            self.summary = data
        elif topic == "/replay_key":
            self.key_msg = data
        elif topic == "/lanes":
            self.lanes = _lanes_from_entities(data.get("entities", []))

    def whole_steps(self) -> list[dict]:
        return [s for s in self.steps if s["vehicles"] is not None]


class _ChunkGuard:
    """Refuses a chunk before it is decompressed (see :data:`MAX_CHUNK_BYTES`); counts what
    the file's chunks decompress to."""

    def __init__(self) -> None:
        self.total = 0

    def check(self, chunk: Chunk, offset: int) -> None:
        """Raise :class:`ValueError` naming the chunk at ``offset`` when it must not be decompressed."""
        where = f"the chunk at byte {offset}"
        if chunk.compression not in _COMPRESSIONS:
            raise ValueError(f"{where} is compressed with {chunk.compression!r}; expected zstd or none")
        size = chunk.uncompressed_size
        if chunk.compression == "zstd":
            try:
                framed = zstandard.get_frame_parameters(chunk.data).content_size
            except zstandard.ZstdError as exc:
                raise ValueError(f"{where}: not a zstd frame ({exc})") from None
            if framed not in _ZSTD_UNKNOWN_SIZES and framed != size:
                raise ValueError(f"{where} declares {size} uncompressed bytes but its zstd frame holds {framed}")
        else:
            size = len(chunk.data)
        if size > MAX_CHUNK_BYTES:
            raise ValueError(f"{where} declares {size} uncompressed bytes; the limit is {MAX_CHUNK_BYTES}")
        self.total += size
        if self.total > MAX_DECOMPRESSED_BYTES:
            raise ValueError(f"the chunks up to {where} decompress to {self.total} bytes; the limit for one episode "
                             f"file is {MAX_DECOMPRESSED_BYTES}")


def _read_indexed(f: io.BytesIO, col: _Collector) -> None:
    """Read via the summary section; raises if the footer/index is missing or corrupt, or a
    chunk it points to must not be decompressed (:class:`_ChunkGuard`)."""
    reader = SeekingReader(f, validate_crcs=True, record_size_limit=len(f.getbuffer()))
    summary = reader.get_summary()
    if summary is None or not summary.chunk_indexes:
        raise ValueError("no summary section / chunk index")
    guard = _ChunkGuard()
    for ci in summary.chunk_indexes:  # the reader reads each chunk exactly here: opcode, length, record
        f.seek(ci.chunk_start_offset + 1 + 8)
        guard.check(Chunk.read(ReadDataStream(f)), ci.chunk_start_offset)
    for rec in reader.iter_metadata():
        col.metadata(rec)
    for _schema, channel, msg in reader.iter_messages(log_time_order=False):
        col.message(channel.topic, msg)


def _read_linear(f: io.BytesIO, path: Path, size: int, col: _Collector) -> str:
    """Read records in file order up to the first damage; returns a problem description."""
    channels: dict[int, Channel] = {}
    good_end = 0  # end offset of the last fully parsed top-level record
    reader = StreamReader(f, validate_crcs=True, record_size_limit=max(size, 1), emit_chunks=True)
    guard = _ChunkGuard()

    def records():
        for rec in reader.records:
            if isinstance(rec, Chunk):  # its records only after the whole chunk, and only once it is checked
                guard.check(rec, good_end)  # the chunk starts where the last record ended
                yield from breakup_chunk(rec, validate_crc=True)
            else:
                yield rec

    try:
        for rec in records():
            if isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Metadata):
                col.metadata(rec)
            elif isinstance(rec, Message) and rec.channel_id in channels:
                col.message(channels[rec.channel_id].topic, rec)
            good_end = f.tell()
    except Exception as exc:  # noqa: BLE001 - any parse error marks the damage point
        if good_end == 0:
            raise RecordingError(f"{path}: MCAP magic but no readable record ({exc!r})") from exc
        if good_end >= size:
            return f"file ends at byte {size} without footer/index (recording not finished)"
        why = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        return f"file truncated or corrupt after byte {good_end} of {size} ({why})"
    return "summary section/index unreadable although the data section is intact"


def read_episode(path: str | os.PathLike) -> RecordedEpisode:
    """Read an episode file, recovering what precedes any truncation or corruption.

    Args:
        path: MCAP file written by :class:`EpisodeRecorder`.

    Raises:
        RecordingError: the file is missing, empty, not MCAP, over :data:`MAX_RECORDING_BYTES`, or
            has no readable record. A chunk that must not be decompressed (see
            :data:`MAX_CHUNK_BYTES`) is damage: what precedes it is recovered.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_RECORDING_BYTES:
            raise RecordingError(f"{path}: {size} bytes is over the {MAX_RECORDING_BYTES}-byte limit of an episode "
                                 "recording")
        data = path.read_bytes()  # episode files are small; BytesIO bounds every read
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read file ({exc})") from exc
    size = len(data)
    if data[:len(_MAGIC)] != _MAGIC:
        what = "an empty file" if size == 0 else f"{size} bytes starting {data[:8]!r}"
        raise RecordingError(f"{path}: not an MCAP episode recording (found {what})")
    col, damage = _Collector(), None
    try:
        if size < 2 * len(_MAGIC) or data[-len(_MAGIC):] != _MAGIC:
            raise ValueError("no trailing MCAP magic")
        _read_indexed(io.BytesIO(data), col)
    except Exception as exc:  # noqa: BLE001 - any failure: fall back to a linear read
        log.debug("indexed read of %s failed (%r); reading linearly", path, exc)
        col = _Collector()
        damage = _read_linear(io.BytesIO(data), path, size, col)
    steps = col.whole_steps()
    problems = [damage] if damage else []
    if col.summary is None:
        problems.append("no episode summary")
    if damage or len(steps) != len(col.steps):
        problems.append(f"recovered {len(steps)} steps and {len(col.failures)} failure(s)")
    problem = "; ".join(problems) or None
    if problem:
        log.info("%s: %s", path, problem)
    key = col.key_meta if col.key_meta is not None else col.key_msg
    return RecordedEpisode(path=path, replay_key=key, steps=steps, failures=col.failures,
                           summary=col.summary, complete=damage is None and col.summary is not None,
                           problem=problem, lanes=tuple(col.lanes))

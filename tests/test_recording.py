"""Tests for corevla.episode.recording: MCAP episode round trip, truncation recovery, kill safety."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from corevla.episode.recording import EpisodeRecorder, RecordingError, read_episode

REPO = Path(__file__).resolve().parents[1]

# Deterministic episode generator; exec'd here and in the subprocess of the kill test.
_GEN = '''
import math, random

def make_step(i):
    rng = random.Random(1000 + i)
    t = i * 0.1
    ego = {"x": 3.7 * t + rng.random(), "y": 4.0 + rng.gauss(0, 0.1),
           "heading": rng.uniform(-0.1, 0.1), "speed": 20 + rng.random() * 5,
           "acceleration": rng.gauss(0, 1), "lane": i % 3, "crashed": i == 30,
           "on_road": True}
    vehicles = [{"id": "ego", "kind": "ego", "x": ego["x"], "y": ego["y"],
                 "heading": ego["heading"], "speed": ego["speed"], "length": 5.0,
                 "width": 2.0}]
    for k in range(4):
        vehicles.append({"id": f"v{k}", "kind": "vehicle" if k < 3 else "obstacle",
                         "x": ego["x"] + 10 * k - 15 + rng.random() / 3,
                         "y": 4.0 * (k % 3), "heading": rng.uniform(-math.pi, math.pi),
                         "speed": 0.0 if k == 3 else rng.uniform(15, 30),
                         "length": 5.0 + k / 7, "width": 2.0})
    probs = [rng.random() for _ in range(5)]
    s = sum(probs)
    probs = [p / s for p in probs]
    idx = max(range(5), key=probs.__getitem__)
    action = None if i == 7 else ["LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER"][idx]
    return dict(step=i, time=t, ego=ego, vehicles=vehicles, action=action,
                action_index=None if action is None else idx,
                probs=None if action is None else probs, policy_version="pv-7")
'''
exec(_GEN)  # defines make_step

KEY = {"env": "highway-v0", "seed": 12345, "config_hash": "abc123", "episode": 4}
FAILURE = dict(reason="collision", severity=0.8, score=0.93, detail={"other": "v1", "ttc": 0.25})
SUMMARY = {"steps": 50, "return": 12.625, "crashed": True, "failures": ["collision"]}


def expected_step(i: int) -> dict:
    """The dict read_episode should return for step i."""
    s = make_step(i)  # noqa: F821 - defined by exec(_GEN)
    action = None if s["action"] is None else {
        "action": s["action"], "action_index": s["action_index"], "probs": s["probs"],
        "policy_version": s["policy_version"]}
    return {"step": i, "time": s["time"], "ego": s["ego"], "vehicles": s["vehicles"],
            "action": action}


def expected_failure(step: int = 30) -> dict:
    return {"step": step, "time": step * 0.1, **FAILURE}


def record(path: Path, n: int = 50, fail_at: int | None = 30, finish: bool = True,
           chunk_size: int = 4096, sizes: list | None = None) -> EpisodeRecorder:
    """Record n steps; `sizes` collects (step, on-disk size after the step)."""
    rec = EpisodeRecorder(path, KEY, chunk_size=chunk_size)
    if sizes is not None:
        sizes.append((-1, os.path.getsize(path)))
    for i in range(n):
        rec.log_step(**make_step(i))  # noqa: F821
        if i == fail_at:
            rec.log_failure(i, i * 0.1, **FAILURE)
        if sizes is not None:
            sizes.append((i, os.path.getsize(path)))
    if finish:
        rec.finish(SUMMARY)
    return rec


def guaranteed_steps(sizes: list, cut: int) -> int:
    """Number of leading steps that were on disk, within the first `cut` bytes, at some point.

    A chunk is written at the end of the step call where the file size jumps, so all steps
    up to such a step j are on disk once the file has that size.
    """
    jumps = [j for (j, size), (_, before) in zip(sizes[1:], sizes) if size > before]
    size_after = dict(sizes)
    return max((j + 1 for j in jumps if size_after[j] <= cut), default=0)


def test_round_trip(tmp_path):
    path = tmp_path / "ep.mcap"
    record(path)
    ep = read_episode(path)
    assert ep.complete and ep.problem is None
    assert ep.path == path
    assert ep.replay_key == KEY
    assert ep.summary == SUMMARY
    assert ep.failures == [expected_failure()]
    assert len(ep.steps) == 50
    for i, step in enumerate(ep.steps):
        assert step == expected_step(i)
    assert ep.steps[7]["action"] is None
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        topics = {c.topic: c.message_encoding for c in summary.channels.values()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert schemas["foxglove.SceneUpdate"] == "jsonschema"
    assert schemas["foxglove.Log"] == "jsonschema"
    assert {"corevla.EgoState", "corevla.Action", "corevla.FailureEvent",
            "corevla.EpisodeSummary", "corevla.ReplayKey"} <= set(schemas)
    assert set(topics.values()) == {"json"}
    assert {"/ego", "/lanes", "/vehicles", "/action", "/failure", "/log", "/summary",
            "/replay_key"} == set(topics)
    assert "corevla.replay_key" in meta


def test_message_layout(tmp_path):
    """Foxglove SceneUpdate / Log layout and timestamps in ns of simulation time."""
    path = tmp_path / "ep.mcap"
    record(path, n=32)
    with open(path, "rb") as f:
        msgs = [(c.topic, m, json.loads(m.data)) for _, c, m in make_reader(f).iter_messages()]
    _, m, scene = next(x for x in msgs if x[0] == "/vehicles" and x[1].sequence == 12)
    assert m.log_time == m.publish_time == int(round(1.2 * 1e9))
    ent = scene["entities"][0]
    assert scene["deletions"] == [] and ent["frame_id"] == "world" and ent["id"] == "ego"
    assert ent["timestamp"] == {"sec": 1, "nsec": 200_000_000}
    cube = ent["cubes"][0]
    assert cube["size"]["z"] == 1.5 and cube["size"]["x"] == 5.0
    q = cube["pose"]["orientation"]
    heading = make_step(12)["ego"]["heading"]  # noqa: F821
    assert q == {"x": 0.0, "y": 0.0, "z": math.sin(heading / 2), "w": math.cos(heading / 2)}
    colors = {e["id"]: tuple(e["cubes"][0]["color"].values()) for e in scene["entities"]}
    assert colors["ego"] != colors["v0"] != colors["v3"] and colors["v0"] == colors["v1"]
    _, m, entry = next(x for x in msgs if x[0] == "/log")
    assert entry["level"] == 3 and entry["name"] == "corevla.actor"
    assert "collision" in entry["message"] and entry["timestamp"] == {"sec": 3, "nsec": 0}
    assert msgs[0][0] == "/replay_key" and msgs[0][2] == KEY


def test_truncated_file_recovers_flushed_steps(tmp_path):
    path = tmp_path / "ep.mcap"
    sizes: list = []
    rec = record(path, finish=False, sizes=sizes)
    flushed_size = dict(sizes)[30]  # the failure at step 30 forced everything out
    data = path.read_bytes()  # what a killed process leaves on disk
    rec.abort()
    assert len(data) >= flushed_size
    offsets = {len(data), flushed_size, flushed_size - 1, flushed_size - 7,
               flushed_size - 200, flushed_size // 2, 2000}
    for cut in sorted(offsets):
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        ep = read_episode(cut_path)
        assert not ep.complete and ep.problem, cut
        assert ep.summary is None
        assert ep.replay_key == KEY
        # every step whose chunk had reached the disk within `cut` bytes must be recovered
        assert len(ep.steps) >= guaranteed_steps(sizes, cut), cut
        for i, step in enumerate(ep.steps):
            assert step == expected_step(i)
        if cut >= flushed_size:
            assert len(ep.steps) >= 31 and ep.failures == [expected_failure()]
        assert "recovered" in ep.problem


def test_aborted_file_has_index_but_no_summary(tmp_path):
    path = tmp_path / "ep.mcap"
    with pytest.raises(KeyError):
        with EpisodeRecorder(path, KEY) as rec:
            for i in range(10):
                rec.log_step(**make_step(i))  # noqa: F821
            raise KeyError("boom")
    ep = read_episode(path)
    assert not ep.complete and "no episode summary" in ep.problem
    assert [s["step"] for s in ep.steps] == list(range(10))
    rec.finish(SUMMARY)  # idempotent after close
    rec.abort()


_CHILD = _GEN + '''
import sys, time
from corevla.episode.recording import EpisodeRecorder
rec = EpisodeRecorder(sys.argv[1], {"seed": 1})
for i in range(20):
    rec.log_step(**make_step(i))
rec.log_failure(19, 1.9, "offroad", 0.5, 0.7)
print("flushed", flush=True)
for i in range(20, 25):
    rec.log_step(**make_step(i))
time.sleep(60)
'''


def _kill_when(script: str, path: Path, marker: str) -> None:
    """Run ``script`` with ``path`` as argument; SIGKILL it once it printed ``marker``."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.Popen([sys.executable, "-c", script, str(path)], cwd=REPO, env=env,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == marker
        time.sleep(0.1)
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
    assert child.returncode == -signal.SIGKILL


def test_sigkill_after_flush_keeps_steps(tmp_path):
    path = tmp_path / "killed.mcap"
    _kill_when(_CHILD, path, "flushed")
    ep = read_episode(path)
    assert not ep.complete and ep.problem
    assert ep.replay_key == {"seed": 1}
    assert len(ep.steps) >= 20
    for i, step in enumerate(ep.steps):
        assert step == expected_step(i)
    assert ep.failures == [{"step": 19, "time": 1.9, "reason": "offroad", "severity": 0.5,
                            "score": 0.7, "detail": {}}]


@pytest.mark.parametrize("content", [b"", b"hello, this is not an mcap file" * 10,
                                     b"\x89MCAP0\r\n", b"\x89MCAP0\r\n\x01\xff\xff"])
def test_unreadable_files_raise(tmp_path, content):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=str(path)):
        read_episode(path)


def test_missing_file_raises(tmp_path):
    with pytest.raises(RecordingError, match="nope.mcap"):
        read_episode(tmp_path / "nope.mcap")


def test_corrupt_middle_recovers_prefix(tmp_path):
    path = tmp_path / "ep.mcap"
    sizes: list = []
    record(path, sizes=sizes)
    data = bytearray(path.read_bytes())
    mid = dict(sizes)[29] + 60  # inside the compressed data of the chunk flushed at step 30
    data[mid:mid + 8] = b"\x00" * 8
    path.write_bytes(bytes(data))
    ep = read_episode(path)
    assert not ep.complete and "corrupt" in ep.problem
    assert ep.replay_key == KEY and guaranteed_steps(sizes[:31], mid) <= len(ep.steps) < 31
    for i, step in enumerate(ep.steps):
        assert step == expected_step(i)


def test_deterministic_bytes(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    record(a)
    record(b)
    assert a.read_bytes() == b.read_bytes()


def test_closed_recorder_rejects_steps(tmp_path):
    rec = record(tmp_path / "ep.mcap", n=3, fail_at=None)
    with pytest.raises(ValueError):
        rec.log_step(**make_step(3))  # noqa: F821


def test_numpy_values_are_recorded_as_plain_json(tmp_path):
    np = pytest.importorskip("numpy")
    path = tmp_path / "np.mcap"
    ego = {"x": np.float64(1.25), "y": np.float32(0.1), "heading": 0.0, "speed": np.float64(20),
           "acceleration": 0.0, "lane": np.int64(2), "crashed": np.bool_(False), "on_road": True,
           "pos": np.array([1.25, 0.5])}
    veh = {"id": "v0", "kind": "vehicle", "x": np.float64(3.5), "y": np.float32(4.0),
           "heading": np.float64(0.3), "speed": np.float64(22.5), "length": 5.0, "width": 2.0}
    with EpisodeRecorder(path, {"seed": np.int64(3)}) as rec:
        rec.log_step(np.int64(0), np.float64(0.0), ego, [veh], "IDLE", np.int64(1),
                     np.array([0.25, 0.75], dtype=np.float32), "pv")
        rec.finish({"return": np.float64(1.5)})
    ep = read_episode(path)
    assert ep.complete and ep.replay_key == {"seed": 3}
    step = ep.steps[0]
    assert step["ego"] == {**{k: v for k, v in ego.items() if k != "pos"}, "pos": [1.25, 0.5]}
    assert step["vehicles"] == [veh]
    assert step["action"]["probs"] == [0.25, 0.75] and step["action"]["action_index"] == 1
    assert ep.summary == {"return": 1.5}


# -- the writer process -----------------------------------------------------------------------
def _compact(vehicles):
    import numpy as np

    from corevla.episode.recording import CompactScene

    return CompactScene(ids=tuple(v["id"] for v in vehicles), kinds=tuple(v["kind"] for v in vehicles),
                        values=np.array([[v[k] for k in CompactScene.FIELDS] for v in vehicles]))


def test_writer_process_writes_the_same_bytes_as_the_in_process_recorder(tmp_path):
    from corevla.episode.writer import RecordingWriter

    with RecordingWriter() as writer:
        for name in ("a", "b"):  # two episodes through one writer
            rec = writer.open(tmp_path / f"{name}.mcap", KEY)
            for i in range(40):
                s = make_step(i)  # noqa: F821
                rec.log_scene(s["step"], s["time"], s["ego"], _compact(s["vehicles"]), s["action"],
                              s["action_index"], s["probs"], s["policy_version"])
            rec.log_failure(39, 3.9, **FAILURE)
            rec.finish(SUMMARY)
            assert (tmp_path / f"{name}.mcap").is_file()  # finish returns once the file is closed
        bad = writer.open(tmp_path / "bad.mcap", KEY)
        s = make_step(0)  # noqa: F821
        broken = _compact([{k: v for k, v in s["vehicles"][0].items()}])
        bad.log_scene(-1, 0.0, s["ego"], broken, None, None, None, "pv")  # a step index the recorder refuses
        with pytest.raises(RecordingError, match="step must be in"):
            bad.finish(SUMMARY)
        rec = writer.open(tmp_path / "after.mcap", KEY)  # the writer keeps serving
        rec.finish(SUMMARY)
        assert writer.cpu_seconds() > 0
    with EpisodeRecorder(tmp_path / "ref.mcap", KEY) as ref:
        for i in range(40):
            ref.log_step(**make_step(i))  # noqa: F821
        ref.log_failure(39, 3.9, **FAILURE)
        ref.finish(SUMMARY)
    data = (tmp_path / "ref.mcap").read_bytes()
    assert (tmp_path / "a.mcap").read_bytes() == data == (tmp_path / "b.mcap").read_bytes()
    assert read_episode(tmp_path / "after.mcap").complete


_WRITER_CHILD = _GEN + '''
import sys, time
import numpy as np
from corevla.episode.recording import CompactScene
from corevla.episode.writer import RecordingWriter
writer = RecordingWriter()
rec = writer.open(sys.argv[1], {"seed": 2})
for i in range(25):
    s = make_step(i)
    v = s["vehicles"]
    scene = CompactScene(ids=tuple(x["id"] for x in v), kinds=tuple(x["kind"] for x in v),
                         values=np.array([[x[k] for k in CompactScene.FIELDS] for x in v]))
    rec.log_scene(s["step"], s["time"], s["ego"], scene, s["action"], s["action_index"], s["probs"], s["policy_version"])
rec.log_failure(24, 2.4, "offroad", 0.5, 0.7)
print("sent", flush=True)
time.sleep(60)
'''


def test_writer_closes_the_file_when_its_actor_is_killed(tmp_path):
    path = tmp_path / "orphan.mcap"
    _kill_when(_WRITER_CHILD, path, "sent")
    deadline = time.time() + 30
    while True:  # the writer reads the rest of the pipe, then the end of it, and closes the file
        try:  # the writer may have opened the file and not yet written its header
            ep = read_episode(path) if path.exists() else None
        except RecordingError:
            ep = None
        if ep is not None and ep.problem == "no episode summary" or time.time() > deadline:
            break
        time.sleep(0.2)
    assert ep is not None and len(ep.steps) == 25, ep and ep.problem
    for i, step in enumerate(ep.steps):
        assert step == expected_step(i)
    assert ep.failures[0]["reason"] == "offroad" and ep.summary is None

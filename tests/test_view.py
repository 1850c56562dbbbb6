"""Seeing the loop: Rerun recordings of real episodes, of a real takeover's two futures and of a
round; the Foxglove schemas of the episode MCAP and its conversion by ``rerun mcap convert``;
clear errors (never a traceback) for damaged and foreign files; the live stream of a run.

Nothing is mocked: real highway-env episodes, a real oracle takeover, Rerun's own reader on
the ``.rrd`` files the command writes, Rerun's own binary for the conversion and the live
stream.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from rerun.chunk import RrdReader

from corevla.config import CorevlaConfig
from corevla.episode.recording import EpisodeRecorder, read_episode
from corevla.episode.rollout import run_episode
from corevla.policy.builtin import NetworkPolicy, make_policy
from corevla.policy.network import build_policy, observation_spec
from corevla.scenarios.suite import ScenarioSuite
from corevla.takeover import Claim
from takeover.oracle import oracle_answer
from corevla.transport import free_port
from tests.conftest import squash, stop_rerun_server

DETECTORS = CorevlaConfig().detectors
RERUN = Path(sys.executable).with_name("rerun")  # the viewer binary rerun-sdk installs


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    """A real failure (idm crashes in cut-in, collection seed 0) and a network policy's episode
    (probabilities and attention recorded), both as MCAP; the oracle's takeover of the failure."""
    d = tmp_path_factory.mktemp("episodes")
    suite = ScenarioSuite.default()
    failure = run_episode(suite.get("cut-in"), 0, make_policy("idm"), DETECTORS, record_dir=d / "idm")
    assert failure.failure_report is not None and not failure.success
    fam = suite.get("stalled-reveal")
    net = NetworkPolicy(build_policy(observation_spec(suite), seed=1), "net-1", "test")
    network = run_episode(fam, fam.seeds.collection[0], net, DETECTORS, record_dir=d / "net", max_steps=30)
    assert network.steps >= 5
    report = failure.failure_report
    claim = Claim(item_id=report.episode_id, lease_id="l", lease_expires=0, attempts=1, report=report,
                  takeover_before_s=3.0)
    record = oracle_answer(claim, suite, DETECTORS, worker_id="oracle-test")
    takeover = d / "takeover.json"  # the shape `corevla queue show ID --json` gives an answered item
    takeover.write_text(json.dumps({"report": report.model_dump(mode="json", by_alias=True),
                                    "record": record.model_dump(mode="json", by_alias=True)}))
    return {"failure": failure, "network": network, "takeover": takeover, "record": record, "report": report}


def _archetypes(rrd: Path) -> dict[str, set[str]]:
    """entity path -> the Rerun archetypes logged there, read back with Rerun's own reader."""
    out: dict[str, set[str]] = {}
    for col in RrdReader(rrd).store().schema().component_columns():
        if col.archetype:
            out.setdefault(col.entity_path, set()).add(col.archetype.rsplit(".", 1)[-1])
    return out


def _first_time_s(rrd: Path, entity: str) -> float:
    times = []
    for chunk in RrdReader(rrd).store().stream().to_chunks():
        if chunk.entity_path == entity and not chunk.is_static:
            times += [t.total_seconds() for t in chunk.to_record_batch().column("sim_time").to_pylist()
                      if t is not None]
    return min(times)


def test_an_episode_view_holds_the_scene_the_series_and_the_log(cli, episodes, tmp_path):
    out = tmp_path / "failure.rrd"
    r = cli("view", episodes["failure"].mcap_path, "--save", out)
    assert r.returncode == 0, r.stderr
    got = _archetypes(out)
    for entity, arch in {"/world/lanes": "LineStrips2D", "/world/path": "LineStrips2D", "/world/ego": "Boxes2D",
                         "/world/observed": "Boxes2D", "/world/unobserved": "Boxes2D",
                         "/world/failure_object": "Boxes2D", "/plots/episode/speed": "Scalars",
                         "/plots/episode/acceleration": "Scalars", "/plots/episode/jerk": "Scalars",
                         "/log": "TextLog"}.items():
        assert arch in got.get(entity, set()), (entity, sorted(got))
    # A network policy's episode also carries its action probabilities and its attention.
    net = tmp_path / "network.rrd"
    r = cli("view", episodes["network"].mcap_path, "--save", net)
    assert r.returncode == 0, r.stderr
    got = _archetypes(net)
    assert {"/policy/probs/IDLE", "/policy/probs/FASTER"} <= set(got) and got["/policy/probs/IDLE"] == {"Scalars"}
    assert "BarChart" in got["/policy/attention"] and "LineStrips2D" in got["/world/attention"]
    ep = read_episode(episodes["network"].mcap_path)
    att = ep.steps[0]["action"]["attention"]
    assert att[0][0] == "ego" and [u for u, _ in att[1:]] == ep.steps[0]["ego"]["observed"][:len(att) - 1]
    assert abs(sum(w for _, w in att) - 1.0) < 1e-5  # a softmax over the observation's present slots


def test_a_takeover_view_draws_both_futures_from_the_takeover_step(cli, episodes, tmp_path):
    out = tmp_path / "takeover.rrd"
    r = cli("view", episodes["takeover"], "--save", out)
    assert r.returncode == 0, r.stderr
    got = _archetypes(out)
    for entity in ("/world/policy/path", "/world/takeover/path"):
        assert "LineStrips2D" in got[entity]
    for entity in ("/world/before/ego", "/world/policy/ego", "/world/takeover/ego", "/world/takeover/attention_target",
                   "/world/policy/failure_object"):
        assert "Boxes2D" in got[entity], entity
    assert {"/plots/policy/speed", "/plots/takeover/speed"} <= set(got)
    record, report = episodes["record"], episodes["report"]
    freq = report.replay_key.config["policy_frequency"]
    start_s = record.start_step / freq
    # Both futures start at the takeover step; before it there is one shared past.
    assert _first_time_s(out, "/world/policy/ego") == pytest.approx(start_s)
    assert _first_time_s(out, "/world/takeover/ego") == pytest.approx(start_s)
    assert _first_time_s(out, "/world/before/ego") == 0.0
    from corevla.viz.takeover import divergence_step, load_takeover_file, view_takeover

    _, _, facts = view_takeover(*load_takeover_file(episodes["takeover"]), ScenarioSuite.default(), DETECTORS)
    assert facts["policy_success"] is False and facts["takeover_success"] is True
    assert facts["divergence_step"] == divergence_step(report, record) >= record.start_step
    assert facts["policy_steps"] == len(report.replay_key.actions)  # the replay is the reported episode


def test_damaged_and_foreign_files_get_a_clear_error_or_what_survived(cli, episodes, tmp_path):
    ep = read_episode(episodes["network"].mcap_path)  # re-recorded in small chunks: a cut leaves whole steps
    src = tmp_path / "small-chunks.mcap"
    with EpisodeRecorder(src, ep.replay_key, chunk_size=1024, lanes=list(ep.lanes)) as rec:
        for s in ep.steps:
            a = s["action"] or {}
            rec.log_step(s["step"], s["time"], s["ego"], s["vehicles"], a.get("action"), a.get("action_index"),
                         a.get("probs"), a.get("policy_version", ""), a.get("attention"))
        rec.finish(ep.summary)
    data = src.read_bytes()
    trunc = tmp_path / "truncated.mcap"
    trunc.write_bytes(data[:len(data) * 2 // 3])
    left = read_episode(trunc)
    assert 0 < len(left.steps) < len(ep.steps)
    r = cli("view", trunc, "--save", tmp_path / "truncated.rrd")
    assert r.returncode == 0, r.stderr  # what survived is viewed, with a warning
    assert "viewing what survived" in squash(r.stderr) and "Traceback" not in r.stderr
    assert "Boxes2D" in _archetypes(tmp_path / "truncated.rrd")["/world/ego"]
    (tmp_path / "header-only.mcap").write_bytes(data[:300])  # nothing but the header survived
    r = cli("view", tmp_path / "header-only.mcap", "--save", tmp_path / "x.rrd")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    foreign = tmp_path / "foreign.mcap"  # a valid MCAP file from another tool
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("other.Thing", "jsonschema", b"{}")
        cid = w.register_channel("/thing", "json", sid)
        w.add_message(cid, log_time=0, data=b"{}", publish_time=0)
        w.finish()
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    for path, says in ((foreign, "no episode steps"), (junk, "not an MCAP episode recording"),
                       (tmp_path / "missing.mcap", "no such file")):
        r = cli("view", path, "--save", tmp_path / "x.rrd")
        assert r.returncode == 2 and says in squash(r.stderr) and "Traceback" not in r.stderr, r.stderr
    r = cli("view", episodes["failure"].mcap_path, "--save", tmp_path / "x.png")
    assert r.returncode == 2 and "ending in .rrd" in squash(r.stderr)
    r = cli("view", "--takeover", "nope", "--workdir", tmp_path / "empty")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr


def test_the_episode_mcap_declares_foxglove_schemas_and_converts_with_rerun(episodes, tmp_path):
    path = Path(episodes["failure"].mcap_path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    by_topic = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert by_topic["/vehicles"] == by_topic["/lanes"] == "foxglove.SceneUpdate"
    assert by_topic["/log"] == "foxglove.Log"
    lanes = read_episode(path).lanes
    assert lanes and all(len(ln["points"]) >= 2 for ln in lanes) and {ln["style"] for ln in lanes} <= {
        "continuous", "striped"}
    if not RERUN.is_file():
        pytest.skip(f"the rerun binary is not beside {sys.executable} (rerun-sdk installs it there)")
    out = tmp_path / "converted.rrd"
    r = subprocess.run([str(RERUN), "mcap", "convert", str(path), "-o", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert {"/vehicles", "/lanes", "/log", "/ego"} <= set(RrdReader(out).store().schema().entity_paths())



def test_a_run_streams_its_actors_live_to_a_viewer(cli, tmp_path):
    """``corevla run --rerun --rerun-url``: a Rerun server on loopback saving what it receives."""
    if not RERUN.is_file():
        pytest.skip(f"the rerun binary is not beside {sys.executable} (rerun-sdk installs it there)")
    port, saved, log = free_port(), tmp_path / "live.rrd", tmp_path / "rerun.log"
    # its log goes to a file: a pipe nobody reads fills up and blocks the server, which then never exits
    with open(log, "wb") as err:  # the server holds its own copy of the descriptor
        server = subprocess.Popen([str(RERUN), "--save", str(saved), "--port", str(port), "--bind", "127.0.0.1"],
                                  stdout=subprocess.DEVNULL, stderr=err)
    try:
        time.sleep(1.0)
        r = cli("run", "--collect-only", "--episodes", "1", "--actors", "1", "--workdir", tmp_path / "wd",
                "--set", "actor.policy=idm", "--set", "scenarios.mix={cut-in: 1}", "--rerun",
                "--rerun-url", f"rerun+http://127.0.0.1:{port}/proxy", timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
    finally:
        finished = stop_rerun_server(server)
    assert finished, f"the rerun server did not stop on SIGINT or SIGTERM: {log.read_text()[-2000:]}"
    entities = {c.entity_path for c in RrdReader(saved).stream().to_chunks()}
    assert {"/actors/actor-0/world/vehicles", "/actors/actor-0/world/lanes", "/actors/actor-0/speed",
            "/actors/actor-0/log"} <= entities, sorted(entities)
    shutil.rmtree(tmp_path / "wd", ignore_errors=True)

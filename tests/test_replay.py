"""Replay keys: bit-exact re-simulation across processes, divergence and version reports."""

from __future__ import annotations

import json
from importlib import metadata

import pytest

from corevla.episode.rollout import run_episode
from conftest import squash
from corevla.config import DetectorsSection
from corevla.errors import ReplayError, NotFoundError
from corevla.policy.builtin import FASTER, LANE_LEFT, LANE_RIGHT, SLOWER, make_policy
from corevla.replay import TrajectoryDigest, package_versions, replay_env, state_bytes, verify
from corevla.schemas import FailureReport, ReplayKey
from corevla.replay_source import load_replay_source

ROLL_FAMILY, ROLL_SEED = "cut-in", 1  # constant policy: near miss, then a collision at step 7


@pytest.fixture(scope="module")
def long_episode():
    """A 37-step nominal episode (IDM on merge-ramp seed 1) and its replay key."""
    from corevla.scenarios.suite import ScenarioSuite

    fam = ScenarioSuite.default().get("merge-ramp")
    res = run_episode(fam, 1, make_policy("idm"), DetectorsSection())
    assert res.steps >= 30 and len(res.replay_key.actions) == res.steps
    return res


def _other_action(a: int) -> int:
    """An action that certainly changes the next state of a cruising ego."""
    return SLOWER if a != SLOWER else FASTER


# -- across processes ---------------------------------------------------------------------------
def test_same_key_same_digest_in_separate_processes(cli, cli_popen, tmp_path):
    args = ("rollout", "--scenario", ROLL_FAMILY, "--seed", ROLL_SEED, "--policy", "constant", "--json")
    procs = [cli_popen(*args), cli_popen(*args)]
    outs = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=120)
        assert p.returncode == 0, stderr
        assert "Traceback" not in stderr
        outs.append(stdout)
    a, b = (json.loads(o) for o in outs)
    assert a["digest"] == b["digest"] and len(a["digest"]) == 64
    assert a["steps"] == b["steps"] > 0
    # The episode is flagged, so a failure report (with the replay key) exists.
    assert a["failure_report"] is not None and a["failure_reason"] == "collision"
    ka, kb = a["failure_report"]["replay_key"], b["failure_report"]["replay_key"]
    assert ka == kb
    assert ka["digest"] == a["digest"] and len(ka["step_digests"]) == a["steps"] + 1
    report = FailureReport.model_validate(a["failure_report"])
    assert report.episode_id == report.replay_key.episode_id

    # A third process re-simulates the saved rollout output.
    saved = tmp_path / "rollout.json"
    saved.write_text(outs[0])
    r = cli("replay", saved, "--json")
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    doc = json.loads(r.stdout)
    assert doc["matched"] is True and doc["first_divergence"] is None
    assert doc["digest"] == doc["expected_digest"] == a["digest"]
    assert doc["steps"] == a["steps"] and doc["family"] == ROLL_FAMILY and doc["seed"] == ROLL_SEED
    assert doc["version_mismatch"] == {}

    # The bare replay key works as well.
    key_file = tmp_path / "key.json"
    key_file.write_text(json.dumps(ka))
    r = cli("replay", key_file)
    assert r.returncode == 0, r.stderr
    assert "match" in r.stdout and a["digest"][:16] in r.stdout


def test_in_process_replay_matches_the_rollout(long_episode):
    res = verify(long_episode.replay_key)
    assert res.matched and res.first_divergence is None
    assert res.digest == long_episode.digest == long_episode.replay_key.digest
    assert res.steps == long_episode.steps


def test_replay_sources_accept_key_report_and_rollout_json(tmp_path, suite):
    fam = suite.get(ROLL_FAMILY)
    res = run_episode(fam, ROLL_SEED, make_policy("constant"), DetectorsSection(), record_dir=tmp_path / "rec")
    assert res.failure_report is not None
    docs = {"key.json": res.replay_key.model_dump(mode="json", by_alias=True),
            "report.json": res.failure_report.model_dump(mode="json", by_alias=True),
            "rollout.json": res.to_json()}
    for name, doc in docs.items():
        path = tmp_path / name
        path.write_text(json.dumps(doc))
        src = load_replay_source(path)
        assert src.key == res.replay_key, name
        assert src.complete and src.problem is None
    src = load_replay_source(res.mcap_path)
    assert src.key == res.replay_key and src.complete
    assert verify(src.key, suite).matched


def test_replay_source_errors(tmp_path):
    with pytest.raises(ReplayError, match="no such file"):
        load_replay_source(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ReplayError, match="as JSON"):
        load_replay_source(bad)
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"family": "cut-in"}))
    with pytest.raises(ReplayError, match="not a replay key"):
        load_replay_source(other)


# -- divergence ---------------------------------------------------------------------------------
@pytest.mark.parametrize("index", [0, 10, -1])
def test_tampered_action_names_the_first_diverging_step(long_episode, index):
    key = long_episode.replay_key
    k = index % len(key.actions)
    actions = list(key.actions)
    actions[k] = _other_action(actions[k])
    bad = key.model_copy(update={"actions": actions})
    res = verify(bad)
    assert res.matched is False
    assert res.first_divergence is not None
    assert 0 < res.first_divergence <= k + 1
    assert res.first_divergence == k + 1  # the state right after the tampered action
    assert res.digest != key.digest and res.expected_digest == key.digest


def test_tampered_lane_change_diverges(long_episode):
    key = long_episode.replay_key
    actions = list(key.actions)
    k = 5
    actions[k] = LANE_LEFT if actions[k] != LANE_LEFT else LANE_RIGHT
    res = verify(key.model_copy(update={"actions": actions}))
    assert not res.matched and 0 < res.first_divergence <= k + 1


def test_tampered_step_digest_is_found(long_episode):
    key = long_episode.replay_key
    digests = list(key.step_digests)
    digests[7] = "0" * 16
    res = verify(key.model_copy(update={"step_digests": digests}))
    assert not res.matched and res.first_divergence == 7


def test_cli_reports_a_tampered_key(long_episode, cli, tmp_path):
    key = long_episode.replay_key
    actions = list(key.actions)
    actions[3] = _other_action(actions[3])
    path = tmp_path / "tampered.json"
    path.write_text(key.model_copy(update={"actions": actions}).model_dump_json(by_alias=True))
    r = cli("replay", path)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    assert "mismatch" in r.stdout and "first diverging step 4" in squash(r.stdout)


def test_replay_env_stops_at_a_step(long_episode):
    key = long_episode.replay_key
    env, obs, digest = replay_env(key, steps=12)
    try:
        assert digest.steps == key.step_digests[:13]
        assert obs.shape == (5, 8, 7)
        assert env.time == pytest.approx(12 * 0.5)
    finally:
        env.close()
    with pytest.raises(ReplayError, match="cannot replay"):
        replay_env(key, steps=len(key.actions) + 1)


def test_replay_of_an_unknown_family_names_the_known_ones(long_episode):
    key = long_episode.replay_key.model_copy(update={"family": "vanished-family"})
    with pytest.raises(NotFoundError, match="merge-ramp"):
        verify(key)


# -- package versions ---------------------------------------------------------------------------
def test_version_mismatch_names_highway_env_and_still_replays(long_episode):
    key = long_episode.replay_key
    assert key.versions == package_versions()
    assert key.versions["highway-env"] == metadata.version("highway-env")
    old = key.model_copy(update={"versions": {**key.versions, "highway-env": "0.0.1"}})
    res = verify(old)
    assert set(res.version_mismatch) == {"highway-env"}
    assert res.version_mismatch["highway-env"] == ("0.0.1", metadata.version("highway-env"))
    assert res.matched  # the simulation itself did not change
    assert res.to_dict()["version_mismatch"] == {
        "highway-env": {"recorded": "0.0.1", "here": metadata.version("highway-env")}}


def test_cli_warns_about_a_version_mismatch(long_episode, cli, tmp_path):
    key = long_episode.replay_key
    old = key.model_copy(update={"versions": {**key.versions, "highway-env": "0.0.1"}})
    path = tmp_path / "old.json"
    path.write_text(old.model_dump_json(by_alias=True))
    r = cli("replay", path)
    assert r.returncode == 0, r.stderr
    err = squash(r.stderr)
    assert "warning" in err and "highway-env 0.0.1" in err and metadata.version("highway-env") in err
    assert "match" in r.stdout


# -- digests and keys ---------------------------------------------------------------------------
def test_state_bytes_and_digest_chain(clear_env):
    env = clear_env(ego={"speed": 20.0, "lane": 1})
    before = state_bytes(env)
    chain = TrajectoryDigest()
    d0 = chain.update(env)
    env.step(1)
    after = state_bytes(env)
    assert before != after and len(before) == len(after) == 8 + 6 * 8 * len(env.road.vehicles)
    d1 = chain.update(env)
    assert chain.steps == [d0, d1] and d0 != d1 and len(d0) == 16
    assert chain.hexdigest.startswith(d1) and len(chain.hexdigest) == 64
    # The same states, in a fresh env, give the same chain.
    twin = clear_env(ego={"speed": 20.0, "lane": 1})
    again = TrajectoryDigest()
    again.update(twin)
    twin.step(1)
    again.update(twin)
    assert again.steps == chain.steps and again.hexdigest == chain.hexdigest


def test_episode_id_is_stable_and_depends_on_what_determines_the_episode(long_episode):
    key = long_episode.replay_key
    same = ReplayKey.model_validate_json(key.model_dump_json(by_alias=True))
    assert same.episode_id == key.episode_id and len(key.episode_id) == 24
    assert key.model_copy(update={"seed": key.seed + 1}).episode_id != key.episode_id
    assert key.model_copy(update={"actions": key.actions[:-1]}).episode_id != key.episode_id
    # Versions and digests are not part of the identity.
    assert key.model_copy(update={"versions": {}}).episode_id == key.episode_id


# -- wire schemas -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def failure_report():
    from corevla.scenarios.suite import ScenarioSuite

    fam = ScenarioSuite.default().get(ROLL_FAMILY)
    res = run_episode(fam, ROLL_SEED, make_policy("constant"), DetectorsSection(), sender="actor-7")
    assert res.failure_report is not None
    return res.failure_report


def test_failure_report_round_trips(failure_report):
    from corevla.schemas import decode, encode

    data = encode(failure_report)
    assert isinstance(data, bytes) and b'"schema":"corevla.failure_report/1"' in data
    back = decode(data, FailureReport)
    assert back == failure_report
    assert back.replay_key == failure_report.replay_key and back.sender == "actor-7"
    assert decode(data.decode(), FailureReport) == failure_report  # str works too
    assert verify(back.replay_key).matched


@pytest.mark.parametrize("data", [b"garbage", b"", b"{}", b"[1, 2]", b'{"schema": "corevla.failure_report/1"}'])
def test_decode_of_garbage_raises_wire_error(data):
    from corevla.schemas import WireError, decode

    with pytest.raises(WireError, match="malformed FailureReport"):
        decode(data, FailureReport)


def test_decode_refuses_the_wrong_schema_and_extra_fields(failure_report):
    from corevla.schemas import EpisodeSummary, WireError, decode, encode

    data = encode(failure_report)
    with pytest.raises(WireError, match="EpisodeSummary"):
        decode(data, EpisodeSummary)
    doc = json.loads(data)
    doc["schema"] = "corevla.failure_report/2"
    with pytest.raises(WireError, match="schema"):
        decode(json.dumps(doc), FailureReport)
    doc = json.loads(data)
    doc["smuggled"] = 1
    with pytest.raises(WireError, match="smuggled"):
        decode(json.dumps(doc), FailureReport)
    doc = json.loads(data)
    doc["severity"] = 3.0
    with pytest.raises(WireError, match="severity"):
        decode(json.dumps(doc), FailureReport)


def test_oversized_messages_raise_wire_error(failure_report):
    from corevla.schemas import MAX_MESSAGE_BYTES, WireError, decode, encode

    with pytest.raises(WireError, match="over the"):
        decode(b" " * (MAX_MESSAGE_BYTES + 1), FailureReport)
    big = failure_report.model_copy(update={"metrics": {"blob": "x" * MAX_MESSAGE_BYTES}})
    with pytest.raises(WireError, match="limit"):
        encode(big)
    # Just under the limit is fine both ways.
    room = MAX_MESSAGE_BYTES - len(encode(failure_report.model_copy(update={"metrics": {"blob": ""}})))
    fits = failure_report.model_copy(update={"metrics": {"blob": "x" * room}})
    data = encode(fits)
    assert len(data) == MAX_MESSAGE_BYTES
    assert decode(data, FailureReport) == fits


# -- the long sweep (opt-in: pytest -m slow) ------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("policy", ["idm", "constant", "random"])
def test_every_family_replays_bit_for_bit(suite, policy):
    for fam in suite:
        for seed in list(fam.seeds.gate[:3]):
            res = run_episode(fam, seed, make_policy(policy), DetectorsSection())
            check = verify(res.replay_key, suite)
            assert check.matched, (fam.name, seed, policy, check.first_divergence)

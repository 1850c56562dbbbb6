"""The ``corevla`` command line, run as a real subprocess."""

from __future__ import annotations

import json
import os
import textwrap
from pathlib import Path

import pytest
import yaml

from corevla.episode.recording import read_episode
from conftest import squash
from corevla.scenarios.suite import ScenarioSuite

ROLLOUT_KEYS = {"family", "seed", "success", "failure_reason", "steps", "digest", "mcap_path", "failure_report"}


def no_traceback(r) -> None:
    assert "Traceback" not in r.stdout and "Traceback" not in r.stderr, r.stderr


# -- help -----------------------------------------------------------------------------------
SUBCOMMANDS = [(), ("run",), ("actor",), ("rollout",), ("replay",), ("scenarios",), ("scenarios", "list"),
               ("scenarios", "show"), ("config",), ("config", "show")]


def test_help_of_every_command(cli_popen):
    procs = {sub: cli_popen(*sub, "--help") for sub in SUBCOMMANDS}
    for sub, p in procs.items():
        stdout, stderr = p.communicate(timeout=60)
        assert p.returncode == 0, (sub, stderr)
        assert "Usage" in stdout, sub
        assert "Traceback" not in stderr
        assert ("corevla " + " ".join(sub)).strip() in squash(stdout)


def test_help_lists_the_options(cli):
    r = cli("rollout", "--help")
    for opt in ("--scenario", "--seed", "--policy", "--record", "--json", "--set", "--workdir", "--config"):
        assert opt in r.stdout
    r = cli("--help")
    for sub in ("run", "actor", "rollout", "replay", "scenarios", "config"):
        assert sub in r.stdout


# -- scenarios / config -----------------------------------------------------------------------
def test_scenarios_list_json(cli):
    r = cli("scenarios", "list", "--json")
    assert r.returncode == 0, r.stderr
    fams = json.loads(r.stdout)
    kinds = [f["kind"] for f in fams]
    assert kinds.count("nominal") >= 2 and kinds.count("long-tail") >= 6
    assert [f["name"] for f in fams] == ScenarioSuite.default().names()
    for f in fams:
        assert f["description"] and f["success"]
        sizes = f["seed_sets"]
        assert set(sizes) == {"collection", "gate", "report"} and all(n > 0 for n in sizes.values())


def test_scenarios_list_table(cli):
    r = cli("scenarios", "list")
    assert r.returncode == 0, r.stderr
    for name in ScenarioSuite.default().names():
        assert name in r.stdout


def test_scenarios_list_with_a_user_family(cli, tmp_path):
    pkg = tmp_path / "userpkg"
    pkg.mkdir()
    (pkg / "corevla_cli_family.py").write_text(textwrap.dedent('''
        from corevla.scenarios.base import CorevlaEnv
        from corevla.scenarios.suite import FamilyKind, ScenarioFamily

        class Env(CorevlaEnv):
            pass

        FAMILY = ScenarioFamily("cli-user-family", FamilyKind.NOMINAL, "from the user", "drive", Env)
    '''))
    env = {"PYTHONPATH": os.pathsep.join([str(pkg), os.environ.get("PYTHONPATH", "")])}
    r = cli("scenarios", "list", "--json", "--set", "scenarios.extra=[corevla_cli_family:FAMILY]", env=env)
    assert r.returncode == 0, r.stderr
    fams = {f["name"]: f for f in json.loads(r.stdout)}
    assert fams["cli-user-family"]["source"] == "corevla_cli_family:FAMILY"
    assert fams["cli-user-family"]["kind"] == "nominal"
    r = cli("scenarios", "show", "cli-user-family", "--json", "--set", "scenarios.extra=[corevla_cli_family:FAMILY]",
            env=env)
    assert r.returncode == 0 and json.loads(r.stdout)["parameters"] == [], r.stderr  # declared: none
    # And a rollout on it.
    r = cli("rollout", "--scenario", "cli-user-family", "--max-steps", "3", "--json",
            "--set", "scenarios.extra=[corevla_cli_family:FAMILY]", env=env)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["steps"] == 3


def test_scenarios_show_lists_the_declared_parameters(cli):
    r = cli("scenarios", "show", "stalled-reveal", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    by = {p["name"]: p for p in doc["parameters"]}
    assert by["scenario.stall_ahead"] == {"name": "scenario.stall_ahead", "distribution": "uniform",
                                          "support": "[100, 170)", "units": "m",
                                          "doc": "the stalled car, ahead of the ego"}
    assert "drawn with probability 0.85" in by["scenario.box_left"]["support"]
    table = cli("scenarios", "show", "cut-in")
    assert table.returncode == 0 and "scenario.brake_to" in table.stdout and "m/s²" in table.stdout
    unknown = cli("scenarios", "show", "cut-inn")
    assert unknown.returncode == 2 and "unknown scenario family 'cut-inn'" in squash(unknown.stderr)
    assert "Did you mean cut-in" in squash(unknown.stderr)
    no_traceback(unknown)


def test_config_show_reports_every_problem(cli):
    r = cli("config", "show", "--set", "actor.count=0", "--set", "nope=1")
    assert r.returncode == 2
    no_traceback(r)
    err = squash(r.stderr)
    assert "2 problem(s)" in err
    assert "actor.count" in err and "(got 0)" in err
    assert "nope: unknown key" in err and "allowed keys here: run, zenoh, scenarios, detectors, actor" in err
    assert r.stdout == ""


def test_config_show_prints_the_resolved_yaml(cli, tmp_path):
    r = cli("config", "show", "--set", "actor.count=4", "--workdir", tmp_path / "wd")
    assert r.returncode == 0, r.stderr
    doc = yaml.safe_load(r.stdout)
    assert doc["actor"]["count"] == 4
    assert doc["run"]["workdir"] == str(tmp_path / "wd")


# -- rollout ----------------------------------------------------------------------------------
def test_rollout_json_and_recording(cli, tmp_path):
    rec = tmp_path / "rec"
    r = cli("rollout", "--scenario", "hard-brake", "--seed", "2", "--policy", "constant", "--json", "--record", rec)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1  # one JSON object, nothing else on stdout
    doc = json.loads(lines[0])
    assert ROLLOUT_KEYS <= set(doc)
    assert doc["family"] == "hard-brake" and doc["seed"] == 2
    assert doc["success"] is False and doc["failure_reason"] == "collision"
    assert doc["failure_report"]["reason"] in ("collision", "near_miss")
    assert doc["failure_report"]["replay_key"]["digest"] == doc["digest"]
    mcap = Path(doc["mcap_path"])
    assert mcap.is_file() and mcap.parent == rec and mcap.suffix == ".mcap"
    ep = read_episode(mcap)
    assert ep.complete and len(ep.steps) == doc["steps"] + 1
    assert ep.summary["replay_key"]["digest"] == doc["digest"]


def test_rollout_without_record_has_no_mcap(cli):
    r = cli("rollout", "--scenario", "cut-in", "--seed", "5", "--json", "--max-steps", "2")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["mcap_path"] is None and doc["steps"] <= 2


def test_rollout_unknown_scenario(cli):
    r = cli("rollout", "--scenario", "nope")
    assert r.returncode != 0
    no_traceback(r)
    err = squash(r.stderr)
    assert "unknown scenario family 'nope'" in err
    for name in ScenarioSuite.default().names():
        assert name in err


def test_rollout_unknown_policy(cli):
    r = cli("rollout", "--scenario", "cut-in", "--policy", "no/such/path")
    assert r.returncode != 0
    no_traceback(r)
    err = squash(r.stderr)
    assert "no/such/path" in err and "idm, constant, random" in err


# -- replay -----------------------------------------------------------------------------------
@pytest.fixture
def truncated_recording(cli, tmp_path):
    rec = tmp_path / "rec"
    r = cli("rollout", "--scenario", "merge-ramp", "--seed", "1", "--policy", "idm", "--json", "--record", rec)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    full = Path(doc["mcap_path"])
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    return doc, full, cut


def test_replay_of_a_truncated_recording(cli, truncated_recording):
    doc, full, cut = truncated_recording
    r = cli("replay", full)
    assert r.returncode == 0, r.stderr
    assert "match" in r.stdout and "warning" not in r.stderr

    r = cli("replay", cut)
    assert r.returncode == 0, r.stderr
    no_traceback(r)
    err = squash(r.stderr)
    assert "warning:" in err and "truncated" in err and "recovered" in err
    assert "match" in r.stdout and "mismatch" not in r.stdout

    r = cli("replay", cut, "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["matched"] is True and res["complete"] is False
    assert "truncated" in res["problem"]
    assert 0 < res["steps"] < doc["steps"]
    assert f"replaying the {res['steps']} recovered step(s)" in res["problem"]


@pytest.mark.parametrize("name, content", [
    ("garbage.mcap", os.urandom(4096)),
    ("garbage.bin", b"\x89MCAP0\r\n" + os.urandom(2048)),
    ("garbage.json", b"{\"this is\": not json at all"),
    ("empty.mcap", b""),
])
def test_replay_of_a_garbage_file(cli, tmp_path, name, content):
    path = tmp_path / name
    path.write_bytes(content)
    r = cli("replay", path)
    assert r.returncode not in (0, 1)  # a replay that cannot run, not a mismatch
    no_traceback(r)
    err = squash(r.stderr)
    assert err.startswith("error:") and name in err
    assert r.stdout == ""


def test_replay_of_a_missing_file(cli, tmp_path):
    r = cli("replay", tmp_path / "nothing-here.mcap")
    assert r.returncode == 3
    no_traceback(r)
    assert "no such file" in r.stderr


# -- the embedded run ---------------------------------------------------------------------------
def _run_args(workdir: Path, port: int, episodes: int) -> list:
    return ["run", "--collect-only", "--actors", "2", "--episodes", episodes, "--workdir", workdir, "--json",
            "--set", f"zenoh.listen=[tcp/127.0.0.1:{port}]", "--set", "scenarios.mix={hard-brake: 1.0}",
            "--set", "actor.policy=constant"]


def _only_run_dir(workdir: Path) -> Path:
    runs = list((workdir / "runs").iterdir())
    assert len(runs) == 1
    return runs[0]


def test_embedded_run_end_to_end(cli, tmp_path):
    from corevla.replay import verify
    from corevla.schemas import FailureReport, decode
    from corevla.transport import free_port

    workdir = tmp_path / "work"
    r = cli(*_run_args(workdir, free_port(), 1), timeout=180)
    assert r.returncode == 0, r.stderr + r.stdout
    no_traceback(r)
    summary = json.loads(r.stdout)
    assert summary["episodes"] == 2
    assert summary["actor_errors"] == {} and summary["rejected_messages"] == 0
    assert summary["by_family"]["hard-brake"]["episodes"] == 2
    run_dir = _only_run_dir(workdir)
    assert json.loads((run_dir / "summary.json").read_text()) == summary
    assert Path(summary["run_dir"]) == run_dir
    # The constant policy does not survive a hard brake: every episode is flagged.
    assert summary["flagged"] == 2
    files = sorted((run_dir / "failures").glob("*.json"))
    assert len(files) == summary["flagged"]
    senders = set()
    for f in files:
        report = decode(f.read_bytes(), FailureReport)
        assert f.stem == report.episode_id == report.replay_key.episode_id
        assert report.replay_key.family == "hard-brake" and report.policy_version == "constant"
        senders.add(report.sender)
    assert senders == {"actor-0", "actor-1"}
    # A report written by an actor process replays bit for bit here.
    assert verify(decode(files[0].read_bytes(), FailureReport).replay_key).matched
    # Each actor recorded its episode, and the run wrote its resolved config.
    assert len(list((workdir / "episodes").glob("actor-*/*.mcap"))) == 2
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert cfg["actor"]["policy"] == "constant" and cfg["scenarios"]["mix"] == {"hard-brake": 1.0}


@pytest.mark.slow  # one of the longest of the suite (1-3 min): run with -m slow
def test_embedded_run_survives_garbage_on_the_bus(cli_popen, tmp_path):
    import time

    from corevla.errors import ConfigError
    from corevla.schemas import MAX_MESSAGE_BYTES
    from corevla.transport import Keys, free_port, open_session, put_reliable

    port = free_port()
    workdir = tmp_path / "work"
    proc = cli_popen(*_run_args(workdir, port, 3))
    endpoint = [f"tcp/127.0.0.1:{port}"]
    deadline = time.monotonic() + 60
    probe = None
    while probe is None:
        assert proc.poll() is None, proc.communicate()
        try:
            probe = open_session("client", connect=endpoint)
        except ConfigError:
            assert time.monotonic() < deadline, "the run's router never came up"
            time.sleep(0.1)
    # A client that connects while the router session is still opening never learns of the
    # router's subscribers (zenoh 1.10), so its puts go nowhere: the probe only waits for the
    # router; the intruder connects afresh once it is up.
    probe.close()
    time.sleep(0.3)
    session = open_session("client", connect=endpoint)
    keys = Keys("corevla", "default")
    garbage = [(keys.failure("intruder"), b"\x00\xffgarbage, not a failure report"),
               (keys.failure("intruder"), b'{"schema": "corevla.failure_report/1"}'),
               (keys.episode("intruder"), b"x" * (MAX_MESSAGE_BYTES + 10))]
    try:
        time.sleep(0.3)  # let the subscription reach the client
        for key, payload in garbage:
            put_reliable(session, key, payload)
        time.sleep(0.3)
    finally:
        session.close()
    assert proc.poll() is None, "the run ended before the garbage was sent; the test proves nothing"
    stdout, stderr = proc.communicate(timeout=180)
    assert proc.returncode == 0, stderr + stdout
    assert "Traceback" not in stderr
    summary = json.loads((_only_run_dir(workdir) / "summary.json").read_text())
    assert summary["rejected_messages"] >= 1
    assert summary["rejected_messages"] == len(garbage)
    assert summary["episodes"] == 6 and summary["actor_errors"] == {}
    assert json.loads(stdout) == summary


# -- the small things -------------------------------------------------------------------------
def test_version_completion_and_compact_json(cli, tmp_path):
    from importlib.metadata import version

    v = cli("--version")
    assert v.returncode == 0 and v.stdout.strip() == f"corevla {version('corevla')}"
    assert "--install-completion" in cli("--help").stdout
    for args in (("scenarios", "list", "--json"), ("rollout", "-s", "cut-in", "--max-steps", "2", "--json")):
        r = cli(*args)
        assert r.returncode == 0, r.stderr
        doc = json.loads(r.stdout)  # every --json answer is one compact line
        assert r.stdout == json.dumps(doc, separators=(",", ":")) + "\n", args


def test_read_only_commands_on_a_workdir_without_a_store_say_so(cli, tmp_path):
    empty = tmp_path / "empty"
    for args, what in ((("registry", "ls"), "no registry database at"), (("queue", "stats"), "no takeover queue"),
                       (("registry", "show", "v1"), "no registry database at")):
        r = cli(*args, "--workdir", empty)
        assert r.returncode == 2 and what in squash(r.stderr), (args, r.stderr)
        no_traceback(r)
    assert not empty.exists()  # nothing was created


def test_choices_come_from_the_enums(cli):
    r = cli("learn", "--method", "ppo", "--takeovers", "x.jsonl")
    assert r.returncode == 2 and "'dpo', 'bc', 'dpo-no-anchor'" in squash(r.stderr)
    r = cli("takeover", "--worker", "robot")
    assert r.returncode == 2 and "'oracle', 'human'" in squash(r.stderr)
    r = cli("queue", "ls", "--state", "lost")
    assert r.returncode == 2 and "'pending', 'claimed', 'answered', 'consumed', 'dead'" in squash(r.stderr)

"""The unattended loop, end to end: `corevla run` with the test profile, as a real process tree
(router, services, learner, oracle worker, actor, controller), killed and restarted."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from PIL import Image
from rerun.chunk import RrdReader

from corevla.takeover import ItemState
from registry.store import RegistryStore
from takeover.queue_store import QueueStore
from corevla.transport import free_port
from tests.conftest import COREVLA, REPO, _cli_env, stop_rerun_server

PROFILE = REPO / "configs" / "test-profile.yaml"
RERUN = Path(sys.executable).with_name("rerun")  # the viewer binary rerun-sdk installs



@pytest.fixture(scope="module")
def bootstrapped(profile_prestage):
    """A workdir with the test profile's pre-stage v1 as champion (and its demonstrations)."""
    return profile_prestage


def _workdir(bootstrapped: Path, tmp_path: Path) -> Path:
    wd = tmp_path / "wd"
    shutil.copytree(bootstrapped / "registry", wd / "registry")
    shutil.copytree(bootstrapped / "learner" / "demos", wd / "learner" / "demos")
    return wd


def _start(wd: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([COREVLA, "run", "--config", PROFILE, "--workdir", wd, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_cli_env())


def _state(wd: Path) -> dict:
    try:
        return json.loads((wd / "loop" / "state.json").read_text())
    except (OSError, ValueError):
        return {}


def _status(wd: Path) -> dict:
    runs = sorted((wd / "runs").glob("*/status.json")) if (wd / "runs").is_dir() else []
    try:
        return json.loads(runs[-1].read_text()) if runs else {}
    except (OSError, ValueError):
        return {}


def _wait(what, timeout: float, proc: subprocess.Popen | None = None, poll: float = 0.2):
    deadline = time.time() + timeout
    while time.time() < deadline:
        got = what()
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the run ended first (exit {proc.returncode}): {proc.stderr.read()[-3000:]}")
        time.sleep(poll)
    raise AssertionError("timed out")


def test_a_bootstrap_and_one_round_publish_a_gated_candidate(tmp_path):
    """From an empty workdir: the pre-stage, a round, a verdict on the candidate; champion moves only on promote."""
    wd = tmp_path / "wd"
    r = subprocess.run([COREVLA, "run", "--config", PROFILE, "--workdir", wd, "--json"], capture_output=True,
                       text=True, timeout=600, env=_cli_env())
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads(r.stdout)
    [rnd] = doc["rounds"]
    assert rnd["phase"] == "done" and rnd["verdict"] in ("promote", "reject", "inconclusive"), rnd
    assert rnd["champion"] == "policy@v1" and rnd["candidate"] == "policy@v2" and len(rnd["takeovers"]) >= 2
    assert set(rnd["timings"]) == {"collect", "learn", "gate", "promote"}
    with RegistryStore(wd / "registry") as store:
        v2 = store.resolve("policy@v2")
        assert v2.parents == ["policy@v1"] and v2.gate is not None and v2.gate.verdict == rnd["verdict"]
        assert store.resolve("@champion").label == ("policy@v2" if rnd["verdict"] == "promote" else "policy@v1")
    report = (wd / "loop" / "round-1" / "round.md").read_text()
    assert "# Round 1" in report and "## Gate" in report and "takeovers" in report
    assert json.loads((wd / "loop" / "round-1" / "round.json").read_text())["learner_metrics"]["data/takeovers"] >= 1
    with QueueStore(wd / "queue" / "queue.db") as q:  # the round's takeovers were consumed, by round 1
        for item_id in rnd["takeovers"]:
            assert q.show(item_id).state == ItemState.CONSUMED and q.show(item_id).consumed_round == 1


def test_kill9_of_the_controller_mid_round_then_a_restart_completes_it_consuming_each_takeover_once(bootstrapped,
                                                                                                   tmp_path):
    wd = _workdir(bootstrapped, tmp_path)
    first = _start(wd)
    try:
        _wait(lambda: (_state(wd).get("rounds") or [{}])[-1].get("phase") in ("learn", "gate"), 300, first)
        os.kill(first.pid, signal.SIGKILL)  # the controller, with the launcher it lives in
        first.wait(timeout=10)
    finally:
        if first.poll() is None:
            first.kill()
    killed_in = _state(wd)["rounds"][-1]["phase"]
    # Its roles die with it: nothing holds the queue's database any more.
    _wait(lambda: _opens(wd / "queue" / "queue.db"), 30)
    again = subprocess.run([COREVLA, "run", "--config", PROFILE, "--workdir", wd, "--json"], capture_output=True,
                           text=True, timeout=600, env=_cli_env())
    assert again.returncode == 0, again.stderr[-3000:]
    [rnd] = json.loads(again.stdout)["rounds"]
    assert rnd["phase"] == "done" and rnd["verdict"], (killed_in, rnd)
    with QueueStore(wd / "queue" / "queue.db") as q:
        consumed = Counter()
        for item in q.ls(limit=10_000):
            for h in q.show(item.id).history:
                if h["state"] == "consumed":
                    consumed[item.id] += 1
    assert consumed and max(consumed.values()) == 1  # no takeover consumed twice
    assert set(consumed) == set(rnd["takeovers"])  # and none lost: exactly the round's
    with RegistryStore(wd / "registry") as store:  # one candidate for the round, not two
        assert [v.label for v in store.versions() if v.producer == "learner"] == [rnd["candidate"]]


def _opens(db: Path) -> bool:
    try:
        QueueStore(db).close()
        return True
    except Exception:
        return False


def test_a_killed_actor_and_a_killed_worker_are_restarted(bootstrapped, tmp_path):
    wd = _workdir(bootstrapped, tmp_path)
    run = _start(wd, "--set", "loop.takeovers=1000", "--set", "loop.restart_max_s=2")  # stays in collect
    try:
        pids = _wait(lambda: _alive(_status(wd), "actor-0", "oracle-0"), 120, run)
        for name in ("actor-0", "oracle-0"):
            os.kill(pids[name], signal.SIGKILL)
        restarted = _wait(lambda: _restarted(_status(wd), pids), 60, run)
        assert restarted == {"actor-0": 1, "oracle-0": 1}
        assert any("actor-0 exited" in e for e in _status(wd)["restarts"])
        run.send_signal(signal.SIGINT)  # Ctrl-C: a clean stop
        run.wait(timeout=60)
        assert run.returncode == 0, run.stderr.read()[-3000:]
    finally:
        if run.poll() is None:
            run.kill()


def _alive(status: dict, *names: str) -> dict | None:
    roles = status.get("roles", {})
    if all(roles.get(n, {}).get("alive") for n in names):
        return {n: roles[n]["pid"] for n in names}
    return None


def _restarted(status: dict, old: dict) -> dict | None:
    roles = status.get("roles", {})
    if all(roles.get(n, {}).get("alive") and roles[n]["pid"] != pid for n, pid in old.items()):
        return {n: roles[n]["restarts"] for n in old}
    return None


def test_the_serial_loop_runs_the_same_rounds_in_one_process_and_resumes(bootstrapped, tmp_path):
    """`corevla run --serial`: the controller drives the actors and the oracle itself, the learner runs
    in-process; two rounds, in two runs (the second resumes the record), each gated, each consuming
    exactly its takeovers, every episode logged with the round it collected for."""
    from corevla.config import load_config
    from orchestrator.launch import run_loop_serial

    wd = _workdir(bootstrapped, tmp_path)
    cfg = load_config(PROFILE, ["run.serial=true", "loop.rounds=1"], wd)
    first = run_loop_serial(cfg)
    # The second run streams to a Rerun server on loopback that saves what it receives (--rerun).
    port, live = free_port(), tmp_path / "live.rrd"
    server = subprocess.Popen([str(RERUN), "--save", str(live), "--port", str(port), "--bind", "127.0.0.1"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        second = run_loop_serial(cfg.model_copy(update={"rerun": cfg.rerun.model_copy(
            update={"url": f"rerun+http://127.0.0.1:{port}/proxy"})}))
    finally:
        finished = stop_rerun_server(server)
    assert finished, "the rerun server did not stop on SIGINT or SIGTERM"
    assert first.endpoint == second.endpoint == "serial"
    r1, r2 = second.rounds
    assert [r.number for r in first.rounds] == [1] and (r1.number, r2.number) == (1, 2)
    for r in (r1, r2):
        assert r.phase.value == "done" and r.verdict in ("promote", "reject", "inconclusive") and r.candidate
        assert set(r.timings) == {"collect", "learn", "gate", "promote"} and len(r.takeovers) >= 2
    assert r2.champion == (r1.candidate if r1.verdict == "promote" else "policy@v1")
    assert not set(r1.takeovers) & set(r2.takeovers)
    # each round's gate drives fresh seeds: round 2 starts past round 1's whole budget
    assert (r1.gate_seeds["offset"], r2.gate_seeds["offset"]) == (0, cfg.loop.gate_max_seeds)
    with QueueStore(wd / "queue" / "queue.db") as q:  # consumed by the learner round of each candidate
        with RegistryStore(wd / "registry") as store:
            for r in (r1, r2):
                assert {q.show(i).consumed_round for i in r.takeovers} == {store.resolve(r.candidate).round}
                assert {q.show(i).state for i in r.takeovers} == {ItemState.CONSUMED}
        # every answered takeover is a case of the regression bank, and so is every episode a gate saw fail
        cases = {(c.family, c.seed): c for c in q.bank_cases()}
        for r in (r1, r2):
            assert set(r.bank) == {"cases_added", "outcomes_added"}
            for i in r.takeovers:
                key = q.show(i).report.replay_key
                assert cases[(key.family, key.seed)].answered
        assert sum(r.bank["cases_added"] for r in (r1, r2)) == sum(c.source.value == "gate" for c in cases.values())
    rounds = Counter()
    for f in sorted((wd / "runs").glob("*/episodes.jsonl")):
        for line in f.read_text().splitlines():
            rounds[json.loads(line)["round"]] += 1
    assert set(rounds) == {1, 2} and first.episodes + second.episodes == sum(rounds.values())
    for r in (r1, r2):  # the takeover rate of each round's collection
        assert r.episodes == rounds[r.number] and 1 <= r.flagged <= r.episodes
    # The round report: its plot of every round so far, referenced from the Markdown.
    folder = wd / "loop" / "round-2"
    assert "](rounds.png)" in (folder / "round.md").read_text() and "](gate.png)" in (folder / "round.md").read_text()
    for png in (folder / "rounds.png", folder / "gate.png"):
        with Image.open(png) as im:
            im.verify()
            assert im.format == "PNG" and im.size[0] > 300
    # `corevla view --round 2`: both rounds' results per family on the round timeline.
    out = tmp_path / "round.rrd"
    r = subprocess.run([COREVLA, "view", "--round", "2", "--workdir", wd, "--save", out], capture_output=True, text=True,
                       timeout=120, env=_cli_env())
    assert r.returncode == 0, r.stderr
    entities = set(RrdReader(out).store().schema().entity_paths())
    assert "/round/report" in entities and "/rounds/takeovers" in entities and "/rounds/takeover_rate" in entities
    assert any(e.startswith("/rounds/success/") and e.endswith("/candidate") for e in entities), entities
    # and round 2's training curves, one point per optimiser step, from its learner round folder
    assert {"/learner/loss/round/total", "/learner/rewards/round/accuracies", "/learner/kl/round"} <= entities, entities
    bad = subprocess.run([COREVLA, "view", "--round", "9", "--workdir", wd], capture_output=True, text=True,
                         timeout=60, env=_cli_env())
    assert bad.returncode == 2 and "done rounds: [1, 2]" in " ".join(bad.stderr.split()), bad.stderr
    # The live stream: the loop's queue depth, champion and rounds, and the actor's episodes.
    streamed = {c.entity_path for c in RrdReader(live).stream().to_chunks()}
    assert {"/actors/actor-0/world/vehicles", "/loop/log"} <= streamed, sorted(streamed)
    assert any(e.startswith("/loop/queue/") for e in streamed) and "/loop/champion_version" in streamed


def test_a_round_refines_the_champion_or_the_root_of_its_lineage(tmp_path):
    """``loop.refine_from``: the candidate's starting point (a real registry: v1 → v2 → v3)."""
    from corevla.config import load_config
    from corevla.policy.checkpoint import weights_bytes
    from corevla.policy.network import PolicySpec, build_policy
    from corevla.registry_api import VersionDraft
    from orchestrator.controller import Controller

    reg = RegistryStore(tmp_path / "registry")
    try:
        spec = PolicySpec().model_dump(mode="json")
        labels = []
        for seed in range(3):
            parents = [labels[-1]] if labels else []
            labels.append(reg.publish(weights_bytes(build_policy(PolicySpec(), seed=seed)), spec,
                                      VersionDraft(parents=parents)).label)
        for how, expected in (("champion", labels[2]), ("root", labels[0])):
            cfg = load_config(None, [f"loop.refine_from={how}"], tmp_path / how)
            assert Controller(cfg, reg, None, None).refine_base(labels[2]) == expected
            assert Controller(cfg, reg, None, None).refine_base(labels[0]) == labels[0]
    finally:
        reg.close()

"""``corevla chaos``: the fault schedule (fast) and a whole chaos run that loses nothing (slow)."""

from __future__ import annotations

import json

import pytest

from orchestrator.chaos import FAULTS, Chaos, ChaosReport, Fault
from tests.conftest import REPO


def test_every_fault_kind_is_scheduled_and_the_controller_dies_while_it_has_rounds_left(tmp_path):
    for seed in range(20):
        plan = Chaos(tmp_path / f"c{seed}", duration_s=300, seed=seed).schedule()
        kinds = [k for _, k in plan]
        assert set(kinds) == set(FAULTS) and len(kinds) == 15  # one a 20 s, each kind at least once
        assert kinds.index("controller") < len(kinds) // 2
        times = [t for t, _ in plan]
        assert times == sorted(times) and 0 < times[0] and times[-1] < 300
    assert Chaos(tmp_path / "a", duration_s=60, seed=1).schedule() == Chaos(tmp_path / "b", duration_s=60,
                                                                             seed=1).schedule()


def test_the_report_is_ok_only_when_nothing_was_lost_or_doubled():
    rep = ChaosReport(duration_s=60, seed=0, rounds_asked=1, rounds_done=1,
                      faults=[Fault(k, k, 1.0, 2.0) for k in FAULTS])
    assert rep.ok and rep.by_kind()["queue"] == {"injected": 1, "recovered": 1, "recover_s_median": 2.0,
                                                  "recover_s_max": 2.0}
    for bad in ({"lost": ["x"]}, {"duplicates_consumed": ["y"]}, {"registry_problems": ["z"]}, {"rounds_done": 0},
                {"faults": rep.faults[1:]}):
        assert not ChaosReport(**{**rep.__dict__, **bad}).ok, bad
    assert "failures lost | **0**" in rep.to_markdown()


def test_a_bad_duration_is_refused(tmp_path, cli):
    res = cli("chaos", "--duration", "0", "--workdir", str(tmp_path / "c"))
    assert res.returncode != 0 and "--duration 0" in res.stderr


@pytest.mark.slow
def test_a_chaos_run_loses_nothing(tmp_path, cli):
    """Every kind of fault during a minute of the small profile's loop; nothing lost or doubled."""
    res = cli("chaos", "--duration", "70", "--workdir", str(tmp_path / "chaos"), "--rounds", "2",
              "--config", str(REPO / "configs" / "test-profile.yaml"), "--json", timeout=1500)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    doc = json.loads(res.stdout)
    assert doc["ok"] and doc["failures_lost"] == 0 and doc["duplicates_consumed"] == 0
    assert doc["failures_flagged"] > 0 and doc["failures_in_queue"] == doc["failures_flagged"]
    assert {k for k, v in doc["faults_by_kind"].items() if v["injected"]} == set(FAULTS)
    assert doc["rounds_done"] == 2 and not doc["registry_verify_problems"]
    assert (tmp_path / "chaos" / "chaos.md").is_file()


POOL_SCRIPT = """
import os, sys, time
sys.path.insert(0, sys.argv[1])
from corevla.episode.evaluate import WorkerPool

def task(x):
    time.sleep(120)
    return x

if __name__ == "__main__":
    with WorkerPool(None, processes=2) as pool:
        print(os.getpid(), flush=True)
        pool.map(task, [1, 2])
"""


def test_a_killed_parent_leaves_no_pool_workers_behind(tmp_path):
    """kill -9 of a process in the middle of a pool's map (a gate, a controller): its workers go too."""
    import os
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "pool.py"
    script.write_text(POOL_SCRIPT)
    parent = subprocess.Popen([sys.executable, str(script), str(REPO)], stdout=subprocess.PIPE, text=True)
    try:
        assert int(parent.stdout.readline()) == parent.pid
        deadline, kids = time.monotonic() + 60, []
        while len(kids) < 2 and time.monotonic() < deadline:  # the two workers (and the resource tracker)
            kids = [int(p) for p in subprocess.run(["pgrep", "-P", str(parent.pid)], capture_output=True,
                                                   text=True).stdout.split()]
            time.sleep(0.2)
        assert len(kids) >= 2, kids
        time.sleep(3)  # the workers are inside their task
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_alive(k) for k in kids):
            time.sleep(0.1)
        assert not [k for k in kids if _alive(k)], "pool workers outlived their parent"
    finally:
        if parent.poll() is None:
            parent.kill()


def _alive(pid: int) -> bool:
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (not yet reaped by init) is dead too
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False
    return True

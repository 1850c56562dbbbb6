"""The wiring: the same builders give the same roles in one process and in many.

The serial mode of the embedded run (every role in this process, no zenoh) drives the
embedded default's episodes with the same digests as the multi-process run over zenoh, and
its oracle answers the same failures; the builders serve the CLI and the launcher alike.
"""

from __future__ import annotations

import json

import pytest

from corevla.config import load_config
from corevla.takeover import ItemState, WorkerKind
from orchestrator import wiring
from orchestrator.launch import run_embedded


def _episodes(report) -> set[tuple]:
    return {(e.sender, e.family, e.seed, e.digest, e.flagged, e.success) for e in report.episodes}


@pytest.mark.slow  # one of the longest of the suite (1-3 min): run with -m slow
def test_serial_mode_drives_the_same_episodes_as_the_processes(tmp_path):
    serial = run_embedded(load_config(None, ["run.serial=true"], tmp_path / "serial"))
    procs = run_embedded(load_config(None, [], tmp_path / "procs"))
    assert serial.endpoint == "serial" and procs.endpoint.startswith("tcp/127.0.0.1:")
    assert len(serial.episodes) == len(procs.episodes) == 6  # the embedded default: 2 actors x 3 episodes
    assert _episodes(serial) == _episodes(procs)
    assert not serial.actor_errors and not procs.actor_errors
    flagged = {e.episode_id for e in serial.episodes if e.flagged}
    assert {f.episode_id for f in serial.failures} == {f.episode_id for f in procs.failures} == flagged
    assert serial.queue_stats.depth == procs.queue_stats.depth
    assert serial.queue_stats.depth[ItemState.ANSWERED] == len(flagged)
    for report in (serial, procs):  # the run's own files, written atomically
        summary = json.loads((report.run_dir / "summary.json").read_text())
        assert summary["episodes"] == 6 and summary["flagged"] == len(flagged)
        assert sorted(p.stem for p in (report.run_dir / "failures").glob("*.json")) == sorted(flagged)
        assert not [p for p in report.run_dir.rglob(".*.tmp")]


def test_learn_from_the_queue_reads_the_store_through_the_same_opener(tmp_path):
    """`open_queue` without an endpoint is the workdir's store; the worker built on it answers."""
    from corevla.episode.rollout import run_episode
    from corevla.policy.builtin import make_policy

    cfg = load_config(None, [], tmp_path)
    suite = wiring.suite_of(cfg)
    res = run_episode(suite.get("cut-in"), 0, make_policy("idm"), cfg.detectors)
    assert res.failure_report is not None
    with wiring.open_queue(cfg) as queue:
        queue.submit(res.failure_report)
        counts = wiring.build_worker(cfg, queue, WorkerKind.ORACLE, "oracle-t").run(until_empty=True)
        assert counts["answered"] == 1 and counts["recovered"] == 1
        [taken] = queue.answered().items
        assert taken.report == res.failure_report and taken.record.worker_id == "oracle-t"


def test_an_actor_waits_while_the_loop_gates_and_drives_on_when_the_controller_falls_silent():
    """The embedded launcher says the loop's phase every second; an actor built over zenoh holds
    between episodes in the gate and census phases, not in collect, and not once the phase is
    older than its staleness (real zenoh on loopback)."""
    import time

    from corevla.transport import Keys, PhaseListener, free_port, open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session("router", listen=[endpoint])
    client = open_session("client", connect=[endpoint])
    keys = Keys("corevla-test", "phase")
    ear = PhaseListener(client, keys, stale_s=1.0)
    try:
        def heard(phase: str) -> bool:  # said again until heard, as the launcher says it every second
            deadline = time.monotonic() + 5
            while ear.phase != phase and time.monotonic() < deadline:
                router.put(keys.loop_phase(), phase.encode())
                time.sleep(0.05)
            assert ear.phase == phase
            return ear()

        assert not ear()  # nothing heard: drive
        assert heard("gate") and heard("census")
        assert not heard("collect") and not heard("learn")
        assert heard("gate")
        time.sleep(1.2)
        assert not ear()  # the controller fell silent: drive on
    finally:
        ear.close()
        client.close()
        router.close()

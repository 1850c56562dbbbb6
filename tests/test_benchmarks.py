"""The efficacy harness's statistics and report (pure logic on constructed evaluations: the
harness itself drives real loops, far too long for the default suite; its output is committed
under benchmarks/results/)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import efficacy  # noqa: E402
from orchestrator.stats import wilson  # noqa: E402


def _eval(successes: dict[str, int], n: int = 10) -> dict:
    rows = []
    for fam in [f for fams in efficacy.GROUPS.values() for f in fams]:
        k = successes.get(fam, n)
        for i in range(n):
            ok = i < k
            rows.append({"family": fam, "seed": i, "success": ok,
                         "metrics": {"driving_score": 1.0 if ok else 0.4, "route_progress_m": 500.0,
                                     "efficiency": 1.0, "comfort": 1.0, "infractions": [] if ok else ["vehicle"]}})
    return {"rows": rows}


def test_group_stats_pools_episodes_and_spreads_seeds():
    a = _eval({"cut-in": 5, "stalled-reveal": 0, "jam-tail": 2})
    b = _eval({"cut-in": 9, "stalled-reveal": 4, "jam-tail": 6})
    g = efficacy.group_stats([a, b])
    c = g["collected"]
    assert (c["episodes"], c["successes"]) == (100, 5 + 9 + 0 + 4 + 30 * 2)
    lo, hi = c["success_episodes_ci"]
    assert lo < c["success"] < hi and (lo, hi) == wilson(c["successes"], 100)
    assert c["success_seeds"] == [0.7, 0.86]
    slo, shi = c["success_seeds_ci"]
    assert slo < 0.78 < shi and shi - slo > 1.0  # two seeds: a wide t-interval (t = 12.7)
    assert g["held-out"]["successes"] == 2 + 6 + 20 and g["nominal"]["success"] == 1.0
    assert g["families"]["cut-in"] == {"successes": 14, "episodes": 20}
    # one collision per failed episode, 0.5 km each
    assert c["collisions_per_km"] == pytest.approx((100 - c["successes"]) / 50.0)
    assert c["driving_score"] == pytest.approx(sum(0.4 + 0.6 * s for s in c["success_seeds"]) / 2)
    one = efficacy.group_stats([a])["nominal"]
    assert math.isnan(one["success_seeds_ci"][0])  # one seed: no interval across seeds, not a fake one


def test_takeover_rates_count_flagged_episodes_per_round(tmp_path):
    run = tmp_path / "runs" / "20260101-000000"
    run.mkdir(parents=True)
    lines = [{"round": 1, "flagged": True}] * 3 + [{"round": 1, "flagged": False}] + [{"round": 2, "flagged": True}]
    lines += [{"round": None, "flagged": True}]  # before the first round: not counted
    (run / "episodes.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    assert efficacy.takeover_rates(tmp_path) == {1: 0.75, 2: 1.0}


def test_the_report_names_each_target_with_its_figure_and_draws_the_plots(tmp_path):
    pre = efficacy.group_stats([_eval({"cut-in": 1, "stalled-reveal": 0})])
    after = efficacy.group_stats([_eval({"cut-in": 9}), _eval({"cut-in": 8})])
    rounds = [{"round": 0, "champion": pre, "candidate": None, "verdicts": [], "takeover_rate": None},
              {"round": 1, "champion": after, "candidate": after, "verdicts": ["promote", "promote"],
               "takeover_rate": 0.5}]
    doc = {"command": "python benchmarks/efficacy.py", "machine": "test", "wall_s": 60.0, "compute_s": {"loops": 600.0},
           "args": {"rounds": 1, "takeovers": 20, "seeds": [0, 1], "report_seeds": 10, "budgets": [20],
                    "gate_seeds": [20, 40]},
           "prestage": pre, "references": {"idm": pre, "oracle": after},
           "methods": {"dpo": {"rounds": rounds, "takeovers": 40, "promotions": 2, "wall_s": 600.0},
                       "bc": {"rounds": rounds, "takeovers": 40, "promotions": 2, "wall_s": 500.0}},
           "sweep": [{"method": "dpo", "budget": 20, "steps": 200, "epochs": 20, "wall_s": 30.0, "stats": after},
                     {"method": "bc", "budget": 20, "steps": 40, "wall_s": 10.0, "stats": pre},
                     {"method": efficacy.EQUAL_STEPS, "budget": 20, "steps": 40, "epochs": 4, "wall_s": 8.0,
                      "stats": pre}],
           "open_loop": {"states": {"cut-in": 5}, "checkpoints": {
               "v1": {"collected": {"agreement": 0.5, "log_likelihood": -1.0}}}}}
    doc["targets"] = efficacy.targets(doc)
    out = tmp_path / "efficacy"
    assert efficacy.plot(doc, out) == ["efficacy-success.png", "efficacy-score.png", "efficacy-takeover-rate.png"]
    for name in ("efficacy-success.png", "efficacy-score.png", "efficacy-takeover-rate.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    efficacy.write_report(doc, out)
    md = (tmp_path / "efficacy.md").read_text()
    collected = after["collected"]
    assert f"collected success ≥ 80%: **{efficacy.pct(collected['success'])}**" in md
    assert "nominal success ≥ 99%: **100%** (40/40) — met" in md
    assert md.count("— met") == 3  # collected 97%, held-out 100%, nominal 100%
    assert "dpo against bc at 20 takeovers: collected 97% vs 62%" in md and "optimiser steps 200 vs 40" in md
    assert "at 20 takeovers and equal optimiser steps (40 vs 40): collected 62% vs 62%" in md
    assert "| dpo-equal-steps | 20 |" in md and "| 40 (4) |" in md
    # the default's epochs for bc's steps: 10 steps an epoch at 20 epochs, bc took 380
    assert efficacy.equal_steps_epochs({"steps": 200, "epochs": 20}, {"steps": 380}) == 38
    assert efficacy.equal_steps_epochs({"steps": 200}, {"steps": 5}) == 1  # an older cache: the default epochs
    doc["methods"]["dpo"]["rounds"] = rounds[:1]  # the pre-stage alone: 31/50 on the collected families
    assert [t.split("— ")[-1] for t in efficacy.targets(doc)[:3]] == ["missed by 18 points", "met", "met"]
    assert "| dpo | 20 |" in md and "| v1 | 50% |" in md
    assert json.loads((tmp_path / "efficacy.json").read_text())["methods"]["dpo"]["promotions"] == 2


def test_the_scheduler_runs_the_most_urgent_waiting_job_first():
    """A free worker takes the pool before an evaluation before a loop, whatever the order they came in."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    started, gate = [], threading.Event()

    def job(name):
        started.append(name)
        if name == "first loop":
            gate.wait(10)
        return name

    with ThreadPoolExecutor(1) as pool:
        jobs = efficacy.Scheduler(pool, 1)
        jobs.add(("loop",), job, "first loop")  # a free worker: runs at once
        jobs.add(("loop",), job, "second loop")
        jobs.add(("eval",), job, "an evaluation")
        jobs.add(("pool",), job, "the pool")
        jobs.add(("sweep",), job, "a sweep round")
        gate.set()
        done = []
        while jobs:
            done.append(jobs.next_done()[1])
    assert started == ["first loop", "the pool", "a sweep round", "an evaluation", "second loop"] == done

"""The efficacy harness's statistics and report (pure logic on constructed evaluations: the
harness itself drives real loops, far too long for the default suite; its output is committed
under benchmarks/results/)."""

from __future__ import annotations

import json
import re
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
    plots = ["efficacy-sweep.png", "efficacy-success.png", "efficacy-score.png", "efficacy-takeover-rate.png"]
    assert efficacy.plot(doc, out) == plots
    for name in plots:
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
    sweep_only = {**doc, "methods": {}}  # --methods "": the budget sweep alone
    sweep_only["targets"] = efficacy.targets(sweep_only)
    assert efficacy.plot(sweep_only, tmp_path / "sweep") == ["sweep-sweep.png"]
    assert efficacy.targets(sweep_only)[0] == "- (the loops of the default method did not run in this report)"
    assert any("equal optimiser steps (40 vs 40)" in t for t in efficacy.targets(sweep_only))
    efficacy.write_report(sweep_only, tmp_path / "sweep")
    md = (tmp_path / "sweep.md").read_text()
    assert "No loops in this report: the budget sweep alone" in md and "## References" in md
    row = next(line for line in md.splitlines() if line.startswith("| dpo | 20 |"))
    assert re.search(r"\| dpo \| 20 \| \d+/\d+ \d+% \[\d+, \d+\] \|", row), row  # cells carry their Wilson interval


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


def test_a_loop_variant_may_change_the_budget_and_the_gate(tmp_path):
    """A variant's settings come after the benchmark's, so ``dpo-gate-20`` drives the default gate
    whatever ``--gate-*-seeds`` say, and a plain method keeps the benchmark's gate."""
    from corevla.config import load_config

    gate20 = load_config(None, efficacy.loop_sets("dpo-gate-20", 1, 20, (10, 20)), tmp_path)
    assert (gate20.loop.gate_look_seeds, gate20.loop.gate_max_seeds) == (20, 40)
    assert (gate20.learner.method.value, gate20.learner.seed, gate20.loop.takeovers) == ("dpo", 1, 20)
    plain = load_config(None, efficacy.loop_sets("bc", 2, 20, (10, 20)), tmp_path)
    assert (plain.loop.gate_look_seeds, plain.loop.gate_max_seeds, plain.learner.method.value) == (10, 20, "bc")
    old = load_config(None, efficacy.loop_sets("dpo-beta-0.5", 0, 20, (10, 20)), tmp_path)
    assert (old.learner.beta, old.learner.steps_per_takeover, old.loop.gate_look_seeds) == (0.5, 0.0, 10)
    assert set(old.scenarios.mix) == set(efficacy.COLLECTED)
    floor = load_config(None, efficacy.loop_sets("dpo-floor-0.95", 0, 20, (20, 40)), tmp_path)
    assert (floor.loop.gate_nominal_floor, floor.loop.gate_floor_seeds, floor.learner.method.value) == (0.95, 300, "dpo")
    both = load_config(None, efficacy.loop_sets("dpo-collect-nominal", 0, 20, (20, 40)), tmp_path)
    assert both.scenarios.mix == {**{f: 1.0 for f in efficacy.COLLECTED},
                                  **{f: float(efficacy.NOMINAL_WEIGHT) for f in efficacy.NOMINAL}}


def test_the_sweep_reads_the_pool_from_its_export_while_another_process_owns_the_queue(tmp_path):
    """Two sweep rounds start at once: each reads the pool's export, not the queue, which one
    process owns at a time; the takeovers are dealt round-robin across families, each in id order."""
    from corevla.config import load_config
    from corevla.schemas import FailureReport
    from corevla.takeover import AnsweredTakeover, report_sha256
    from orchestrator import wiring
    from tests.wire_docs import answered_takeover

    docs = []
    for i, fam in enumerate(["cut-in", "cut-in", "cut-in", "hard-brake", "stalled-reveal"]):
        d = answered_takeover()
        d["report"]["episode_id"] = d["record"]["episode_id"] = f"{i:024x}"
        d["report"]["replay_key"]["family"] = fam
        d["record"]["report_sha256"] = report_sha256(FailureReport.model_validate(d["report"]))
        docs.append(AnsweredTakeover.model_validate(d))
    (tmp_path / efficacy.POOL_EXPORT).write_text("".join(t.model_dump_json(by_alias=True) + "\n"
                                                         for t in reversed(docs)))
    owner = wiring.open_queue_store(load_config(None, [], tmp_path))  # the queue is held by this process
    try:
        dealt = efficacy.pool_takeovers(tmp_path, ["stalled-reveal", "cut-in", "hard-brake"])
    finally:
        owner.close()
    assert [(t.report.replay_key.family, t.episode_id[-1]) for t in dealt] == [
        ("stalled-reveal", "4"), ("cut-in", "0"), ("hard-brake", "3"), ("cut-in", "1"), ("cut-in", "2")]
    efficacy._export_pool(tmp_path)  # the real (empty) queue: the export holds what it holds
    assert efficacy.pool_takeovers(tmp_path) == []


# -- benchmarks/backends.py -------------------------------------------------------------------------
RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
BENCHMARKS_PAGE = RESULTS.parents[1] / "docs" / "benchmarks.md"  # where the figures are quoted


def test_the_committed_backends_report_is_what_its_json_makes():
    """backends.md is ``python benchmarks/backends.py --rewrite`` of backends.json, and every
    check in it passed (a failed one stops the run before it writes)."""
    import backends

    doc = json.loads((RESULTS / "backends.json").read_text())
    md = backends.table(doc)
    assert (RESULTS / "backends.md").read_text() == md
    results = backends.checks(doc)
    assert results and all(ok for ok, _ in results), [what for ok, what in results if not ok]
    assert "**FAILED**" not in md and f"{len(results)} of {len(results)} checks passed" in md


def test_the_backends_checks_catch_a_request_that_ran_on_both_replicas():
    """What the fixed bug looked like (each submit and resolve served by both linked replicas, a
    claim leaving two items claimed, a publish two versions, two replies per ping) fails the checks."""
    import copy

    import backends

    doc = json.loads((RESULTS / "backends.json").read_text())
    bad = copy.deepcopy(doc)
    row = next(r for r in bad["queue"].values() if r["replicas"] == 2)
    row["served"] = {i: row["n"] for i in row["served"]}
    row["claims"]["items_claimed_in_store"] = 2 * row["claims"]["asked"]
    pr = row["ping_probe"]
    pr["replies_per_query"] = {"2": pr["queries"]}
    reg = next(r for r in bad["registry"].values() if r["replicas"] == 2)
    reg["resolve"]["served"] = {i: reg["resolve"]["n"] for i in reg["resolve"]["served"]}
    reg["versions"]["big_in_store"] = 2 * reg["versions"]["big_published"]
    failed = [what for ok, what in backends.checks(bad) if not ok]
    assert len(failed) == 5, failed
    assert any(f"served {backends.fmt_split(row['served'])}" in x for x in failed)
    assert "**FAILED**" in backends.table(bad)


@pytest.mark.slow
def test_the_backends_benchmark_quick_run(tmp_path):
    """``benchmarks/backends.py --quick`` on the test PostgreSQL and moto (about 1.5 minutes): it
    passes its own checks and writes every key figure."""
    import subprocess

    import backends
    from tests.conftest import PG_URL, REPO, pg_unreachable
    from tests.s3_server import moto_missing

    why = pg_unreachable() or moto_missing()
    if why:
        pytest.skip(why)
    res = subprocess.run([sys.executable, "benchmarks/backends.py", "--quick", "--pg-url", PG_URL, "--out",
                          str(tmp_path)], cwd=REPO, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    doc = json.loads((tmp_path / "backends.json").read_text())
    assert set(doc["queue"]) == {"q-sqlite", "q-pg-one", "q-pg-router"}
    assert set(doc["registry"]) == {"r-sqlite", "r-pg-one", "r-pg-router"}
    for row in doc["queue"].values():
        assert row["n"] == 400 and row["per_s"] > 0 and 0 < row["p50_ms"] <= row["p99_ms"]
        assert sum(row["served"].values()) == row["n"] and row["cpu"]["cores"]["services"] > 0
    for row in doc["registry"].values():
        rs, fe = row["resolve"], row["fetch"]
        assert rs["n"] == 200 and 0 < rs["p50_ms"] <= rs["p99_ms"] and sum(rs["served"].values()) == rs["n"]
        assert fe["bytes"] > 10e6 and fe["cold_mb_s"] > 0 and fe["warm_mb_s"] > 0 and fe["upload_mb_s"] > 0
    assert doc["registry"]["r-pg-one"]["fetch"]["s3_requests_per_warm_fetch"]["HEAD"] < 1
    assert doc["commit_floor"]["pg_commit_p50_ms"] > 0 and doc["commit_floor"]["fsync_4k_p50_ms"] > 0
    assert all(ok for ok, _ in backends.checks(doc))
    assert (tmp_path / "backends.md").read_text().startswith("# Backends")


# -- benchmarks/simulation.py ---------------------------------------------------------------------
def test_the_committed_simulation_report_is_what_its_json_makes_and_every_digest_agrees():
    import simulation

    doc = json.loads((RESULTS / "simulation.json").read_text())
    assert (RESULTS / "simulation.md").read_text() == simulation.table(doc)
    episodes = [d for fams in doc["episodes"].values() for d in fams.values()]
    assert {"idm", "network", "oracle"} <= set(doc["episodes"])
    assert all(d["same"] == d["episodes"] > 0 for d in episodes)
    for policy in ("idm", "network", "oracle"):  # every gate seed of every family
        assert sum(d["episodes"] for d in doc["episodes"][policy].values()) == 900, policy
    assert all(r["same"] for r in doc["answers"]["rows"])
    assert doc["prestage"]["same"] and doc["gate"]["same"]


def test_the_simulation_report_flags_a_digest_that_differs():
    import simulation

    jobs = [{"family": "cut-in", "policy": "idm", "rows": [
        {"seed": 1, "steps": 50, "stock_s": 1.0, "fast_s": 0.5, "same": True, "success": True},
        {"seed": 2, "steps": 50, "stock_s": 1.0, "fast_s": 0.5, "same": False, "success": True}]}]
    doc = {"machine": "test", "episodes": simulation.summarise_episodes(jobs)}
    d = doc["episodes"]["idm"]["cut-in"]
    assert (d["episodes"], d["same"], d["speedup"]) == (2, 1, 2.0)
    md = simulation.table(doc)
    assert "| idm | cut-in | 2 | **1/2** |" in md and "**1 episode(s) differ**" in md


@pytest.mark.slow
def test_the_simulation_benchmark_quick_run(tmp_path):
    """``benchmarks/simulation.py --quick --parts steps,answers`` (about 2 minutes)."""
    import subprocess

    from tests.conftest import REPO

    res = subprocess.run([sys.executable, "benchmarks/simulation.py", "--quick", "--parts", "steps,answers", "--out",
                          str(tmp_path / "sim")], cwd=REPO, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    doc = json.loads((tmp_path / "sim.json").read_text())
    assert set(doc["episodes"]) == {"idm", "network"}
    assert all(d["same"] == d["episodes"] == 2 for fams in doc["episodes"].values() for d in fams.values())
    assert len(doc["answers"]["rows"]) == 7 and all(r["same"] for r in doc["answers"]["rows"])


# -- the committed efficacy report ----------------------------------------------------------------
def test_the_committed_efficacy_report_is_what_its_json_makes_and_the_docs_quote_it(tmp_path):
    """The loop run behind the default: the Markdown is the JSON's, every method ran 3 rounds on
    3 training seeds, and the benchmarks page's headline figures are the JSON's."""
    doc = json.loads((RESULTS / "efficacy.json").read_text())
    efficacy.write_report(doc, tmp_path / "efficacy")
    assert (tmp_path / "efficacy.md").read_text() == (RESULTS / "efficacy.md").read_text()
    assert doc["args"]["rounds"] >= 3 and doc["args"]["seeds"] == [0, 1, 2]
    assert {"dpo", "bc", "dpo-no-anchor"} <= set(doc["methods"])
    readme = BENCHMARKS_PAGE.read_text()
    assert doc["command"] in readme
    final = doc["methods"]["dpo"]["rounds"][-1]["champion"]
    for group in ("collected", "held-out", "nominal"):
        g = final[group]
        assert f"{g['successes']}/{g['episodes']} **{efficacy.pct(g['success'])}**" in readme, group


@pytest.mark.parametrize("name", ["efficacy-sweep", "efficacy-grid", "efficacy-gate-20", "efficacy-pretrain-40",
                                  "efficacy-pretrain-40-gate-20", "efficacy-pretrain-40-gate-80", "efficacy-epochs-60",
                                  "efficacy-rerun", "efficacy-takeovers-60", "efficacy-takeovers-60-gate-20",
                                  "efficacy-takeovers-60-pool-long-tail", "efficacy-takeovers-150-pool-long-tail",
                                  "efficacy-floor-0.95", "efficacy-collect-nominal",
                                  "efficacy-pretrain-dagger", "efficacy-pretrain-dagger-pool"])
def test_the_committed_efficacy_studies_are_what_their_json_makes_and_the_docs_name_them(tmp_path, name):
    """The budget sweep, the grid and the loop at the default gate: each Markdown is its JSON's,
    and the benchmarks page quotes the command that made it."""
    doc = json.loads((RESULTS / f"{name}.json").read_text())
    efficacy.write_report(doc, tmp_path / name)
    assert (tmp_path / f"{name}.md").read_text() == (RESULTS / f"{name}.md").read_text()
    readme = " ".join(BENCHMARKS_PAGE.read_text().split())
    assert " ".join(doc["command"].split()) in readme, doc["command"]


@pytest.mark.parametrize("name", ["ceiling", "ceiling-jobs-2", "ceiling-large", "ceiling-no-occlusion",
                                  "ceiling-frames-10", "ceiling-target-speed", "ceiling-epochs-40",
                                  "ceiling-loop-budget"])
def test_the_committed_ceiling_report_is_what_its_json_makes_and_the_docs_quote_it(tmp_path, name):
    """The oracle-cloning ceiling (at the pre-stage's network size and training, and with one of
    them, the observation or the budget changed): behaviour cloning then DAgger rounds, each driven on the
    efficacy benchmark's report episodes; the benchmarks page quotes its command and its last stage."""
    from importlib.machinery import PathFinder

    import ceiling

    # the path it leaves (which worker processes inherit) finds the learner package, not benchmarks/learner.py
    assert PathFinder.find_spec("learner", sys.path).submodule_search_locations
    doc = json.loads((RESULTS / f"{name}.json").read_text())
    ceiling.write_report(doc, tmp_path / name)
    assert (tmp_path / f"{name}.md").read_text() == (RESULTS / f"{name}.md").read_text()
    assert [s["stage"] for s in doc["stages"]] == ["behaviour cloning"] + [
        f"DAgger round {r}" for r in range(1, doc["args"]["dagger_rounds"] + 1)]
    seeds = doc["args"]["report_seeds"]
    for s in doc["stages"]:
        assert [s["stats"][g]["episodes"] for g in ("collected", "held-out", "nominal")] == [5 * seeds, 2 * seeds,
                                                                                            2 * seeds]
    readme = " ".join(BENCHMARKS_PAGE.read_text().split())
    assert doc["command"] in readme
    last = doc["stages"][-1]["stats"]["collected"]
    assert f"{last['successes']}/{last['episodes']} {efficacy.pct(last['success'])}" in readme


@pytest.mark.slow
def test_the_ceiling_benchmark_quick_run(tmp_path):
    """A tiny run end to end: oracle demonstrations, a fit, one DAgger round, the report."""
    import subprocess

    out = tmp_path / "ceiling"
    subprocess.run([sys.executable, str(RESULTS.parent / "ceiling.py"), "--episodes", "3", "--dagger-rounds", "1",
                    "--dagger-episodes", "3", "--report-seeds", "1", "--embed-dim", "16", "--hidden", "32",
                    "--heads", "2", "--epochs", "2", "--jobs", "2", "--set", "scenarios.observation.frames=3",
                    "--out", str(out)], check=True, timeout=900)
    doc = json.loads(out.with_suffix(".json").read_text())
    assert [s["stage"] for s in doc["stages"]] == ["behaviour cloning", "DAgger round 1"]
    assert doc["stages"][1]["states"] > doc["stages"][0]["states"] > doc["demonstration_states"]["oracle (collected)"]
    assert {k: doc["args"][k] for k in ("embed_dim", "hidden", "heads", "epochs")} == {
        "embed_dim": 16, "hidden": 32, "heads": 2, "epochs": 2}
    assert all(0.0 < s["train_accuracy"] <= 1.0 for s in doc["stages"])
    for s in doc["stages"]:  # the misses split by whether the oracle acted as idm would
        fit = s["label_fit"]
        assert 0 < fit["intervening_states"] < fit["oracle_states"] < s["states"]
        assert all(0.0 <= fit[k] <= 1.0 for k in ("accuracy_idm_labelled", "accuracy_oracle_follows_idm",
                                                   "accuracy_oracle_intervenes", "intervening_predicted_as_idm"))
        assert sum(f["states"] for f in fit["per_family"].values()) == s["states"]
        assert set(fit["per_family"]) <= set(doc["groups"]["collected"]) | set(doc["groups"]["nominal"])
    assert "--embed-dim 16 --hidden 32 --heads 2 --epochs 2 --set scenarios.observation.frames=3" in doc["command"]
    assert doc["observation"]["frames"] == 3 and "Observation: 3 frames of 8 slots" in out.with_suffix(".md").read_text()
    md = out.with_suffix(".md").read_text()
    assert "cloning the oracle" in md and "Network: embed 16, hidden 32, heads 2" in md
    assert "| accuracy, oracle intervenes |" in md and "| family | states | accuracy |" in md
    assert doc["baseline_fit"]["parameters"] > doc["args"]["parameters"] and "The pre-stage's network" in md


def test_the_learner_throughput_part_runs_a_round_at_the_default_schedule():
    """performance.py's learner row: a DPO round on 2,000 synthetic pairs of real-shaped states,
    at the config's round parameters (the steps grow with the takeovers the pairs stand for)."""
    import importlib.util

    import torch
    from tensordict import TensorDict

    from corevla.config import load_config
    from corevla.policy.network import PolicySpec, build_policy
    from learner.rounds import round_params
    from learner.train import steps_per_epoch

    spec = importlib.util.spec_from_file_location("bench_learner", RESULTS.parent / "learner.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    cfg = load_config(None, ["learner.epochs=2"])
    reference = build_policy(PolicySpec(), seed=0).eval()
    g = torch.Generator().manual_seed(0)
    demos = TensorDict({"observation": torch.rand((600, *PolicySpec().obs_shape), generator=g)}, batch_size=[600])
    got = bench.throughput(cfg, reference, demos)
    hp = round_params(cfg, "dpo")
    assert got["epochs"] == 2 and got["steps"] == 2 * steps_per_epoch(hp, 2000, 50)
    assert got["round_wall_s"] > 0 and got["pairs_per_s"] > 0 and got["pure_dpo_pairs_per_s"] > 0


def test_efficacy_set_reaches_every_loop_before_the_variant_and_a_cache_holds_one_set(tmp_path):
    """--set overrides the config of the pre-stage, every loop, round and evaluation: in a loop's
    overrides it comes after the benchmark's own and before the variant's (which may change the
    gate). A --work cache made with other overrides, or a bad override, is refused before any work."""
    import subprocess

    given = ("learner.pretrain_epochs=40", "loop.gate_max_seeds=30")
    sets = efficacy.loop_sets("dpo-gate-20", 0, 20, (10, 20), given)
    assert sets.index("loop.gate_look_seeds=10") < sets.index(given[0]) < sets.index(given[1])
    assert sets[-2:] == efficacy.VARIANTS["dpo-gate-20"][1]  # the variant's own, last
    script = str(Path(efficacy.__file__))
    work = tmp_path / "work"
    (work / "base" / "registry").mkdir(parents=True)
    (work / "sets.json").write_text(json.dumps(["learner.pretrain_epochs=40"]))
    r = subprocess.run([sys.executable, script, "--work", str(work), "--set", "learner.pretrain_epochs=12"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "was made with --set ['learner.pretrain_epochs=40']" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, script, "--work", str(work), "--set", "learner.pretrain_epoch=12"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "learner.pretrain_epoch: unknown key" in r.stderr, r.stderr


def test_an_evaluation_may_drive_more_seeds_of_the_nominal_families(tmp_path):
    """`--nominal-report-seeds`: real `idm` episodes, one report seed a long-tail family and three a
    nominal one; the cache holds for those counts and is redone for others."""
    out = tmp_path / "idm.json"
    doc = efficacy.job_eval(None, "idm", 1, str(out), (), 3)
    counts = {f: sum(r["family"] == f for r in doc["rows"]) for f in {r["family"] for r in doc["rows"]}}
    assert {f: counts[f] for f in efficacy.NOMINAL} == {"highway-dense": 3, "merge-ramp": 3}
    assert all(counts[f] == 1 for f in efficacy.COLLECTED + efficacy.HELD_OUT)
    seeds = [r["seed"] for r in doc["rows"] if r["family"] == "merge-ramp"]
    assert seeds == [2_000_000, 2_000_001, 2_000_002]  # the report set's first seeds
    assert efficacy.job_eval(None, "idm", 1, str(out), (), 3) == doc  # cached
    again = efficacy.job_eval(None, "idm", 1, str(out), (), 2)  # other counts: driven again
    assert sum(r["family"] == "merge-ramp" for r in again["rows"]) == 2 and again["nominal_seeds"] == 2


@pytest.mark.parametrize("name", ["nominal", "nominal-prestage"])
def test_the_committed_nominal_report_is_what_its_json_makes_and_the_docs_quote_it(name):
    """Nominal driving on 600 episodes a policy: the Markdown is the JSON's, the floor columns are
    the gate's own test, the anatomy of the failures counts every failed episode once, and the
    the benchmarks page quotes the command and each policy's pooled figure."""
    import nominal
    from orchestrator.stats import floor_p

    doc = json.loads((RESULTS / f"{name}.json").read_text())
    assert nominal.render(doc) == (RESULTS / f"{name}.md").read_text()
    for row in doc["policies"]:
        if row.get("anatomy"):
            a = row["anatomy"]
            assert a["failed"] == len(row["failed"]) == a["no_lane_change"] + a["idm_would_too"] + a["idm_would_not"]
            assert [f"{r['family']}/{r['seed']}" for r in row["anatomy_rows"]] == row["failed"]
    readme = " ".join(BENCHMARKS_PAGE.read_text().split())
    assert doc["command"] in readme
    for row in doc["policies"]:
        p = row["pooled"]
        assert p["n"] == 2 * doc["seeds"] == sum(f["n"] for f in row["families"].values())
        assert p["floors"]["0.99"]["p"] == floor_p(p["successes"], p["n"], 0.99)
        assert f"{p['successes']}/{p['n']}" in readme, row["label"]


def test_the_anatomy_of_a_failed_episode_is_its_last_lane_change_checked_against_idm(tmp_path):
    """Real `random` episodes (a policy that changes lanes into traffic): each failed one is
    driven again and its last lane change found and put to `idm` in the state it was taken in."""
    import nominal
    from corevla.episode.evaluate import PolicyRef, evaluate

    ref = PolicyRef.builtin("random")
    tasks = [("highway-dense", 1_000_000 + i) for i in range(6)]
    doc = {"rows": evaluate(ref, tasks, processes=1)}
    failed = [r for r in doc["rows"] if not r["success"]]
    assert failed, "random drives every one of these seeds: pick others"
    got = nominal.anatomy("random", ref, doc, 1, tmp_path / "why.json", lambda _: None)
    assert [(r["family"], r["seed"]) for r in got["rows"]] == [(r["family"], r["seed"]) for r in failed]
    for row, ep in zip(got["rows"], failed):
        if row["lane_change"] is None:
            assert row["idm_agrees"] is None
        else:
            assert row["lane_change"] in ("left", "right") and isinstance(row["idm_agrees"], bool)
            assert 0 <= row["step"] < row["steps"] == ep["steps"]
    counts = nominal._anatomy_counts(got)
    assert counts["failed"] == len(failed) == (counts["no_lane_change"] + counts["idm_would_too"]
                                               + counts["idm_would_not"])
    assert nominal.anatomy("random", ref, doc, 1, tmp_path / "why.json", None) == got  # from the cache


def test_the_long_tail_profile_is_the_configuration_its_study_measured(tmp_path):
    """``configs/long-tail.yaml`` is the committed study's ``--set`` overrides plus its variant's
    (the pooled long-tail gate), and nothing else."""
    from corevla.config import load_config

    doc = json.loads((RESULTS / "efficacy-pretrain-dagger-pool.json").read_text())
    profile = load_config(RESULTS.parents[1] / "configs" / "long-tail.yaml", [], tmp_path)
    measured = load_config(None, [*doc["args"]["sets"], *efficacy.VARIANTS["dpo-pool-long-tail"][1]], tmp_path)
    assert profile == measured
    assert profile != load_config(None, [], tmp_path)
    assert doc["args"]["seeds"] == [0, 1, 2] and "dpo-pool-long-tail" in doc["methods"]


def test_the_sensitivity_calibration_quick_run(tmp_path):
    """The calibration stage on idm as the champion, 3 report seeds of each nominal family: every
    candidate drives the champion's episodes, and a candidate forced to FASTER at every close call
    is measured against it, pair by pair."""
    import subprocess

    out = tmp_path / "out"
    r = subprocess.run([sys.executable, str(Path(efficacy.__file__).with_name("sensitivity.py")), "calibrate",
                        "--champion", "idm", "--seeds", "3", "--probabilities", "0,1", "--gap", "150", "--jobs", "1",
                        "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads((out / "sensitivity-calibration.json").read_text())
    pol = doc["policies"]
    assert set(pol) == {"champion", "p=0", "p=1"} and all(p["episodes"] == 6 for p in pol.values())
    assert pol["p=0"]["successes"] == pol["champion"]["successes"] and pol["p=0"]["discordant"] == {"lost": 0, "won": 0}
    assert pol["p=1"]["version"] == "idm+faster(1,150m)"
    assert pol["p=1"]["regression"] == pytest.approx(
        (pol["p=1"]["discordant"]["lost"] - pol["p=1"]["discordant"]["won"]) / 6)
    assert "| p=1 (`idm+faster(1,150m)`)" in (out / "sensitivity-calibration.md").read_text()


@pytest.mark.parametrize("name", ["sensitivity-calibration", "sensitivity-calibration-bracket"])
def test_the_committed_sensitivity_calibration_is_what_its_json_makes(name):
    import sensitivity

    doc = json.loads((RESULTS / f"{name}.json").read_text())
    assert (RESULTS / f"{name}.md").read_text() == sensitivity.render(doc)
    pol = doc["policies"]
    for label, p in pol.items():  # the regression is the discordant pairs, pair by pair, over the same seeds
        assert p["regression"] == pytest.approx((p["discordant"]["lost"] - p["discordant"]["won"]) / p["episodes"])
        assert p["successes"] == doc["outcomes"][label].count("1")


def test_the_sensitivity_gates_quick_run(tmp_path):
    """The table and gates stages on idm as the champion, 30 gate seeds of each nominal family: a
    candidate forced to FASTER at every close call is rejected by both designs, the champion
    against itself never is, and a bank of that candidate's failures catches it forgetting the
    champion's fixes. Each gate looks its episodes up in the table, and asks for no more
    episodes than its budget allows."""
    import subprocess

    script = str(Path(efficacy.__file__).with_name("sensitivity.py"))
    work, out = tmp_path / "work", tmp_path / "out"
    r = subprocess.run([sys.executable, script, "table", "--champion", "idm", "--seeds", "30", "--probabilities", "0.5,1",
                        "--gap", "150", "--jobs", "1", "--work", str(work)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    table = json.loads((work / "table.json").read_text())
    assert len(table["tasks"]) == 60 and set(table["policies"]) == {"champion", "p=0.5", "p=1"}
    r = subprocess.run([sys.executable, script, "gates", "--work", str(work), "--out", str(out), "--gates", "2",
                        "--looks", "1", "--census-budgets", "20", "--plain-budgets", "10", "--ancestor", "p=1",
                        "--forgets", "p=1", "--name", "g"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads((out / "g.json").read_text())
    runs = {(x["kind"], x["design"], x["candidate"]): x for x in doc["runs"]}
    lost = table["policies"]["champion"]["success"].count("1") - table["policies"]["p=1"]["success"].count("1")
    assert doc["truth"]["p=1"]["regression"] == pytest.approx(lost / 60) and lost > 3
    for design in ("census", "plain"):
        assert runs["regression", design, "champion"]["rejected"] == 0
        assert runs["regression", design, "p=1"]["rejected"] == 2
    assert runs["regression", "plain", "champion"]["episodes_mean"] == 2 * 2 * 10  # both policies, 10 pairs a family
    forgot = runs["forgets", "census+bank", "p=1"]
    assert forgot["rejected"] == 2 and forgot["reason"].startswith("forgets fixes")
    assert runs["forgets", "census+bank", "champion"]["rejected"] == 0
    assert (out / "g.md").read_text().startswith("# The gate's sensitivity: gates")
    # importance sampling inside the census, against the known population: both designs estimate
    # the true Δ (p=0.5's census as the reference: it fails often enough to fit a proposal on; p=1
    # fails more of the seeds it passes)
    r = subprocess.run([sys.executable, script, "census-importance", "--work", str(work), "--out", str(out),
                        "--reference", "p=0.5", "--candidate", "p=1", "--min-failures", "2", "--draws", "20",
                        "--repeats", "200", "--name", "ci"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads((out / "ci.json").read_text())
    assert set(doc["families"]) == {"highway-dense", "merge-ramp"}
    fitted = [f for f, d in doc["families"].items() if d["fitted_on"] >= 2]
    assert fitted and all(0 < doc["families"][f]["ess_fraction"] <= 1 for f in fitted)
    for f, d in doc["families"].items():
        for design in ("uniform", "importance"):
            assert d[design]["sd"] > 0, (f, design, d)  # the candidate fails some of the sampled seeds
            assert abs(d[design]["z_vs_truth"]) < 4, (f, design, d)  # unbiased, 200 estimates each
    assert (out / "ci.md").read_text().startswith("# The gate's sensitivity: importance sampling inside the census")


def test_the_committed_census_importance_is_what_its_json_makes_and_both_designs_are_unbiased():
    import sensitivity

    doc = json.loads((RESULTS / "sensitivity-census-importance.json").read_text())
    assert (RESULTS / "sensitivity-census-importance.md").read_text() == sensitivity.render_census_importance(doc)
    assert "--work" not in doc["command"] and "--out" not in doc["command"]
    for f, d in doc["families"].items():
        assert not d["default_uses_it"] and d["gain"] < 2.0  # why the gate draws these families uniformly
        for design in ("uniform", "importance"):
            assert abs(d[design]["z_vs_truth"]) < 3, (f, design)


def test_the_committed_sensitivity_gates_are_what_their_json_makes():
    import sensitivity

    doc = json.loads((RESULTS / "sensitivity-gates.json").read_text())
    assert (RESULTS / "sensitivity-gates.md").read_text() == sensitivity.render_gates(doc, doc["command"])
    assert "--work" not in doc["command"] and "--out" not in doc["command"]
    for run in doc["runs"]:
        assert run["rejected"] + run["promoted"] + run["inconclusive"] == doc["gates"]


def test_the_committed_importance_sampling_report_is_what_its_json_makes():
    import sensitivity

    doc = json.loads((RESULTS / "sensitivity-importance.json").read_text())
    assert (RESULTS / "sensitivity-importance.md").read_text() == sensitivity.render_importance(doc)
    for fam in doc["families"].values():  # the likelihood ratios average one: the mixture's density is what it draws
        assert abs(fam["weights"]["mean"] - 1.0) < 0.05 and fam["weights"]["max"] <= 1 / doc["epsilon"] + 1e-9

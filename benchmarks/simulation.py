"""The fast simulation path, measured: steps/s, identical digests, the oracle, the gate, the pre-stage.

Every comparison runs the stock road (highway-env's own ``Road``, ``scenarios.fast_road=false``)
and the fast road (:mod:`corevla.scenarios.road`) in the same process, seed by seed, in an
order that alternates, so both see the same machine. Parts (``--parts``, all by default):

- ``steps``: decision steps/s per process, per family, for ``idm`` and a network policy (an
  untrained, seeded one unless ``--checkpoint``) on every gate seed (``--seeds``), and whether
  every episode's trajectory digest (a SHA-256 chain over every step's state) is the same;
- ``oracle``: the lookahead oracle driving whole episodes, ``--oracle-seeds`` gate seeds per family;
- ``answers``: oracle answers per minute per worker on real ``idm`` failures of the long-tail
  families (``takeover/oracle.py``'s ``oracle_answer``, the worker's algorithm): before (the
  stock road, every lookahead on a fresh copy), with the fast road alone, and after (the fast
  road and the planner's reused rollouts), and whether the three answers are the same;
- ``prestage``: the default pre-stage (``corevla pretrain``) wall time, and whether the weights are the same;
- ``gate``: one gate decision's wall time (``orchestrator/gate.py``, idm against itself on the
  default gate families), and whether its verdict and episodes are the same;
- ``actors``: the embedded run with 1 and 2 actor processes (aggregate decision steps/s);
- ``scaling``: N processes on N cores, each driving the same episodes (:data:`SCALING_WORK`,
  ``idm``, fast road) from a started pool, N = 1 and 2: the aggregate rate against N x one's.

A run of some parts updates those parts in ``<out>.json`` and rewrites ``<out>.md`` from it
(default ``benchmarks/results/simulation``).

    python benchmarks/simulation.py               # every gate seed: about 1 hour on 2 cores
    python benchmarks/simulation.py --quick       # a few seeds of each part: about 3 minutes
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
RESULTS = Path(__file__).parent / "results"
PARTS = ("steps", "oracle", "answers", "prestage", "gate", "actors", "scaling")
SCALING_WORK = [("highway-dense", 4), ("cut-in", 4), ("jam-tail", 4)]  # (family, gate seeds): one actor's share
DENSE = ("highway-dense", "construction-zone", "merge-ramp", "jam-tail")  # 10+ IDM vehicles in view, queues


def _single_thread() -> None:
    import torch

    torch.set_num_threads(1)


def _policy(name: str, checkpoint: str | None):
    from corevla.policy.builtin import NetworkPolicy, make_policy

    if name == "network":
        if checkpoint:
            return NetworkPolicy.from_checkpoint(checkpoint)
        from corevla.policy.network import build_policy, observation_spec
        from corevla.scenarios.suite import ScenarioSuite

        return NetworkPolicy(build_policy(observation_spec(ScenarioSuite.default()), seed=0), "untrained-seed0", "seeded")
    if name == "oracle":
        from corevla.search import LookaheadPlanner

        return LookaheadPlanner()
    return make_policy(name)


def job_episodes(family: str, seeds: list[int], policy: str, checkpoint: str | None) -> dict:
    """Each seed on both roads (the first road alternates): steps, wall seconds, digests equal."""
    from corevla.config import CorevlaConfig
    from corevla.episode.rollout import run_episode
    from corevla.scenarios.switches import use_fast_road
    from corevla.scenarios.suite import ScenarioSuite

    _single_thread()
    fam = ScenarioSuite.default().get(family)
    det = CorevlaConfig().detectors
    pol = _policy(policy, checkpoint)
    rows = []
    for k, seed in enumerate(seeds):
        got = {}
        for fast in ((False, True) if k % 2 == 0 else (True, False)):
            use_fast_road(fast)
            t0 = time.perf_counter()
            res = run_episode(fam, seed, pol, det)
            got[fast] = (res.steps, time.perf_counter() - t0, res.digest, res.success)
        rows.append({"seed": seed, "steps": got[True][0], "stock_s": got[False][1], "fast_s": got[True][1],
                     "same": got[True][2] == got[False][2] and got[True][0] == got[False][0],
                     "success": got[True][3]})
    return {"family": family, "policy": policy, "rows": rows}


ANSWER_SETTINGS = {"before": (False, False), "fast road": (True, False), "after": (True, True)}  # (fast, reuse)


def job_answers(reports: list[dict]) -> dict:
    """The oracle worker's answer to each report in each of :data:`ANSWER_SETTINGS` (the order
    rotates): seconds, and the same answer in all."""
    from corevla.config import CorevlaConfig
    from corevla.scenarios.switches import use_fast_road
    from corevla.scenarios.suite import ScenarioSuite
    from corevla.schemas import FailureReport
    from corevla.takeover import Claim
    from takeover.oracle import oracle_answer

    _single_thread()
    cfg = CorevlaConfig()
    suite = ScenarioSuite.default()
    names = list(ANSWER_SETTINGS)
    rows = []
    for k, doc in enumerate(reports):
        report = FailureReport.model_validate(doc)
        claim = Claim(item_id=report.episode_id, lease_id="bench", lease_expires=time.time() + 3600, attempts=1,
                      report=report, takeover_before_s=cfg.queue.takeover_before_s)
        got = {}
        for name in names[k % 3:] + names[:k % 3]:
            fast, reuse = ANSWER_SETTINGS[name]
            use_fast_road(fast)
            t0 = time.perf_counter()
            rec = oracle_answer(claim, suite, cfg.detectors, worker_id="bench", horizon=cfg.takeover.horizon,
                                earlier_s=cfg.takeover.earlier_s, max_tries=cfg.takeover.max_tries, reuse=reuse)
            got[name] = (time.perf_counter() - t0, (rec.start_step, tuple(rec.takeover_actions), rec.digest,
                                                    rec.outcome.value))
        answers = {g[1] for g in got.values()}
        rows.append({"family": report.replay_key.family, **{f"{n}_s": got[n][0] for n in names},
                     "same": len(answers) == 1, "outcome": got["after"][1][3]})
    return {"rows": rows}


def collect_failures(per_family: int, say) -> list[dict]:
    """Failure reports of ``idm`` on the long-tail families' collection seeds, ``per_family`` each."""
    from corevla.config import CorevlaConfig
    from corevla.episode.rollout import run_episode
    from corevla.policy.builtin import make_policy
    from corevla.scenarios.suite import FamilyKind, ScenarioSuite

    det = CorevlaConfig().detectors
    pol = make_policy("idm")
    out = []
    for fam in ScenarioSuite.default().by_kind(FamilyKind.LONG_TAIL):
        found = 0
        for seed in fam.seeds.collection[:200]:
            res = run_episode(fam, seed, pol, det)
            if res.failure_report is not None and res.failure_reason is not None:
                out.append(res.failure_report.model_dump(mode="json", by_alias=True))
                found += 1
                if found == per_family:
                    break
        say(f"  {fam.name}: {found} idm failures")
    return out


def part_prestage(workdir: Path, say) -> dict:
    """The default pre-stage (``corevla pretrain``) on each road, one after the other."""
    import subprocess

    out = {}
    for fast in (False, True):
        side = "fast" if fast else "stock"
        cmd = [str(Path(sys.executable).with_name("corevla")), "pretrain", "--workdir", str(workdir / f"prestage-{side}"),
               "--set", f"scenarios.fast_road={'true' if fast else 'false'}", "--json"]
        t0 = time.perf_counter()
        r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            raise SystemExit(f"pretrain failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}")
        doc = json.loads(r.stdout)
        doc.pop("timings", None)  # seconds differ; everything else must not
        doc.get("history", {}).pop("wall_s", None)
        out[side] = {"wall_s": wall, "result": doc}
        say(f"  pre-stage on the {side} road: {wall:.0f} s")
    out["same"] = out["fast"]["result"] == out["stock"]["result"]  # success table, losses, metrics, DAgger rounds
    for side in ("fast", "stock"):
        out[side]["success"] = {f: row["successes"] for f, row in out[side]["result"]["success"].items()}
        out[side].pop("result")
    return out


def part_gate(look_seeds: int, max_seeds: int, say) -> dict:
    """One gate decision, idm against idm on three families (``benchmarks/gate.py``'s), on each road."""
    from benchmarks.gate import suite_of
    from corevla.config import load_config
    from orchestrator.bench import resolve_policy
    from orchestrator.gate import run_gate

    suite = suite_of(["highway-dense", "cut-in", "hard-brake"], look_seeds, max_seeds)
    idm = resolve_policy("idm", None)
    out = {}
    for fast in (False, True):
        side = "fast" if fast else "stock"
        cfg = load_config(None, [f"scenarios.fast_road={'true' if fast else 'false'}"])
        t0 = time.perf_counter()
        res = run_gate(cfg, idm, idm, suite)
        wall = time.perf_counter() - t0
        out[side] = {"wall_s": wall, "decision": res.verdict.value, "episodes": res.episodes,
                     "cells": [(c.name, c.n, c.candidate, c.baseline, c.decision) for c in res.cells]}
        say(f"  gate on the {side} road: {wall:.0f} s, {res.episodes} episodes, {res.verdict.value}")
    out["same"] = out["fast"]["cells"] == out["stock"]["cells"] and out["fast"]["decision"] == out["stock"]["decision"]
    return out


def part_actors(episodes: int, workdir: Path, say) -> dict:
    from benchmarks.performance import actor_scaling

    res = actor_scaling([1, 2], episodes, workdir)
    say(f"  actors: {res}")
    return res


def job_share(_: int) -> dict:
    """One actor's share of :data:`SCALING_WORK`: decision steps and seconds."""
    from corevla.config import CorevlaConfig
    from corevla.episode.rollout import run_episode
    from corevla.policy.builtin import make_policy
    from corevla.scenarios.switches import use_fast_road
    from corevla.scenarios.suite import ScenarioSuite

    _single_thread()
    use_fast_road(True)
    suite, det, pol = ScenarioSuite.default(), CorevlaConfig().detectors, make_policy("idm")
    t0 = time.perf_counter()
    steps = sum(run_episode(suite.get(f), s, pol, det).steps for f, n in SCALING_WORK for s in suite.get(f).seeds.gate[:n])
    return {"steps": steps, "wall_s": time.perf_counter() - t0}


def _warm(_: int) -> int:
    import importlib

    for name in ("torch", "corevla.episode.rollout", "corevla.policy.builtin"):  # paid before the clock starts
        importlib.import_module(name)
    return 0


def part_scaling(say) -> dict:
    out = {}
    for n in (1, 2):
        with ProcessPoolExecutor(n, mp_context=get_context("spawn")) as pool:
            list(pool.map(_warm, range(n)))
            t0 = time.perf_counter()
            shares = list(pool.map(job_share, range(n)))
            wall = time.perf_counter() - t0
        steps = sum(r["steps"] for r in shares)
        out[str(n)] = {"processes": n, "steps": steps, "wall_s": wall, "steps_per_s": steps / wall,
                       "per_process_steps_per_s": [r["steps"] / r["wall_s"] for r in shares]}
        say(f"  {n} process(es): {steps / wall:.1f} steps/s")
    out["efficiency"] = out["2"]["steps_per_s"] / (2 * out["1"]["steps_per_s"])
    return out


# -- summary -----------------------------------------------------------------------------------
def summarise_episodes(jobs: list[dict]) -> dict:
    by: dict = {}
    for j in jobs:
        d = by.setdefault(j["policy"], {}).setdefault(j["family"], {"episodes": 0, "same": 0, "steps": 0,
                                                                        "stock_s": 0.0, "fast_s": 0.0})
        for r in j["rows"]:
            d["episodes"] += 1
            d["same"] += int(r["same"])
            d["steps"] += r["steps"]
            d["stock_s"] += r["stock_s"]
            d["fast_s"] += r["fast_s"]
    for fams in by.values():
        for d in fams.values():
            d["stock_steps_per_s"] = d["steps"] / d["stock_s"]
            d["fast_steps_per_s"] = d["steps"] / d["fast_s"]
            d["speedup"] = d["stock_s"] / d["fast_s"]
    return by


def table(doc: dict) -> str:
    cmds = doc.get("commands") or {}
    runs: dict[str, list[str]] = {}
    for part, cmd in cmds.items():
        runs.setdefault(cmd, []).append(part)
    said = [f"`{c}` ({', '.join(ps)})" for c, ps in runs.items()] or [f"`python benchmarks/simulation.py{doc.get('args', '')}`"]
    lines = ["# The fast simulation path", "",
             "Measured with " + " and ".join(said) + f" on {doc['machine']}. Each comparison runs "
             "highway-env's stock road and the fast road in the same process, seed by seed, alternating which goes "
             "first. A digest is the SHA-256 chain over every step's state (uid, x, y, heading, speed, crashed of "
             "every object, and the time): the same digest is the same trajectory to the bit.", ""]
    eps = doc.get("episodes")
    if eps:
        lines += ["## Decision steps per second per process", "",
                  "| policy | family | episodes | same digests | stock steps/s | fast steps/s | speed-up |",
                  "|---|---|---|---|---|---|---|"]
        tot_e = tot_s = 0
        for policy, fams in eps.items():
            for fam, d in fams.items():
                same = f"{d['same']}/{d['episodes']}" if d["same"] == d["episodes"] else f"**{d['same']}/{d['episodes']}**"
                lines.append(f"| {policy} | {fam} | {d['episodes']} | {same} | "
                             f"{d['stock_steps_per_s']:.1f} | {d['fast_steps_per_s']:.1f} | ×{d['speedup']:.2f} |")
                tot_e += d["episodes"]
                tot_s += d["same"]
        lines += ["", f"Digests the same on {tot_s} of {tot_e} episodes"
                  + (f" (**{tot_e - tot_s} episode(s) differ**)." if tot_s < tot_e else ".")]
        for policy, fams in eps.items():
            dense = [fams[f]["speedup"] for f in DENSE if f in fams]
            lines.append(f"`{policy}`: slowest family ×{min(d['speedup'] for d in fams.values()):.2f}"
                         + (f", dense families ({', '.join(f for f in DENSE if f in fams)}) ×{min(dense):.2f} "
                            f"to ×{max(dense):.2f}" if dense else "") + ".")
        lines.append("")
    ans = doc.get("answers")
    if ans:
        rows = ans["rows"]
        names = [n for n in ANSWER_SETTINGS if f"{n}_s" in rows[0]]
        secs = {n: sum(r[f"{n}_s"] for r in rows) for n in names}
        same = sum(r["same"] for r in rows)
        recovered = sum(r["outcome"] == "recovered" for r in rows)
        lines += ["## Oracle answers", "",
                  f"{len(rows)} real `idm` failures of the long-tail families ({recovered} recovered), each answered "
                  f"by the oracle worker's algorithm in every setting: {same}/{len(rows)} the same answer (takeover "
                  "point, actions, digest, outcome). Before: the stock road, every lookahead simulated on a fresh "
                  "copy; after: the fast road, and the planner continues the rollout of the action it took.", "",
                  "| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names),
                  "| answers per minute per worker | " + " | ".join(f"{60 * len(rows) / secs[n]:.1f}" for n in names) + " |",
                  "| seconds per answer (mean) | " + " | ".join(f"{secs[n] / len(rows):.2f}" for n in names) + " |", ""]
    for part, title in (("prestage", "Pre-stage (the default config)"), ("gate", "One gate decision (idm against idm)")):
        d = doc.get(part)
        if d:
            lines += [f"## {title}", "", "| | stock road | fast road | same result |", "|---|---|---|---|",
                      f"| wall time | {d['stock']['wall_s']:.0f} s | {d['fast']['wall_s']:.0f} s | "
                      f"{'yes' if d['same'] else '**no**'} |", ""]
            if part == "gate":
                lines[-2:-1] = [lines[-2], f"| episodes, decision | {d['stock']['episodes']}, {d['stock']['decision']} | "
                                           f"{d['fast']['episodes']}, {d['fast']['decision']} | |"]
    act = doc.get("actors")
    if act:
        one, two = act.get("1") or act.get(1), act.get("2") or act.get(2)
        lines += ["## Actor processes (fast road)", "",
                  "| actor processes | aggregate decision steps/s (wall, incl. start-up) | per actor (while driving) |",
                  "|---|---|---|"]
        for n, d in (("1", one), ("2", two)):
            lines.append(f"| {n} | {d['aggregate_steps_per_s']:.1f} | {d['per_actor_steps_per_s']:.1f} |")
        lines.append("")
    sc = doc.get("scaling")
    if sc:
        work = ", ".join(f"{f} ×{n}" for f, n in SCALING_WORK)
        lines += ["## Simulation processes on cores (fast road)", "",
                  f"Each process drives the same episodes ({work} gate seeds, `idm`), from a started pool; the clock "
                  "runs from handing out the work to the last result.", "",
                  "| processes | aggregate decision steps/s | each process | against N × one |", "|---|---|---|---|"]
        for n in ("1", "2"):
            d = sc[n]
            lines.append(f"| {n} | {d['steps_per_s']:.1f} | " + ", ".join(f"{x:.1f}" for x in d["per_process_steps_per_s"])
                         + f" | {d['steps_per_s'] / (int(n) * sc['1']['steps_per_s']):.0%} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated, of {', '.join(PARTS)}")
    ap.add_argument("--seeds", type=int, default=100, help="gate seeds per family for idm and the network policy")
    ap.add_argument("--oracle-seeds", type=int, default=3, help="gate seeds per family the oracle drives")
    ap.add_argument("--failures", type=int, default=3, help="idm failures per long-tail family the oracle answers")
    ap.add_argument("--checkpoint", default=None, help="the network policy's checkpoint (default: an untrained seeded net)")
    ap.add_argument("--gate-look-seeds", type=int, default=20)
    ap.add_argument("--gate-max-seeds", type=int, default=40)
    ap.add_argument("--actor-episodes", type=int, default=6)
    ap.add_argument("--jobs", type=int, default=2, help="worker processes for the episode parts")
    ap.add_argument("--quick", action="store_true", help="2 seeds, 1 oracle seed, 1 failure, a small gate")
    ap.add_argument("--out", default=str(RESULTS / "simulation"))
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.oracle_seeds, args.failures = 2, 1, 1
        args.gate_look_seeds, args.gate_max_seeds, args.actor_episodes = 2, 2, 1
    parts = [p for p in args.parts.split(",") if p]
    bad = [p for p in parts if p not in PARTS]
    if bad:
        ap.error(f"--parts: unknown {', '.join(bad)}; expected some of {', '.join(PARTS)}")

    def say(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    jpath = out.with_suffix(".json")
    doc = json.loads(jpath.read_text()) if jpath.is_file() else {}
    import torch

    doc["machine"] = (f"{torch.get_num_threads()} cores, {platform.machine()}, Python {platform.python_version()}")
    shown = [a for a in sys.argv[1:] if a != "--out" and not a.startswith(str(RESULTS))]
    doc["args"] = (" " + " ".join(shown)) if shown else ""
    doc.setdefault("commands", {}).update({p: "python benchmarks/simulation.py" + doc["args"] for p in parts})
    t_all = time.time()
    from corevla.scenarios.suite import ScenarioSuite

    suite = ScenarioSuite.default()
    with ProcessPoolExecutor(args.jobs, mp_context=get_context("spawn")) as pool, \
            tempfile.TemporaryDirectory(prefix="corevla-sim-") as tmp:
        futures = []
        if "steps" in parts:
            for policy in ("idm", "network"):
                for fam in suite:
                    seeds = list(fam.seeds.gate[:args.seeds])
                    for k in range(0, len(seeds), 25):
                        futures.append(("steps", pool.submit(job_episodes, fam.name, seeds[k:k + 25], policy,
                                                              args.checkpoint)))
        if "oracle" in parts:
            for fam in suite:
                futures.append(("oracle", pool.submit(job_episodes, fam.name, list(fam.seeds.gate[:args.oracle_seeds]),
                                                      "oracle", None)))
        if "answers" in parts:
            say("collecting idm failures for the oracle to answer")
            reports = collect_failures(args.failures, say)
            for k in range(args.jobs):
                futures.append(("answers", pool.submit(job_answers, reports[k::args.jobs])))
        done = {"steps": [], "oracle": [], "answers": []}
        for k, (part, fut) in enumerate(futures):
            res = fut.result()
            done[part].append(res)
            say(f"[{k + 1}/{len(futures)}] {part} {res.get('family', '')} {res.get('policy', '')} "
                f"({time.time() - t_all:.0f} s)")
        if "steps" in parts or "oracle" in parts:
            prior = doc.get("episodes", {})
            fresh = summarise_episodes(done["steps"] + done["oracle"])
            if "steps" in parts:
                prior = {k: v for k, v in prior.items() if k == "oracle"}
            if "oracle" in parts:
                prior.pop("oracle", None)
            doc["episodes"] = {**prior, **fresh}
        if "answers" in parts:
            doc["answers"] = {"rows": [r for j in done["answers"] for r in j["rows"]]}
        if "prestage" in parts:
            doc["prestage"] = part_prestage(Path(tmp), say)
        if "gate" in parts:
            doc["gate"] = part_gate(args.gate_look_seeds, args.gate_max_seeds, say)
        if "actors" in parts:
            doc["actors"] = {str(k): v for k, v in part_actors(args.actor_episodes, Path(tmp), say).items()}
        if "scaling" in parts:
            doc["scaling"] = part_scaling(say)
    doc.setdefault("wall_s", {})
    for p in parts:
        doc["wall_s"][p] = time.time() - t_all  # cumulative within this run
    jpath.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    out.with_suffix(".md").write_text(table(doc))
    print(table(doc))


if __name__ == "__main__":
    main()

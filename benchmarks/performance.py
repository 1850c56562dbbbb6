"""The system's performance table, measured in one run.

Runs each component benchmark of this folder at a reduced size (each as its own process, the
way its own command runs it; outputs under ``<out>/parts/``), adds the actor-process scaling
measured here, and writes one table with the command that reproduces each row:

- actor decision steps/s against the bare env loop, per family (``actor_overhead.py``);
- 1 and 2 actor processes on the embedded run (aggregate decision steps/s);
- takeover-queue submits/s and acknowledgement p50/p99 (``takeover.py --submits-only``);
- registry ``@champion`` resolve p50/p99 and a 10 MB fetch (``registry.py``);
- the learner's pairs/s and round wall time on 2,000 pairs (``learner.py``'s throughput part);
- gate episodes per decision, sequential against fixed (``gate.py``);
- one loop round broken down by phase (``loop.py``; its pre-stage feeds the learner part).

Writes ``<out>.json`` and ``<out>.md`` (default ``benchmarks/results/performance``).

    python benchmarks/performance.py            # about 20 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
RESULTS = Path(__file__).parent / "results"


def _run(cmd: list[str], say) -> float:
    say("$ " + " ".join(cmd))
    t0 = time.time()
    r = subprocess.run([sys.executable, *cmd], cwd=REPO, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}")
    return time.time() - t0


def actor_scaling(counts: list[int], episodes: int, workdir: Path) -> dict:
    """The embedded run's actors alone (no queue), ``n`` processes × ``episodes`` each, on the
    default mix: aggregate decision steps/s over the run's wall time, and per actor."""
    from corevla.config import load_config
    from orchestrator.launch import run_embedded

    out = {}
    for n in counts:
        cfg = load_config(None, [f"actor.count={n}", f"actor.episodes={episodes}", "queue.submit=false"],
                          workdir / f"actors-{n}")
        t0 = time.perf_counter()
        rep = run_embedded(cfg, say=lambda m: None)
        wall = time.perf_counter() - t0
        steps = sum(e.steps for e in rep.episodes)
        drive = sum(e.wall_s for e in rep.episodes)
        out[str(n)] = {"episodes": len(rep.episodes), "steps": steps, "wall_s": wall,
                       "aggregate_steps_per_s": steps / wall, "per_actor_steps_per_s": steps / drive if drive else None}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(RESULTS / "performance"))
    ap.add_argument("--work", default=None, help="scratch folder (default: a temporary one)")
    ap.add_argument("--actor-episodes", type=int, default=8, help="episodes per actor in the scaling runs")
    args = ap.parse_args()
    out = Path(args.out)
    parts = Path(str(out) + "-parts")
    parts.mkdir(parents=True, exist_ok=True)
    work = Path(args.work or tempfile.mkdtemp(prefix="corevla-perf-"))
    t0 = time.time()

    def say(msg: str) -> None:
        print(f"[{(time.time() - t0) / 60:5.1f} min] {msg}", flush=True)

    cmds = {
        "actor": ["benchmarks/actor_overhead.py", "--seeds", "6", "--rounds", "2", "--family-seeds", "3",
                  "--out", str(parts / "actor_overhead")],
        "queue": ["benchmarks/takeover.py", "--submits-only", "--submits", "3000", "--out", str(parts)],
        "registry": ["benchmarks/registry.py", "--resolves", "1000", "--fetches", "10", "--publishes", "20",
                     "--out", str(parts)],
        "gate": ["benchmarks/gate.py", "--families", "highway-dense", "cut-in", "--look-seeds", "10", "--max-seeds",
                 "30", "--null-gates", "0", "--out", str(parts)],
        "loop": ["benchmarks/loop.py", "--workdir", str(work / "loop"), "--out", str(parts)],
    }
    # takeover.py --submits-only refreshes the submits beside the oracle part of an earlier full run
    if not (parts / "takeover.json").is_file():
        shutil.copy(RESULTS / "takeover.json", parts / "takeover.json")
    walls = {}
    for name, cmd in cmds.items():
        walls[name] = _run(cmd, say)
    say("actor processes: 1 and 2")
    scaling = actor_scaling([1, 2], args.actor_episodes, work)
    say("learner: a DPO round on 2,000 pairs (the loop's pre-stage as the reference)")
    import torch

    from benchmarks.learner import throughput
    from corevla.config import load_config
    from corevla.registry_api import load_policy
    from learner.data import load_dataset
    from learner.pretrain import demos_dir
    from orchestrator.wiring import open_registry_store

    cfg = load_config(None, [], work / "loop")
    reg = open_registry_store(cfg, create=False)
    try:
        reference, _ = load_policy(reg, "v1")
    finally:
        reg.close()
    demos, _ = load_dataset(demos_dir(cfg))
    learner = throughput(cfg, reference, demos)

    actor = json.loads((parts / "actor_overhead.json").read_text())
    queue = json.loads((parts / "takeover.json").read_text())["submits"]
    registry = json.loads((parts / "registry.json").read_text())
    gate = json.loads((parts / "gate.json").read_text())
    loop = json.loads((parts / "loop.json").read_text())
    doc = {"machine": f"{os.cpu_count()} cores, {platform.machine()}, Python {platform.python_version()}, "
                      f"torch {torch.__version__} ({torch.get_num_threads()} threads)",
           "wall_s": time.time() - t0, "commands": {k: shown(c, parts) for k, c in cmds.items()},
           "actor": actor, "actor_processes": scaling, "queue": queue, "registry": registry, "learner": learner,
           "gate": gate, "loop": loop, "part_wall_s": walls}
    Path(str(out) + ".json").write_text(json.dumps(doc, indent=1, default=float))
    Path(str(out) + ".md").write_text(table(doc))
    say(f"wrote {out}.md and {out}.json")
    print(table(doc))


def shown(cmd: list[str], parts: Path) -> str:
    """The command as the table shows it: the parts folder relative to the checkout, no scratch workdir."""
    out, skip = [], False
    for a in cmd:
        if skip:
            skip = False
            continue
        if a == "--workdir":
            skip = True
            continue
        p = Path(a)
        out.append(p.relative_to(REPO).as_posix() if p.is_absolute() and p.is_relative_to(REPO) else a)
    return "python " + " ".join(out)


def table(doc: dict) -> str:
    c = doc["commands"]
    a, o = doc["actor"], doc["actor"]["overhead"]
    lines = ["# Performance", "", f"One run of `python benchmarks/performance.py` on {doc['machine']}, "
             f"{doc['wall_s'] / 60:.0f} min. Each row names the command that reproduces it (at this run's size).", "",
             "| measurement | figure | reproduce |", "|---|---|---|"]
    lines.append(f"| actor step against the bare env loop ({o['scenario']}, same trajectory, MCAP through the writer) "
                 f"| {o['actor_steps_per_s']:.1f} vs {o['bare_steps_per_s']:.1f} decision steps/s (median paired ratio "
                 f"{o['ratio_median_paired']:.2f}) | `{c['actor']}` |")
    for fam, r in a["per_family"].items():
        lines.append(f"| {fam}: bare env (IDLE) / actor (idm) | {r['bare_idle_steps_per_s']:.0f} / "
                     f"{r['actor_idm_steps_per_s']:.0f} steps/s | `{c['actor']}` |")
    s = doc["actor_processes"]
    lines.append(f"| embedded run, 1 → 2 actor processes (aggregate, incl. start-up) | "
                 f"{s['1']['aggregate_steps_per_s']:.1f} → {s['2']['aggregate_steps_per_s']:.1f} steps/s "
                 f"(×{s['2']['aggregate_steps_per_s'] / s['1']['aggregate_steps_per_s']:.2f}; per actor "
                 f"{s['1']['per_actor_steps_per_s']:.1f} → {s['2']['per_actor_steps_per_s']:.1f}) | "
                 "`python benchmarks/performance.py` (actor_scaling) |")
    q = doc["queue"]
    lines.append(f"| takeover queue: durable submits ({q['threads']} clients, fsync before the ack) | "
                 f"{q['per_s']:,.0f}/s, ack p50 {q['p50_ms']:.1f} ms, p99 {q['p99_ms']:.1f} ms | `{c['queue']}` |")
    r, f = doc["registry"]["resolve"], doc["registry"]["fetch_10mb"]
    lines.append(f"| registry: resolve `@champion` over zenoh | p50 {r['p50_ms']:.2f} ms, p99 {r['p99_ms']:.2f} ms | "
                 f"`{c['registry']}` |")
    lines.append(f"| registry: fetch a {f['bytes'] / 1e6:.1f} MB checkpoint (hash-checked) | zenoh p50 "
                 f"{f['zenoh_p50_ms']:.0f} ms, local {f['local_p50_ms']:.0f} ms | `{c['registry']}` |")
    lr = doc["learner"]
    lines.append(f"| learner: DPO round on {lr['pairs']:,} pairs (+{lr['trajectory_pairs']} trajectory pairs, anchor, "
                 f"KL), {lr['epochs']} epochs | {lr['pairs_per_s']:,.0f} pairs/s, round {lr['round_wall_s']:.1f} s "
                 f"({lr['steps']} steps); pure per-state DPO {lr['pure_dpo_pairs_per_s']:,.0f} pairs/s | "
                 "`python benchmarks/learner.py` (throughput) |")
    g = doc["gate"]
    for case in sorted({x["case"] for x in g["cases"]}):
        rows = [x for x in g["cases"] if x["case"] == case]
        lines.append(f"| gate, {case} ({rows[0]['candidate']} vs {rows[0]['baseline']}, "
                     f"{len(g['families'])} families) | "
                     + "; ".join(f"{x['design']}: {x['episodes']} episodes, {x['verdict']}" for x in rows)
                     + f" | `{c['gate']}` |")
    lp = doc["loop"]
    t = lp["round"]["timings"]
    lines.append(f"| loop: one round on the embedded default ({len(lp['round']['takeovers'])} takeovers) | "
                 + ", ".join(f"{k} {v:.0f} s" for k, v in t.items() if v >= 0.5)
                 + f"; round {sum(v for k, v in t.items() if k != 'promote'):.0f} s (the gate's time includes the "
                   f"promotion); bootstrap (pre-stage) {lp['bootstrap_s']:.0f} s | `{c['loop']}` |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()

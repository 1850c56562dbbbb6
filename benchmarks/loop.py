"""One round of the loop on the embedded default, timed: the bootstrap, then collect (with the
oracle's answers), learn, gate and promote (and, on a promotion, the new champion's census).

Runs `corevla run` (the defaults: two actors, one oracle worker, eight takeovers, the round's
gate) on a fresh workdir and reads the loop's record, the round report and the queue:

    python benchmarks/loop.py            # about 10 minutes on 2 cores

Writes ``benchmarks/results/loop.json`` and ``loop.md``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from takeover.queue_store import QueueStore  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--set", action="append", default=[], help="config override KEY=VALUE (repeatable)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = ap.parse_args()
    wd = args.workdir or Path(tempfile.mkdtemp(prefix="corevla-loop-bench-")) / "wd"
    corevla = str(Path(sys.executable).with_name("corevla"))
    t0 = time.time()
    r = subprocess.run([corevla, "run", "--workdir", str(wd), "--json", *sum((["--set", s] for s in args.set), [])],
                       capture_output=True, text=True)
    wall = time.time() - t0
    if r.returncode != 0:
        sys.exit(f"corevla run failed ({r.returncode}): {r.stderr[-2000:]}")
    doc = json.loads(r.stdout)
    state = json.loads((wd / "loop" / "state.json").read_text())
    [rnd] = doc["rounds"]
    if rnd.get("report"):  # relative to the workdir: no path of this machine in the committed results
        rnd["report"] = Path(rnd["report"]).resolve().relative_to(wd.resolve()).as_posix()
    with QueueStore(wd / "queue" / "queue.db") as q:
        answers = [q.show(i).record.timings.get("wall_s") for i in rnd["takeovers"]]
        stats = q.stats().depth
    gate = json.loads((wd / "loop" / f"round-{rnd['number']}" / "gate.json").read_text())
    result = {"wall_s": wall, "bootstrap_s": state.get("bootstrap_s"),
              "bootstrap_census_s": state.get("bootstrap_census_s"), "round": rnd, "episodes": doc["episodes"],
              "answer_s": {"median": statistics.median(answers), "max": max(answers), "n": len(answers)},
              "queue": stats, "gate_episodes": gate["episodes"], "gate_looks": len(gate["looks"])}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "loop.json").write_text(json.dumps(result, indent=1))
    t = rnd["timings"]
    round_s = sum(v for k, v in t.items() if k != "promote")  # the gate's time includes the promotion
    md = "\n".join([
        "| phase | time |", "|---|---|",
        f"| bootstrap (the pre-stage, defaults) | {result['bootstrap_s']:.0f} s |",
        *([f"| … then the first champion's census (once per champion) | {result['bootstrap_census_s']:.0f} s |"]
          if result.get("bootstrap_census_s") is not None else []),
        f"| collect, until {len(rnd['takeovers'])} takeovers are answered | {t.get('collect', 0):.0f} s |",
        f"| … of which the oracle per answer | median {result['answer_s']['median']:.1f} s, max "
        f"{result['answer_s']['max']:.1f} s |",
        f"| learn | {t.get('learn', 0):.0f} s |",
        f"| gate ({gate['episodes']} episodes in {len(gate['looks'])} looks) | {t.get('gate', 0):.0f} s |",
        f"| promote (the verdict on the version, champion moved on a promote; part of the gate's time) | "
        f"{t.get('promote', 0):.2f} s |",
        *([f"| census of the new champion ({rnd.get('census_episodes', 0)} episodes; after a promotion) | "
           f"{t['census']:.0f} s |"] if "census" in t else []),
        f"| **the round** | **{round_s:.0f} s** |",
        f"| `corevla run`, start to end | {wall:.0f} s |",
        "", f"Verdict: {rnd['verdict']} ({rnd['candidate']} against {rnd['champion']}); takeovers "
            + ", ".join(f"{k} {v}" for k, v in sorted(rnd['families'].items())) + f"; {doc['episodes']} actor episodes."])
    (args.out / "loop.md").write_text(md + "\n")
    print(md)


if __name__ == "__main__":
    main()

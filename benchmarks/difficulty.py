"""Difficulty table of the scenario suite, with a solvability check of every long-tail failure.

For every family and every gate seed it drives the ``idm`` demonstrator, ``constant`` and
``random`` policies (success rate per family, failures by reason). Then every long-tail
episode the demonstrator failed is driven again by the lookahead oracle
(:mod:`corevla.search`), which shows that a careful driver (one that sees the scripted
future) survives it. Results go to ``benchmarks/results/difficulty.json`` and ``.md``.

Usage:
    python benchmarks/difficulty.py [--seeds 100] [--workers 2] [--families a,b] [--no-oracle]
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter, defaultdict
from multiprocessing import Pool
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def _episode(job: tuple[str, int, str]) -> dict:
    from corevla.episode.rollout import run_episode
    from corevla.config import CorevlaConfig
    from corevla.policy.builtin import make_policy
    from corevla.scenarios import ScenarioSuite
    from corevla.search import LookaheadPlanner

    family, seed, policy = job
    fam = ScenarioSuite.default().get(family)
    pol = LookaheadPlanner() if policy == "oracle" else make_policy(policy)
    t = time.perf_counter()
    res = run_episode(fam, seed, pol, CorevlaConfig().detectors)
    return {"family": family, "seed": seed, "policy": policy, "success": res.success,
            "reason": res.failure_reason.value if res.failure_reason else None, "steps": res.steps,
            "wall_s": time.perf_counter() - t}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=100, help="gate seeds per family (default: all 100)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--families", default="", help="comma-separated subset (default: all)")
    ap.add_argument("--policies", default="idm,constant,random")
    ap.add_argument("--no-oracle", action="store_true", help="skip the solvability check")
    ap.add_argument("--out", default=str(RESULTS / "difficulty"))
    ap.add_argument("--replot", action="store_true", help="only redraw the plot (and the .md) from --out's .json")
    args = ap.parse_args()
    out = Path(args.out)
    if args.replot:
        doc = json.loads(out.with_suffix(".json").read_text())
        out.with_suffix(".md").write_text(render(doc, [p for p in args.policies.split(",")]) + plot(doc, out))
        return

    from corevla.scenarios import FamilyKind, ScenarioSuite

    suite = ScenarioSuite.default()
    fams = [suite.get(f) for f in args.families.split(",")] if args.families else list(suite)
    policies = args.policies.split(",")
    jobs = [(f.name, s, p) for f in fams for s in f.seeds.gate[: args.seeds] for p in policies]
    t0 = time.time()
    rows: list[dict] = []
    with Pool(args.workers) as pool:
        for i, r in enumerate(pool.imap_unordered(_episode, jobs, chunksize=4), 1):
            rows.append(r)
            if i % 50 == 0:
                print(f"  {i}/{len(jobs)} episodes, {time.time() - t0:.0f} s", flush=True)
        long_tail = {f.name for f in fams if f.kind is FamilyKind.LONG_TAIL}
        redo = [(r["family"], r["seed"], "oracle") for r in rows
                if r["policy"] == "idm" and not r["success"] and r["family"] in long_tail]
        if not args.no_oracle and redo:
            print(f"oracle on {len(redo)} demonstrator failures", flush=True)
            for i, r in enumerate(pool.imap_unordered(_episode, redo), 1):
                rows.append(r)
                if i % 20 == 0:
                    print(f"  {i}/{len(redo)} oracle episodes, {time.time() - t0:.0f} s", flush=True)
    table: dict[str, dict] = defaultdict(dict)
    for f in fams:
        for p in [*policies, "oracle"]:
            sel = [r for r in rows if r["family"] == f.name and r["policy"] == p]
            if sel:
                table[f.name][p] = {"n": len(sel), "success": sum(r["success"] for r in sel),
                                    "reasons": dict(Counter(r["reason"] for r in sel if not r["success"])),
                                    "mean_wall_s": sum(r["wall_s"] for r in sel) / len(sel)}
    doc = {"seeds_per_family": args.seeds, "wall_s": time.time() - t0, "table": table,
           "kinds": {f.name: f.kind.value for f in fams}, "episodes": rows}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    md = render(doc, policies) + plot(doc, out)
    out.with_suffix(".md").write_text(md)
    print(md)
    print(f"total {time.time() - t0:.0f} s")


def render(doc: dict, policies: list[str]) -> str:
    table, kinds = doc["table"], doc["kinds"]
    lines = [f"Gate seeds per family: {doc['seeds_per_family']}. Success = {', '.join(policies)} success count; "
             "oracle = demonstrator failures (long tail) the lookahead oracle survived.", "",
             "| family | kind | " + " | ".join(policies) + " | idm failures by reason | oracle solves idm failures |",
             "|---|---|" + "---|" * len(policies) + "---|---|"]
    for fam, row in table.items():
        cells = [f"{row[p]['success']}/{row[p]['n']}" for p in policies if p in row]
        reasons = ", ".join(f"{k} {v}" for k, v in row.get("idm", {}).get("reasons", {}).items()) or "-"
        orc = row.get("oracle")
        lines.append(f"| {fam} | {kinds[fam]} | " + " | ".join(cells) + f" | {reasons} | "
                     + (f"{orc['success']}/{orc['n']}" if orc else "-") + " |")
    return "\n".join(lines) + "\n"


def plot(doc: dict, out: Path) -> str:
    """Success per family and policy on the gate seeds; the Markdown that embeds it."""
    from corevla.viz.plots import grouped_bars

    table = doc["table"]
    fams = list(table)
    policies = list(dict.fromkeys(p for row in table.values() for p in row if p != "oracle"))
    path = out.with_name(out.name + ".png")
    grouped_bars(fams, {p: [table[f][p]["success"] / table[f][p]["n"] if p in table[f] else 0.0 for f in fams]
                        for p in policies}, path, title=f"success on {doc['seeds_per_family']} gate seeds per family",
                 ylabel="success", ylim=(0, 1.05))
    return f"\n![success per family and policy]({path.name})\n"


if __name__ == "__main__":
    main()

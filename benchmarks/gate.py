"""The regression gate's cost and error rate: sequential against fixed sample size, and the
false-rejection rate of a policy against itself.

1. Three cases on the same families — a clearly worse candidate (``constant`` against ``idm``),
   a clearly better one (``idm`` against ``constant``) and the same policy against itself (``idm``
   against ``idm``) — each gated three times at the same error rates: sequentially (looks of
   ``--look-seeds`` seeds up to ``--max-seeds``) with Pocock-type and with O'Brien–Fleming-type
   alpha spending, and at a fixed sample size (one look at ``--max-seeds``). Episodes used, wall
   time and the verdict of each.
2. ``--null-gates`` gates of ``idm`` against itself on independent episodes (the baseline drives
   other seeds of the collection set than the candidate, so the outcomes differ by chance while
   the null hypothesis holds exactly): how many reject (the false-rejection rate; at most alpha).

Writes ``benchmarks/results/gate.json`` and ``gate.md``.

    python benchmarks/gate.py                      # about 25 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from corevla.config import load_config  # noqa: E402
from orchestrator.bench import Suite, resolve_policy  # noqa: E402
from orchestrator.gate import run_gate  # noqa: E402

CASES = {"clearly worse": ("constant", "idm"), "clearly better": ("idm", "constant"), "itself": ("idm", "idm")}


def suite_of(families: list[str], look: int, most: int, seed_set: str = "gate", alpha: float = 0.05,
             spending: str = "pocock") -> Suite:
    return Suite.model_validate({"name": "bench", "seed_set": seed_set, "families": families,
                                 "gate": {"alpha": alpha, "look_seeds": look, "max_seeds": most, "spending": spending}})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--families", nargs="+", default=["highway-dense", "cut-in", "hard-brake"])
    ap.add_argument("--look-seeds", type=int, default=20)
    ap.add_argument("--max-seeds", type=int, default=60)
    ap.add_argument("--null-gates", type=int, default=20)
    ap.add_argument("--null-family", default="cut-in")
    ap.add_argument("--null-seeds", type=int, default=40)
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    ap.add_argument("--replot", action="store_true", help="only redraw gate.png (and gate.md) from --out's gate.json")
    args = ap.parse_args()
    cfg = load_config(None, [f"learner.processes={args.processes}"])
    say = lambda m: print(m, flush=True)  # noqa: E731
    if args.replot:
        doc = json.loads((args.out / "gate.json").read_text())
        (args.out / "gate.md").write_text(render(doc) + plot(doc, args.out / "gate.png"))
        return
    cases = []
    for case, (cand, base) in CASES.items():
        for design, look, spending in (("sequential, Pocock", args.look_seeds, "pocock"),
                                       ("sequential, O'Brien-Fleming", args.look_seeds, "obrien-fleming"),
                                       ("fixed", args.max_seeds, "pocock")):
            suite = suite_of(args.families, look, args.max_seeds, spending=spending)
            res = run_gate(cfg, resolve_policy(cand, None), resolve_policy(base, None), suite)
            row = {"case": case, "candidate": cand, "baseline": base, "design": design, "verdict": res.verdict.value,
                   "episodes": res.episodes, "looks": len(res.looks), "wall_s": round(res.wall_s, 1)}
            cases.append(row)
            say(f"{case:15s} {design:28s}: {row['verdict']:12s} {row['episodes']:5d} episodes, {row['looks']} look(s), "
                f"{row['wall_s']:.0f} s")
    null = []
    t0 = time.perf_counter()
    suite = suite_of([args.null_family], args.look_seeds, args.null_seeds, seed_set="collection")
    idm = resolve_policy("idm", None)
    for i in range(args.null_gates):
        res = run_gate(cfg, idm, idm, suite, seed_offset=2 * args.null_seeds * i, baseline_seed_offset=args.null_seeds)
        null.append({"gate": i, "verdict": res.verdict.value, "episodes": res.episodes,
                     "cells": {c.name: c.decision for c in res.cells},
                     "success_delta": next(c.delta for c in res.cells if c.metric == "success")})
        say(f"null gate {i + 1}/{args.null_gates}: {res.verdict.value} (success Δ {null[-1]['success_delta']:+.3f})")
    rejected = sum(n["verdict"] == "reject" for n in null)
    doc = {"families": args.families, "look_seeds": args.look_seeds, "max_seeds": args.max_seeds, "alpha": 0.05,
           "processes": args.processes, "cases": cases,
           "null": {"family": args.null_family, "seeds": args.null_seeds, "gates": null, "rejected": rejected,
                    "false_rejection_rate": rejected / max(1, len(null)), "wall_s": round(time.perf_counter() - t0, 1)}}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "gate.json").write_text(json.dumps(doc, indent=1))
    md = render(doc) + plot(doc, args.out / "gate.png")
    (args.out / "gate.md").write_text(md)
    print(md)


def plot(doc: dict, path: Path) -> str:
    """Episodes to a decision per case and design (the verdict over each bar); the Markdown that embeds it."""
    from corevla.viz.plots import grouped_bars

    cases = list(dict.fromkeys(r["case"] for r in doc["cases"]))
    designs = list(dict.fromkeys(r["design"] for r in doc["cases"]))
    at = {(r["case"], r["design"]): r for r in doc["cases"]}
    grouped_bars(cases, {d: [at[(c, d)]["episodes"] for c in cases] for d in designs}, path,
                 title=f"gate: episodes to a decision ({', '.join(doc['families'])})", ylabel="episodes",
                 labels={d: [at[(c, d)]["verdict"] for c in cases] for d in designs})
    return f"\n![episodes to a decision, sequential against fixed]({path.name})\n"


def render(doc: dict) -> str:
    lines = [f"Families {', '.join(doc['families'])}; gate seeds; looks of {doc['look_seeds']} seeds up to "
             f"{doc['max_seeds']} per family (fixed: one look at {doc['max_seeds']}); alpha {doc['alpha']} per side "
             "(the null gates: Pocock spending); "
             f"{doc['processes']} processes.", "",
             "| case | design | verdict | episodes | looks | wall [s] |", "|---|---|---|---|---|---|"]
    for r in doc["cases"]:
        lines.append(f"| {r['case']} ({r['candidate']} vs {r['baseline']}) | {r['design']} | {r['verdict']} | "
                     f"{r['episodes']} | {r['looks']} | {r['wall_s']:.0f} |")
    n = doc["null"]
    lines += ["", f"`idm` against itself on independent episodes ({n['family']}, {n['seeds']} collection seeds per "
                  f"arm and gate, {len(n['gates'])} gates): **{n['rejected']} rejected** "
                  f"(false-rejection rate {n['false_rejection_rate']:.2f}; alpha {doc['alpha']}); verdicts "
                  + ", ".join(f"{v} {sum(g['verdict'] == v for g in n['gates'])}"
                              for v in ("promote", "reject", "inconclusive")) + f"; {n['wall_s']:.0f} s."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()

"""The gate's sensitivity: candidates with calibrated nominal regressions, and what gates see.

Stage ``calibrate`` (this file's first stage; the gates follow it): the champion is the default
pre-stage v1 (``corevla pretrain``, deterministic; trained once in ``--work`` and cached). Each
candidate is the champion made worse on purpose, :class:`corevla.policy.perturbed.ForcedFaster`:
with probability p, a decision taken while a vehicle is within ``--gap`` metres ahead in the
ego's lane is FASTER. The true size of each regression is measured once on ``--seeds`` report
seeds of each nominal family (the report set, so the gate seeds stay fresh for the gates): the
champion and every candidate drive the same episodes; the regression is the champion's pooled
success minus the candidate's, with its paired 95% interval (bootstrap over seeds).

Writes ``--name``.json and .md (default ``sensitivity-calibration``) under ``--out``.

Usage:
    python benchmarks/sensitivity.py calibrate [--probabilities 0.02,0.05,0.1,0.2] [--gap 60]
        [--seeds 1000] [--work DIR] [--champion v1|idm] [--jobs 2] [--out benchmarks/results]
        [--name sensitivity-calibration]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
# the packages, before benchmarks/learner.py, registry.py and takeover.py can shadow them
import learner.pretrain  # noqa: E402,F401
import registry.store  # noqa: E402,F401
import takeover.queue_store  # noqa: E402,F401

sys.path.insert(0, str(Path(__file__).resolve().parent))

from efficacy import _machine  # noqa: E402
from nominal import pretrained  # noqa: E402

RESULTS = Path(__file__).parent / "results"


def champion_ref(work: Path, say):
    """The default pre-stage v1, as a policy reference (trained once in ``work``)."""
    from corevla.config import load_config
    from corevla.episode.evaluate import PolicyRef
    from corevla.registry_api import load_policy
    from orchestrator import wiring

    wd = pretrained(work, "v1", [], say)
    cfg = load_config(None, [], wd)
    reg = wiring.open_registry_store(cfg)
    try:
        net, record = load_policy(reg, "@champion")
    finally:
        reg.close()
    return PolicyRef.of_network(net, record.label)


def calibrate(args, say) -> dict:
    from corevla.episode.evaluate import evaluate
    from corevla.scenarios.suite import FamilyKind, ScenarioSuite
    from orchestrator.stats import bootstrap_mean, wilson

    suite = ScenarioSuite.default()
    families = [f.name for f in suite.by_kind(FamilyKind.NOMINAL)]
    tasks = [(f, int(s)) for f in families for s in list(suite.get(f).seeds.report)[:args.seeds]]
    from corevla.episode.evaluate import PolicyRef

    champ = champion_ref(args.work, say) if args.champion == "v1" else PolicyRef.builtin(args.champion)
    refs = {"champion": champ, **{f"p={p:g}": champ.made_faster(p, args.gap) for p in args.probabilities}}
    rows: dict[str, list[dict]] = {}
    for label, ref in refs.items():
        t0 = time.perf_counter()
        rows[label] = evaluate(ref, tasks, processes=args.jobs)
        say(f"{label}: {sum(r['success'] for r in rows[label])}/{len(tasks)} in {time.perf_counter() - t0:.0f} s")
    base = rows["champion"]
    # the champion's close calls: flagged by a detector (a near miss) or a minimum time to collision under 2 s
    risky = [bool(b["flagged"]) or not b["success"] or (b["metrics"].get("min_ttc") is not None
                                                          and b["metrics"]["min_ttc"] < 2.0) for b in base]
    out = {"machine": _machine(), "seeds": args.seeds, "families": families, "gap_m": args.gap,
           "champion": args.champion, "risky": sum(risky), "policies": {},
           "outcomes": {"seeds": [[f, s] for f, s in tasks],
                        **{label: "".join("1" if r["success"] else "0" for r in rs) for label, rs in rows.items()},
                        "risky": "".join("1" if x else "0" for x in risky)}}
    for label, rs in rows.items():
        k = sum(r["success"] for r in rs)
        lo, hi = wilson(k, len(rs))
        diff = [float(b["success"]) - float(r["success"]) for b, r in zip(base, rs)]
        d, dlo, dhi = bootstrap_mean(diff, 0.95)
        out["policies"][label] = {
            "version": refs[label].build().version, "successes": k, "episodes": len(rs), "rate": k / len(rs),
            "low": lo, "high": hi, "regression": d, "regression_low": dlo, "regression_high": dhi,
            "by_family": {f: sum(r["success"] for r in rs if r["family"] == f) for f in families},
            "discordant": {"lost": sum(b["success"] and not r["success"] for b, r in zip(base, rs)),
                           "won": sum(r["success"] and not b["success"] for b, r in zip(base, rs))},
            # where the new failures land: on the champion's close calls (a stratum known from its census) or not
            "lost_on_risky": sum(b["success"] and not r["success"] and k for b, r, k in zip(base, rs, risky))}
    return out


def render(doc: dict) -> str:
    lines = ["# The gate's sensitivity: calibrated nominal regressions", "",
             f"Measured with `python benchmarks/sensitivity.py calibrate --seeds {doc['seeds']} --gap {doc['gap_m']:g} "
             f"--probabilities {','.join(k[2:] for k in doc['policies'] if k.startswith('p='))}` "
             f"on {doc['machine']}: {doc['seeds']} report seeds of each nominal family "
             f"({', '.join(doc['families'])}), the same episodes for every policy. A candidate is the champion "
             f"({doc['champion']}) forced to FASTER with probability p when a vehicle is within {doc['gap_m']:g} m ahead in its lane. "
             "The regression is the champion's success minus the candidate's, with its paired 95% bootstrap interval. "
             f"The champion's close calls (flagged, failed, or a minimum time to collision under 2 s): "
             f"{doc['risky']} of {len(doc['outcomes']['seeds'])} episodes; the last column says how many of each "
             "candidate's newly lost pairs fall on them.", "",
             "| policy | success | by family | regression [95%] | pairs lost / won | lost on close calls |",
             "|---|---|---|---|---|---|"]
    for label, p in doc["policies"].items():
        fam = ", ".join(f"{k} {v}" for k, v in p["by_family"].items())
        lines.append(f"| {label} (`{p['version']}`) | {p['successes']}/{p['episodes']} {p['rate']:.1%} "
                     f"[{p['low']:.1%}, {p['high']:.1%}] | {fam} | {p['regression']:+.3f} "
                     f"[{p['regression_low']:+.3f}, {p['regression_high']:+.3f}] | "
                     f"{p['discordant']['lost']} / {p['discordant']['won']} | {p['lost_on_risky']} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("stage", choices=["calibrate"])
    ap.add_argument("--probabilities", type=lambda s: [float(x) for x in s.split(",")], default=[0.02, 0.05, 0.1, 0.2])
    ap.add_argument("--gap", type=float, default=60.0, help="a vehicle this close ahead [m] lets the coin force FASTER")
    ap.add_argument("--seeds", type=int, default=1000, help="report seeds per nominal family")
    ap.add_argument("--work", type=Path, default=Path("corevla-sensitivity"), help="cache folder of the pre-stage")
    ap.add_argument("--champion", default="v1", help="v1 (the default pre-stage) or a built-in policy (idm: a quick run)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--name", default="sensitivity-calibration", help="the results' file name (without .json / .md)")
    args = ap.parse_args()
    say = lambda m: print(m, flush=True)  # noqa: E731
    doc = calibrate(args, say)
    if args.champion != "v1":
        doc["note"] = f"a quick run with {args.champion} as the champion"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.json").write_text(json.dumps(doc, indent=1))
    (args.out / f"{args.name}.md").write_text(render(doc))
    say(render(doc))


if __name__ == "__main__":
    main()

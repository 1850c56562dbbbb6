"""Nominal driving, measured tightly enough to speak of 99%: success on many seeds of the nominal
families, per policy, and the absolute floors the gate could show each at.

The efficacy report drives 10 to 20 report seeds a family: 40/40 nominal there has a Wilson 95%
interval of [91%, 100%], which cannot tell 99% from 95%. This drives ``--seeds`` seeds of each
nominal family's gate set (default 300: the 600 episodes the gate's nominal floor drives at its
default ``gate.floor_seeds``) for:

- ``idm``, the demonstrator the pre-stage clones;
- ``oracle``, the lookahead oracle (:class:`corevla.search.LookaheadPlanner`) that answers takeovers,
  driven on every seed;
- the pre-stage v1 of the default config (``corevla pretrain``, deterministic), and pre-stages of
  other configs: ``--pretrain LABEL=KEY.PATH=VALUE[,KEY.PATH=VALUE...]`` (repeatable), each trained
  in ``--work``/LABEL and cached there.

For each: success with its Wilson 95% interval, per family and pooled, the failures by reason, what
ended each failed episode (driven again, the same episode: its last lane change, and whether ``idm``
would have made it in that state; not for the oracle), and for the floors 0.95, 0.98 and 0.99 the p-value of the gate's floor test
(:func:`orchestrator.stats.floor_p`, H0: success < floor) on these episodes and whether it is shown
at alpha 0.05. Writes ``--name``.md and ``--name``.json under ``--out``.

Usage:
    python benchmarks/nominal.py [--seeds 300] [--policies idm,oracle,v1]
        [--pretrain epochs-40=learner.pretrain_epochs=40 ...] [--work DIR] [--jobs 2]
        [--out benchmarks/results] [--name nominal]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from efficacy import _machine  # noqa: E402  (the machine as every efficacy report names it)

RESULTS = Path(__file__).parent / "results"
FLOORS = (0.95, 0.98, 0.99)
ALPHA = 0.05


def _oracle_episode(task: tuple[str, int]) -> dict:
    """One episode of the lookahead oracle in a pool worker (the worker's own policy is unused)."""
    from corevla.episode.evaluate import worker_state
    from corevla.episode.rollout import run_episode
    from corevla.search import LookaheadPlanner

    family, seed = task
    w = worker_state()
    res = run_episode(w["suite"].get(family), int(seed), LookaheadPlanner(), w["detectors"])
    return {"family": family, "seed": int(seed), "success": bool(res.success),
            "failure_reason": res.failure_reason.value if res.failure_reason else None, "steps": int(res.steps)}


def _anatomy(task: tuple[str, int]) -> dict:
    """One failed episode driven again by the pool worker's policy (deterministic: the same
    episode), and its last lane change checked against ``idm`` in the state it was taken in."""
    from corevla.episode.evaluate import worker_state
    from corevla.episode.rollout import run_episode
    from corevla.policy.builtin import LANE_LEFT, LANE_RIGHT, IDMPolicy

    family, seed = task
    w = worker_state()
    fam = w["suite"].get(family)
    res = run_episode(fam, int(seed), w["policy"], w["detectors"])
    actions = list(res.replay_key.actions)
    changes = [k for k, a in enumerate(actions) if a in (LANE_LEFT, LANE_RIGHT)]
    if not changes:
        return {"family": family, "seed": int(seed), "lane_change": None, "idm_agrees": None, "step": None}
    last = changes[-1]
    env, obs = fam.make_env(int(seed), config=res.replay_key.config)
    for a in actions[:last]:
        obs, *_ = env.step(a)
    said = IDMPolicy().act(obs, env.unwrapped).action
    env.close()
    return {"family": family, "seed": int(seed), "lane_change": "left" if actions[last] == LANE_LEFT else "right",
            "idm_agrees": said == actions[last], "step": last, "steps": len(actions)}


def anatomy(label: str, ref, doc: dict, jobs: int, cache: Path, say) -> dict:
    """What ended each failed episode of ``doc``: its last lane change, and whether ``idm`` would
    have made it in that state (cached in ``cache``)."""
    from corevla.episode.evaluate import run_pool

    failed = [(r["family"], r["seed"]) for r in doc["rows"] if not r["success"]]
    if cache.is_file():
        got = json.loads(cache.read_text())
        if got.get("tasks") == [list(t) for t in failed]:
            return got
    say(f"{label}: the last lane change of {len(failed)} failed episodes")
    rows = run_pool(_anatomy, failed, policy=ref, processes=jobs)
    got = {"tasks": [list(t) for t in failed], "rows": rows}
    cache.write_text(json.dumps(got))
    return got


def _anatomy_counts(got: dict) -> dict:
    rows = got["rows"]
    unsafe = [r for r in rows if r["lane_change"] and not r["idm_agrees"]]
    return {"failed": len(rows), "no_lane_change": sum(r["lane_change"] is None for r in rows),
            "idm_would_too": sum(bool(r["lane_change"]) and bool(r["idm_agrees"]) for r in rows),
            "idm_would_not": len(unsafe), "idm_would_not_first_decision": sum(r["step"] == 0 for r in unsafe),
            "idm_would_not_left": sum(r["lane_change"] == "left" for r in unsafe)}


def pretrained(work: Path, label: str, sets: list[str], say) -> Path:
    """The workdir holding the pre-stage v1 of the default config with ``sets`` (trained once, cached)."""
    from corevla.config import load_config
    from learner.pretrain import run_pretrain
    from orchestrator import wiring

    wd = work / label
    marker = wd / "pretrain.json"
    if marker.is_file() and json.loads(marker.read_text()).get("sets") == sets:
        return wd
    if wd.exists() and not marker.is_file():
        raise SystemExit(f"--work {work}: {wd} exists but holds no finished pre-stage; remove it or give another --work")
    if marker.is_file():
        raise SystemExit(f"--work {work}: {label} was trained with --set {json.loads(marker.read_text())['sets']}, "
                         f"not {sets}: give another label or --work")
    say(f"pre-stage {label} (corevla pretrain{''.join(f' --set {s}' for s in sets) or ', the default'})")
    cfg = load_config(None, sets, wd)
    t0 = time.perf_counter()
    reg = wiring.open_registry_store(cfg)
    try:
        res = run_pretrain(cfg, reg, say=say)
    finally:
        reg.close()
    marker.write_text(json.dumps({"sets": sets, "version": res.version, "wall_s": time.perf_counter() - t0}))
    return wd


def drive(label: str, ref, oracle: bool, tasks: list[tuple[str, int]], jobs: int, cache: Path, say) -> dict:
    """Every (family, seed) of ``tasks`` by one policy; cached in ``cache``."""
    from corevla.episode.evaluate import evaluate, run_pool

    if cache.is_file():
        doc = json.loads(cache.read_text())
        if doc.get("tasks") == [list(t) for t in tasks]:
            return doc
    t0 = time.perf_counter()
    say(f"{label}: {len(tasks)} episodes on {jobs} process(es)")
    if oracle:
        rows = run_pool(_oracle_episode, tasks, policy=None, processes=jobs)
    else:
        rows = evaluate(ref, tasks, processes=jobs)
    doc = {"label": label, "tasks": [list(t) for t in tasks], "wall_s": time.perf_counter() - t0,
           "rows": [{k: r[k] for k in ("family", "seed", "success", "failure_reason", "steps")} for r in rows]}
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(doc))
    return doc


def summarise(doc: dict, families: list[str], why: dict | None = None) -> dict:
    from orchestrator.stats import floor_p, wilson

    def part(rows: list[dict]) -> dict:
        n, ok = len(rows), sum(r["success"] for r in rows)
        lo, hi = wilson(ok, n)
        reasons: dict[str, int] = {}
        for r in rows:
            if not r["success"]:
                reasons[r["failure_reason"] or "unknown"] = reasons.get(r["failure_reason"] or "unknown", 0) + 1
        return {"n": n, "successes": ok, "rate": ok / n if n else float("nan"), "low": lo, "high": hi,
                "failures": reasons}

    rows = doc["rows"]
    pooled = part(rows)
    pooled["floors"] = {f"{f:g}": {"p": floor_p(pooled["successes"], pooled["n"], f),
                                   "shown": floor_p(pooled["successes"], pooled["n"], f) <= ALPHA} for f in FLOORS}
    return {"label": doc["label"], "wall_s": doc["wall_s"], "pooled": pooled,
            "families": {f: part([r for r in rows if r["family"] == f]) for f in families},
            "failed": [f"{r['family']}/{r['seed']}" for r in rows if not r["success"]],
            "anatomy": _anatomy_counts(why) if why else None, "anatomy_rows": why["rows"] if why else None}


def render(doc: dict) -> str:
    fams = doc["families"]
    lines = ["# Nominal driving on many seeds", "",
             f"Measured with `{doc['command']}` on {doc['machine']}: {doc['seeds']} gate seeds of each nominal family "
             f"({', '.join(fams)}), {doc['seeds'] * len(fams)} episodes a policy. Success with its Wilson 95% interval; "
             f"the floor columns give the p-value of the gate's floor test (H0: success < floor, exact binomial) on these "
             f"episodes, **bold** where it is shown at alpha {ALPHA:g}.", "",
             "| policy | " + " | ".join(fams) + " | nominal, pooled | failures | "
             + " | ".join(f"floor {f:g}" for f in FLOORS) + " |",
             "|---|" + "---|" * len(fams) + "---|---|" + "---|" * len(FLOORS)]
    for row in doc["policies"]:
        p = row["pooled"]
        cells = [f"{row['families'][f]['successes']}/{row['families'][f]['n']}" for f in fams]
        fl = [f"**{p['floors'][f'{f:g}']['p']:.3g}**" if p["floors"][f"{f:g}"]["shown"]
              else f"{p['floors'][f'{f:g}']['p']:.3g}" for f in FLOORS]
        why = ", ".join(f"{k} {v}" for k, v in p["failures"].items()) or "none"
        lines.append(f"| {row['label']} | " + " | ".join(cells) + f" | {p['successes']}/{p['n']} {p['rate']:.1%} "
                     f"[{p['low']:.1%}, {p['high']:.1%}] | {why} | " + " | ".join(fl) + " |")
    told = [row for row in doc["policies"] if row.get("anatomy")]
    if told:
        lines += ["", "What ended the failed episodes: each was driven again (the same episode) and its last lane "
                  "change checked against `idm` in the state the policy took it in.", "",
                  "| policy | failed | a lane change idm would not make (at the first decision; to the left) "
                  "| a lane change idm makes too | no lane change |", "|---|---|---|---|---|"]
        for row in told:
            a = row["anatomy"]
            lines.append(f"| {row['label']} | {a['failed']} | {a['idm_would_not']} ({a['idm_would_not_first_decision']}; "
                         f"{a['idm_would_not_left']}) | {a['idm_would_too']} | {a['no_lane_change']} |")
    lines += ["", "Pre-stages: " + "; ".join(f"`{k}`: {', '.join(v['sets']) or 'the default config'} "
                                              f"({v['version']}, trained in {v['wall_s']:.0f} s)"
                                              for k, v in doc["pretrain"].items()) + "."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=300, help="gate seeds of each nominal family (default 300)")
    ap.add_argument("--policies", default="idm,oracle,v1",
                    help="comma-separated: idm, oracle, v1 (the default pre-stage) (default idm,oracle,v1)")
    ap.add_argument("--pretrain", action="append", default=[], metavar="LABEL=KEY.PATH=VALUE[,...]",
                    help="also a pre-stage trained with these config values, named LABEL (repeatable)")
    ap.add_argument("--jobs", type=int, default=2, help="processes (default 2)")
    ap.add_argument("--work", type=Path, default=Path("corevla-nominal"), help="cache folder (default corevla-nominal)")
    ap.add_argument("--out", type=Path, default=RESULTS, help="where the report goes (default benchmarks/results)")
    ap.add_argument("--name", default="nominal", help="report file names (default nominal)")
    args = ap.parse_args()

    from corevla.errors import CorevlaError
    from corevla.episode.evaluate import PolicyRef
    from corevla.scenarios.suite import FamilyKind, ScenarioSuite
    from orchestrator.bench import resolve_policy
    from orchestrator.wiring import open_registry_store
    from corevla.config import load_config

    t0 = time.time()

    def say(msg: str) -> None:
        print(f"[{(time.time() - t0) / 60:5.1f} min] {msg}", flush=True)

    known = {"idm", "oracle", "v1"}
    wanted = [p.strip() for p in args.policies.split(",") if p.strip()]
    bad = [p for p in wanted if p not in known]
    variants: dict[str, list[str]] = {}
    for spec in args.pretrain:
        label, _, sets = spec.partition("=")
        if not label or not sets or label in known or not all("=" in s for s in sets.split(",")):
            ap.error(f"--pretrain {spec!r}: expected LABEL=KEY.PATH=VALUE[,KEY.PATH=VALUE...] with a label other "
                     f"than {', '.join(sorted(known))}")
        variants[label] = sets.split(",")
    if bad:
        ap.error(f"--policies: unknown {', '.join(bad)}; expected some of idm, oracle, v1")
    suite = ScenarioSuite.default()
    families = [f.name for f in suite.by_kind(FamilyKind.NOMINAL)]
    have = min(len(suite.get(f).seeds.gate) for f in families)
    if not 1 <= args.seeds <= have:
        ap.error(f"--seeds {args.seeds}: expected 1 to {have} (the nominal families' gate seed sets)")
    tasks = [(f, int(s)) for f in families for s in list(suite.get(f).seeds.gate)[:args.seeds]]
    pretrain_sets = {**({"v1": []} if "v1" in wanted else {}), **variants}
    rows, pre = [], {}
    try:
        for label in [p for p in wanted if p != "v1"]:
            ref = None if label == "oracle" else PolicyRef.builtin(label)
            doc = drive(label, ref, label == "oracle", tasks, args.jobs, args.work / "episodes" / f"{label}.json", say)
            why = None if label == "oracle" else anatomy(label, ref, doc, args.jobs,
                                                         args.work / "episodes" / f"{label}-anatomy.json", say)
            rows.append(summarise(doc, families, why))
        for label, sets in pretrain_sets.items():
            wd = pretrained(args.work, label, sets, say)
            marker = json.loads((wd / "pretrain.json").read_text())
            pre[label] = marker
            reg = open_registry_store(load_config(None, sets, wd))
            try:
                ref = resolve_policy(marker["version"], reg).ref
            finally:
                reg.close()
            doc = drive(label, ref, False, tasks, args.jobs, args.work / "episodes" / f"{label}.json", say)
            why = anatomy(label, ref, doc, args.jobs, args.work / "episodes" / f"{label}-anatomy.json", say)
            rows.append(summarise(doc, families, why))
    except CorevlaError as exc:
        raise SystemExit(f"error: {exc}") from None
    command = ("python benchmarks/nominal.py" + (f" --seeds {args.seeds}" if args.seeds != 300 else "")
               + (f" --policies {args.policies}" if args.policies != "idm,oracle,v1" else "")
               + "".join(f" --pretrain {s}" for s in args.pretrain))
    doc = {"command": command, "seeds": args.seeds, "families": families, "alpha": ALPHA, "floors": list(FLOORS),
           "machine": f"{_machine()}, {args.jobs} process(es)",
           "policies": rows, "pretrain": pre}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.json").write_text(json.dumps(doc, indent=1))
    md = render(doc)
    (args.out / f"{args.name}.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()

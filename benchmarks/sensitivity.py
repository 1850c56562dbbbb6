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

Then ``table`` (every policy on the first gate seeds of each nominal family, driven once),
``gates`` (20 gates per design and budget, their episodes looked up in the table),
``importance`` (a proposal over the declared parameters against 5,000 plain episodes) and
``census-importance`` (the gate's importance design inside the census against uniform draws,
where the table gives the truth).

Usage:
    python benchmarks/sensitivity.py calibrate [--probabilities 0.02,0.05,0.1,0.2] [--gap 60]
        [--seeds 1000] [--work DIR] [--champion v1|idm] [--jobs 2] [--out benchmarks/results]
        [--name sensitivity-calibration]
    python benchmarks/sensitivity.py table --probabilities 0.33 --seeds 1000 --work DIR
    python benchmarks/sensitivity.py census-importance --work DIR --probability 0.33 --draws 500 --repeats 2000
"""

from __future__ import annotations

import argparse
import json
import math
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


def table(args, say) -> dict:
    """Every policy's episode on the first ``--seeds`` gate seeds of each nominal family: the
    population the gates of the next stage sample (a gate of this benchmark looks its episodes up
    here instead of driving them again: an episode is a function of policy and seed, and the gate
    stage checks that on a sample by driving it)."""
    from corevla.episode.evaluate import PolicyRef, evaluate
    from corevla.scenarios.suite import FamilyKind, ScenarioSuite

    suite = ScenarioSuite.default()
    families = args.families or [f.name for f in suite.by_kind(FamilyKind.NOMINAL)]
    tasks = [(f, int(s)) for f in families for s in list(suite.get(f).seeds.gate)[:args.seeds]]
    champ = champion_ref(args.work, say) if args.champion == "v1" else PolicyRef.builtin(args.champion)
    refs = {"champion": champ, **{f"p={p:g}": champ.made_faster(p, args.gap) for p in args.probabilities},
            **{name: PolicyRef.builtin(name) for name in args.builtins}}
    doc = {"machine": _machine(), "seeds": args.seeds, "families": families, "gap_m": args.gap,
           "champion": args.champion, "tasks": [[f, s] for f, s in tasks], "policies": {}}
    for label, ref in refs.items():
        t0 = time.perf_counter()
        rows = evaluate(ref, tasks, processes=args.jobs)
        wall = time.perf_counter() - t0
        doc["policies"][label] = {
            "version": ref.build().version, "seconds": wall,
            "success": "".join("1" if r["success"] else "0" for r in rows),
            "flagged": "".join("1" if r["flagged"] else "0" for r in rows),
            "driving_score": [round(float(r["metrics"]["driving_score"]), 4) for r in rows],
            "min_ttc": [None if r["metrics"].get("min_ttc") is None else round(float(r["metrics"]["min_ttc"]), 3)
                        for r in rows],
            "failure_reason": [r["failure_reason"] for r in rows],
            "steps": [r["steps"] for r in rows], "digest": [r["digest"] for r in rows]}
        say(f"{label}: {sum(r['success'] for r in rows)}/{len(tasks)} in {wall:.0f} s")
        (args.work / f"{args.table}.partial").write_text(json.dumps(doc))
    return doc


def _load_tables(work: Path, names: str) -> dict:
    """The tables named (comma-separated files in ``work``), merged: the same tasks' policies side by
    side, other tasks' rows appended (a policy missing from a table has no row there)."""
    docs = [json.loads((work / n).read_text()) for n in names.split(",")]
    out = docs[0]
    for d in docs[1:]:
        if d["tasks"] == out["tasks"]:
            out["policies"].update(d["policies"])
            continue
        n0, n1 = len(out["tasks"]), len(d["tasks"])
        for label, p in out["policies"].items():
            q = d["policies"].get(label)
            for key in ("success", "flagged"):
                p[key] += q[key] if q else "?" * n1
            for key in ("driving_score", "min_ttc", "failure_reason", "steps", "digest"):
                p[key] += q[key] if q else [None] * n1
        for label, q in d["policies"].items():
            if label not in out["policies"]:
                out["policies"][label] = {**{k: v for k, v in q.items() if not isinstance(v, (list, str)) or k == "version"},
                                          **{k: "?" * n0 + q[k] for k in ("success", "flagged")},
                                          **{k: [None] * n0 + q[k] for k in ("driving_score", "min_ttc", "failure_reason",
                                                                               "steps", "digest")}}
        out["tasks"] += d["tasks"]
        out["families"] += [f for f in d["families"] if f not in out["families"]]
    return out


class TablePool:
    """An episode pool that looks each (policy, family, seed) episode up in the table instead of
    driving it again: ``names`` maps the gate's policy names (candidate, baseline, root) to the
    table's labels. Counts what it was asked for."""

    def __init__(self, doc: dict, names: dict[str, str]) -> None:
        self.names, self.asked = names, 0
        self.index = {(f, int(s)): i for i, (f, s) in enumerate(doc["tasks"])}
        self.doc = doc

    def row(self, label: str, family: str, seed: int) -> dict:
        p, i = self.doc["policies"][label], self.index[family, int(seed)]
        return {"family": family, "seed": int(seed), "success": p["success"][i] == "1",
                "failure_reason": p["failure_reason"][i], "steps": p["steps"][i], "digest": p["digest"][i],
                "flagged": p["flagged"][i] == "1",
                "metrics": {"driving_score": p["driving_score"][i], "min_ttc": p["min_ttc"][i]}}

    def label(self, who: str, family: str) -> str:
        name = self.names[who]
        return name if isinstance(name, str) else name.get(family, name["*"])

    def run(self, tasks, progress=None) -> list[dict]:
        self.asked += len(tasks)
        return [self.row(self.label(who, f), f, s) for who, f, s in tasks]


def _suite(design: str, budget: int, looks: int, margin: float, reject: float, *, families=None, targets=(),
           tail_margin: float = 0.05, tail_seeds: int = 200, bank_cases: int = 0, census_seeds: int = 1000):
    """The benchmark's suite: the nominal families alone, paired (``plain``: ``budget`` seeds per
    family) or by census (``census``: ``budget`` draws per family from the 1000-seed census)."""
    from orchestrator.bench import Suite

    gate = {"alpha": 0.05, "margins": {"success": tail_margin, "driving_score": tail_margin},
            "nominal_margins": {"success": margin, "driving_score": margin},
            "nominal_reject_margins": {"success": reject, "driving_score": margin}, "pool_nominal": False,
            "root_margin": None, "bank_cases": bank_cases, "targets": list(targets)}
    if design == "plain":
        gate.update(look_seeds=math.ceil(budget / looks), max_seeds=budget, census={"seeds": 0})
    else:  # the paired families (long tail) keep their own budget; the census draws spread over the same looks
        gate.update(look_seeds=math.ceil(tail_seeds / looks), max_seeds=tail_seeds,
                    census={"seeds": census_seeds, "sample_seeds": budget})
    return Suite.model_validate({"name": f"sensitivity-{design}", "seed_set": "gate",
                                 "families": families or ["highway-dense", "merge-ramp"], "gate": gate})


def _truth(doc: dict, families: list[str]) -> dict:
    """Each policy's regression against the champion on the table's episodes of ``families``
    (success and driving score, pooled), and its measured seconds per episode."""
    champ = doc["policies"]["champion"]
    idx = [i for i, (f, _) in enumerate(doc["tasks"]) if f in families]
    out = {}
    for label, p in doc["policies"].items():
        if any(p["success"][i] == "?" for i in idx):
            continue
        by = {f: [i for i in idx if doc["tasks"][i][0] == f] for f in families}
        out[label] = {"regression": sum((champ["success"][i] == "1") - (p["success"][i] == "1") for i in idx) / len(idx),
                      "by_family": {f: sum((champ["success"][i] == "1") - (p["success"][i] == "1") for i in ix) / len(ix)
                                    for f, ix in by.items()},
                      "score_regression": sum(champ["driving_score"][i] - p["driving_score"][i] for i in idx) / len(idx),
                      "seconds_per_episode": p["seconds"] / sum(x != "?" for x in p["success"])}
    return out


def gates(args, say) -> dict:
    """``--gates`` gates of each candidate against the champion per design and budget, on the
    table's episodes; fresh seeds per gate (plain: the gate's seed offset moves by its budget;
    census: a fresh draw order). Three kinds: the calibrated nominal regressions (and the champion
    against itself); with a long-tail family in the tables and ``--better`` (a built-in policy of
    the tables), a candidate that drives as the champion on the nominal families and as that
    policy on the long-tail one; with ``--ancestor``, a bank of that policy's failures the
    champion fixed, and a candidate that forgets them."""
    import tempfile

    from corevla.bank import BankOutcome, BankSource
    from corevla.config import load_config
    from corevla.episode.evaluate import PolicyRef
    from orchestrator.bench import ResolvedPolicy
    from orchestrator.gate import run_gate
    from takeover.queue_store import QueueStore

    doc = _load_tables(args.work, args.table)
    nominal = ["highway-dense", "merge-ramp"]
    tail = [f for f in doc["families"] if f not in nominal]
    truth = _truth(doc, nominal)
    out = {"machine": _machine(), "table": {k: v for k, v in doc.items() if k not in ("tasks", "policies")},
           "truth": truth, "gates": args.gates, "margin": args.margin, "reject_margin": args.reject,
           "tail_margin": args.tail_margin, "looks": args.looks, "runs": []}
    cfg = load_config(None, [], args.work / "gates")
    fake = lambda label: ResolvedPolicy(PolicyRef.builtin("idm"), label)  # noqa: E731  (never driven: looked up)
    pace = {label: p["seconds"] / sum(x != "?" for x in p["success"]) for label, p in doc["policies"].items()}

    args.out.mkdir(parents=True, exist_ok=True)
    partial = args.out / f"{args.name}.json.partial"

    def run(kind: str, design: str, budget: int, suite, names: dict, label: str, bank=None, **extra) -> dict:
        verdicts, episodes, walls, named = [], [], [], []
        for i in range(args.gates):
            pool = TablePool(doc, names)
            offset = i * budget if design == "plain" else i
            t0 = time.perf_counter()
            # the table's labels stand for the policies; the census cache is keyed by the (fake)
            # ref, so each gate starts from a cache folder of its own
            gcfg = cfg.with_workdir(args.work / "gates" / f"{kind}-{design}-{budget}-{label}-{i}")
            res = run_gate(gcfg, fake(label), fake("champion"), suite, seed_offset=offset, pool=pool, bank=bank)
            compute = time.perf_counter() - t0
            census_eps = sum(x["episodes"] for x in res.looks if x.get("census"))
            driven = res.episodes - census_eps
            verdicts.append(res.verdict.value)
            episodes.append(driven)
            cand = names["candidate"]
            per = pace[cand] if isinstance(cand, str) else max(pace[v] for v in cand.values())
            # what a driven gate takes: its episodes at the table's measured pace, plus this gate's own compute
            walls.append(driven * per + compute)
            named += [r for r in res.reasons if r.startswith("forgets")][:1]
        row = {"kind": kind, "design": design, "budget": budget, "candidate": label, "rejected": verdicts.count("reject"),
               "promoted": verdicts.count("promote"), "inconclusive": verdicts.count("inconclusive"),
               "episodes_mean": sum(episodes) / len(episodes), "seconds_mean": sum(walls) / len(walls), **extra}
        if named:
            row["reason"] = named[0]
        out["runs"].append(row)
        partial.write_text(json.dumps(out, indent=1))  # what is done so far survives a crash of a later run
        say(f"{kind} {design} {budget}: {label}: rejected {row['rejected']}, promoted {row['promoted']} of "
            f"{args.gates}, {row['episodes_mean']:.0f} episodes, {row['seconds_mean']:.0f} s")
        return row

    for design, budgets in (("census", args.census_budgets), ("plain", args.plain_budgets)):
        for budget in budgets:
            suite = _suite(design, budget, args.looks, args.margin, args.reject, census_seeds=doc["seeds"])
            for label in truth:
                if label in args.builtins_skip:
                    continue
                run("regression", design, budget, suite, {"candidate": label, "baseline": "champion"}, label,
                    regression=truth[label]["regression"])
    if args.drive:  # the same gate driven for real: its wall time, and the table's verdict and digests
        refs = {"champion": champion_ref(args.work, say)}
        label = args.drive
        prob = float(label.split("=")[1])
        cand_ref = refs["champion"].made_faster(prob, doc["gap_m"])
        for design, budget in (("census", args.census_budgets[-1]), ("plain", args.plain_budgets[0])):
            suite = _suite(design, budget, args.looks, args.margin, args.reject, census_seeds=doc["seeds"])
            gcfg = cfg.with_workdir(args.work / "gates" / f"drive-{design}-{budget}")
            looked = run_gate(gcfg, fake(label), fake("champion"), suite, seed_offset=0,
                              pool=TablePool(doc, {"candidate": label, "baseline": "champion"}))
            t0 = time.perf_counter()
            real = run_gate(gcfg.with_workdir(args.work / "gates" / f"drive-real-{design}-{budget}"),
                            ResolvedPolicy(cand_ref, label), ResolvedPolicy(refs["champion"], "champion"), suite,
                            seed_offset=0)
            wall = time.perf_counter() - t0
            same = ([c.decision for c in real.cells] == [c.decision for c in looked.cells]
                    and real.verdict == looked.verdict and real.episodes == looked.episodes)
            out.setdefault("driven", []).append({
                "design": design, "budget": budget, "candidate": label, "verdict": real.verdict.value,
                "episodes": real.episodes, "census_episodes": sum(x["episodes"] for x in real.looks if x.get("census")),
                "wall_s": wall, "same_as_table": same})
            say(f"driven {design} {budget}: {label}: {real.verdict.value}, {real.episodes} episodes in {wall:.0f} s "
                f"(the table's gate: {looked.verdict.value}, {looked.episodes}; same: {same})")
    if tail and args.better:
        fam = tail[0]
        both = _truth(doc, [fam])
        out["better"] = {"family": fam, "policy": args.better, "champion_success": 1 - sum(
            doc["policies"]["champion"]["success"][i] == "0" for i, (f, _) in enumerate(doc["tasks"]) if f == fam) / sum(
            f == fam for f, _ in doc["tasks"]), "gain": -both[args.better]["regression"]}
        names = {"candidate": {fam: args.better, "*": "champion"}, "baseline": "champion"}
        for design, budget in (("census", args.census_budgets[-1]), ("plain", args.plain_budgets[0])):
            suite = _suite(design, budget, args.looks, args.margin, args.reject, census_seeds=doc["seeds"], families=[*nominal, fam], targets=[fam],
                           tail_margin=args.tail_margin, tail_seeds=args.tail_seeds)
            run("better", design, budget, suite, names, f"champion+{args.better}@{fam}")
    if args.ancestor:
        with tempfile.TemporaryDirectory() as tmp:
            store = QueueStore(Path(tmp) / "queue.db")
            try:
                champ, old = doc["policies"]["champion"], doc["policies"][args.ancestor]
                outcomes = []
                for i, (f, seed) in enumerate(doc["tasks"]):
                    if f in nominal and old["success"][i] == "0":  # the ancestor failed it: a bank case
                        outcomes += [BankOutcome(family=f, seed=seed, version=args.ancestor, success=False,
                                                 source=BankSource.GATE, reason=old["failure_reason"][i]),
                                     BankOutcome(family=f, seed=seed, version="champion", source=BankSource.GATE,
                                                 success=champ["success"][i] == "1")]
                store.bank_record(outcomes)
                stats = store.bank_stats()
                out["bank"] = {"ancestor": args.ancestor, "cases": len(outcomes) // 2,
                               "fixed_by_champion": sum(o.success for o in outcomes if o.version == "champion"),
                               "stats": stats.model_dump(mode="json") if hasattr(stats, "model_dump") else str(stats)}
                for label in ("champion", args.forgets):
                    suite = _suite("census", args.census_budgets[0], args.looks, args.margin, args.reject,
                                   bank_cases=200, census_seeds=doc["seeds"])
                    run("forgets", "census+bank", args.census_budgets[0], suite,
                        {"candidate": label, "baseline": "champion"}, label, bank=store,
                        regression=truth[label]["regression"])
            finally:
                store.close()
    return out


def importance(args, say) -> dict:
    """Importance sampling of the nominal failure rate and of the paired regression, against the
    plain estimate on 5,000 episodes per policy (the table's gate seeds, the report seeds and the
    first collection seeds). The proposal: the cross-entropy fit of the declared parameters of the
    seeds where the champion failed in the table, mixed with the nominal (``--epsilon``); its
    draws take fresh collection seeds for the rest of the episode's randomness."""
    import numpy as np

    from corevla.episode.evaluate import evaluate
    from corevla.scenarios.params import draw
    from corevla.scenarios.proposal import Mixture, fit_cem
    from corevla.scenarios.suite import FamilyKind, ScenarioSuite
    from orchestrator.sampling import effective_sample_size, weighted_mean

    doc = _load_tables(args.work, args.table)
    label = f"p={args.probability:g}"
    if label not in doc["policies"]:
        raise SystemExit(f"{label} is not in the table (it has {', '.join(doc['policies'])})")
    suite = ScenarioSuite.default()
    fams = [f.name for f in suite.by_kind(FamilyKind.NOMINAL)]
    champ = champion_ref(args.work, say)
    cand = champ.made_faster(args.probability, doc["gap_m"])
    out = {"machine": _machine(), "candidate": label, "epsilon": args.epsilon, "draws": args.draws, "families": {}}
    fail = lambda rows: np.array([0.0 if r["success"] else 1.0 for r in rows])  # noqa: E731
    for f in fams:
        fam = suite.get(f)
        env = fam.env_type()
        params = fam.parameters()
        idx = [i for i, (g, _) in enumerate(doc["tasks"]) if g == f]
        gate_seeds = [doc["tasks"][i][1] for i in idx]
        # plain: the table's episodes and 3,000 more seeds' (report, then the first collection seeds)
        more = [(f, int(x)) for x in list(fam.seeds.report)[:args.plain_report]] + [(f, int(x)) for x in
                                                                       list(fam.seeds.collection)[:args.plain_more]]
        t0 = time.perf_counter()
        base_more, cand_more = evaluate(champ, more, processes=args.jobs), evaluate(cand, more, processes=args.jobs)
        plain_s = time.perf_counter() - t0
        base_fail = np.concatenate([[0.0 if doc["policies"]["champion"]["success"][i] == "1" else 1.0 for i in idx],
                                    fail(base_more)])
        cand_fail = np.concatenate([[0.0 if doc["policies"][label]["success"][i] == "1" else 1.0 for i in idx],
                                    fail(cand_more)])
        # the proposal: where the champion failed among the table's seeds
        failed = [draw(params, fam._rng(s)) for s, i in zip(gate_seeds, idx)
                  if doc["policies"]["champion"]["success"][i] == "0"]
        q = Mixture(tuple(params), fit_cem(params, failed), epsilon=args.epsilon)
        seeds = list(fam.seeds.collection)[args.plain_more:args.plain_more + args.draws]
        rng = np.random.default_rng(7)
        values = [q.draw(rng) for _ in seeds]
        weights = np.array([q.weight(v) for v in values])
        tasks = [(f, int(x), env.scenario_from(v)) for x, v in zip(seeds, values)]
        t0 = time.perf_counter()
        base_is, cand_is = evaluate(champ, tasks, processes=args.jobs), evaluate(cand, tasks, processes=args.jobs)
        is_s = time.perf_counter() - t0
        bf, cf = fail(base_is), fail(cand_is)

        def est(y, w=None):
            if w is None:
                y = np.asarray(y, float)
                se = float(y.std(ddof=1) / math.sqrt(len(y)))
                return {"estimate": float(y.mean()), "se": se, "n": len(y)}
            e, se, _, _ = weighted_mean(y, w)
            return {"estimate": e, "se": se, "n": len(y), "ess": effective_sample_size(w)}

        fam_doc = {
            "proposal": q.proposal.to_json(), "fitted_on": len(failed), "weights": {
                "min": float(weights.min()), "max": float(weights.max()), "mean": float(weights.mean()),
                "ess": effective_sample_size(weights)},
            "plain": {"failure": est(base_fail), "regression": est(cand_fail - base_fail), "seconds": plain_s},
            "importance": {"failure": est(bf, weights), "regression": est(cf - bf, weights), "seconds": is_s,
                           "draw_failure_rate": float(bf.mean())}}
        for k in ("failure", "regression"):
            a, b = fam_doc["importance"][k], fam_doc["plain"][k]
            a["z_vs_plain"] = (a["estimate"] - b["estimate"]) / math.sqrt(a["se"] ** 2 + b["se"] ** 2)
            # plain episodes that would give the importance estimate's standard error
            a["plain_equivalent"] = (b["se"] ** 2 * b["n"]) / a["se"] ** 2 if a["se"] > 0 else math.inf
        out["families"][f] = fam_doc
        say(f"{f}: plain failure {fam_doc['plain']['failure']['estimate']:.4f} ± {fam_doc['plain']['failure']['se']:.4f} "
            f"(n {len(base_fail)}), importance {fam_doc['importance']['failure']['estimate']:.4f} ± "
            f"{fam_doc['importance']['failure']['se']:.4f} (n {len(bf)}, ESS {fam_doc['weights']['ess']:.0f}, "
            f"draws failing {bf.mean():.3f}); regression plain {fam_doc['plain']['regression']['estimate']:+.4f}, "
            f"importance {fam_doc['importance']['regression']['estimate']:+.4f}")
    return out


def census_importance(args, say) -> dict:
    """Importance sampling inside the census (the gate's design, :func:`orchestrator.gate_census.fit_importance`)
    against uniform draws, on the table's population, where the truth is known: the champion's and
    the candidate's episodes on every census seed. Per family: the proposal fitted on the
    champion's census failures (forced on: ``min_gain`` 0), then ``--repeats`` gates' worth of
    ``--draws`` draws each way, by lookup; the mean of each design's estimate of Δ (candidate −
    champion success on the population) against the true Δ, the spread of the estimates (the
    variance ratio is what importance buys), and how often each design's final-look rejection test
    rejects at ``--reject`` (level 0.05, one family's metric alone)."""
    import numpy as np

    from corevla.scenarios.params import draw
    from corevla.scenarios.suite import FamilyKind, ScenarioSuite
    from orchestrator.bench import ImportanceSettings
    from orchestrator.gate import Cell
    from orchestrator.gate_census import Census, fit_importance, stratify, update_census_cell

    doc = _load_tables(args.work, args.table)
    label = args.candidate or f"p={args.probability:g}"
    suite = ScenarioSuite.default()
    fams = [f.name for f in suite.by_kind(FamilyKind.NOMINAL)]
    out = {"machine": _machine(), "candidate": label, "reference": args.reference, "epsilon": args.epsilon,
           "draws": args.draws, "repeats": args.repeats, "reject_margin": args.reject, "families": {}}
    settings = ImportanceSettings(epsilon=args.epsilon, min_gain=0.0, min_ess=0.01, min_failures=args.min_failures)
    default = ImportanceSettings()
    for f in fams:
        fam = suite.get(f)
        params = fam.parameters()
        idx = [i for i, (g, _) in enumerate(doc["tasks"]) if g == f]
        seeds = [int(doc["tasks"][i][1]) for i in idx]

        def census(who: str) -> Census:
            p = doc["policies"][who]
            return Census(f, seeds, [p["success"][i] == "1" for i in idx], [float(p["driving_score"][i]) for i in idx],
                          [p["flagged"][i] == "1" for i in idx])

        base, cand = census(args.reference), census(label)
        rows = {j: {"success": cand.success[j], "metrics": {"driving_score": cand.score[j]}} for j in range(len(seeds))}
        truth = float(np.mean(np.asarray(cand.success, float) - np.asarray(base.success, float)))
        values = [draw(params, fam._rng(s)) for s in seeds]
        plain = stratify(f, [base], 1.0, args.draws, 0)
        imp = fit_importance(f, params, values, [base], plain.sampled, settings)
        verdict = fit_importance(f, params, values, [base], plain.sampled, default)
        res = {}
        for design in ("uniform", "importance"):
            est, rejected = [], 0
            for k in range(args.repeats):
                st = stratify(f, [base], 1.0, args.draws, k + 1, (lambda s: imp) if design == "importance" else None)
                cell = Cell(f, "success", args.margin, reject_margin=args.reject, census=f)
                update_census_cell(cell, st, base, rows, args.draws, 0.05)
                est.append(cell.delta)
                rejected += cell.p_inferior <= 0.05
            e = np.asarray(est)
            sd = float(e.std(ddof=1))
            gap = float(e.mean()) - truth
            z = gap / (sd / math.sqrt(len(e))) if sd > 1e-12 else (0.0 if abs(gap) < 1e-12 else math.inf)
            res[design] = {"mean": float(e.mean()), "sd": sd, "mc_se": sd / math.sqrt(len(e)), "z_vs_truth": z,
                           "rejected": rejected / args.repeats}
        sd_u, sd_i = res["uniform"]["sd"], res["importance"]["sd"]
        res["variance_ratio"] = (sd_u / sd_i) ** 2 if sd_i > 1e-12 else (1.0 if sd_u <= 1e-12 else math.inf)
        out["families"][f] = {"truth": truth, "fitted_on": imp.fitted_on, "gain": imp.gain,
                              "ess_fraction": imp.ess_fraction, "default_uses_it": verdict.used,
                              "default_why": verdict.why, **res}
        say(f"{f}: Δ {truth:+.4f}; uniform {res['uniform']['mean']:+.4f} (sd {res['uniform']['sd']:.4f}, z "
            f"{res['uniform']['z_vs_truth']:+.2f}), importance {res['importance']['mean']:+.4f} (sd "
            f"{res['importance']['sd']:.4f}, z {res['importance']['z_vs_truth']:+.2f}); variance ratio "
            f"{res['variance_ratio']:.2f}; gain ×{imp.gain:.2f}, ESS {imp.ess_fraction:.0%}")
    return out


def render_census_importance(doc: dict) -> str:
    lines = ["# The gate's sensitivity: importance sampling inside the census", "",
             f"Measured with `{doc.get('command', 'python benchmarks/sensitivity.py census-importance')}` on "
             f"{doc['machine']}. The population: the table's 1,000 gate seeds of each nominal family, where the reference "
             f"(`{doc['reference']}`) and the candidate (`{doc['candidate']}`) were both driven, so the true Δ (candidate − champion "
             f"success) is known. Each design estimates it {doc['repeats']} times from the enumerated stratum and "
             f"{doc['draws']} draws of the sampled one (each time a fresh order): uniform draws, or draws from the "
             f"proposal fitted on the reference's census failures (ε = {doc['epsilon']:g}) with Hansen–Hurwitz weights. "
             f"Rejected: the share of those final looks whose rejection test (success, margin {doc['reject_margin']:g}, "
             "level 0.05, one cell alone) rejects.", "",
             "| family | true Δ | design | mean estimate (z against the truth) | sd of the estimate | rejected |",
             "|---|---|---|---|---|---|"]
    for f, d in doc["families"].items():
        for design in ("uniform", "importance"):
            x = d[design]
            lines.append(f"| {f} | {d['truth']:+.4f} | {design} | {x['mean']:+.4f} ({x['z_vs_truth']:+.2f}) | "
                         f"{x['sd']:.4f} | {x['rejected']:.0%} |")
    lines.append("")
    for f, d in doc["families"].items():
        lines.append(f"- {f}: fitted on {d['fitted_on']} failures; held-out gain ×{d['gain']:.2f}, effective sample "
                     f"size {d['ess_fraction']:.0%} of the draws; variance ratio (uniform / importance) "
                     f"{d['variance_ratio']:.2f}. The default settings {'use' if d['default_uses_it'] else 'do not use'} "
                     f"it: {d['default_why']}.")
    return "\n".join(lines) + "\n"


def _public_args(argv: list[str]) -> str:
    """The command's arguments without where this machine keeps its files (--work, --out)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in ("--work", "--out"):
            skip = True
            continue
        if a.startswith(("--work=", "--out=")):
            continue
        out.append(a)
    return " ".join(out)


def render_gates(doc: dict, command: str) -> str:
    """The gates stage's report: detection, promotion, episodes and seconds per design and budget."""
    t = doc["truth"]
    lines = ["# The gate's sensitivity: gates on calibrated regressions", "",
             f"Measured with `{command}` on {doc['machine']}. Each row is {doc['gates']} gates of the candidate against "
             f"the champion (`policy@v1`, the default pre-stage) on the nominal families, {doc['looks']} look(s), alpha 0.05 "
             f"per side, nominal margin {doc['margin']:g} (success and driving score) and success rejection margin "
             f"{doc['reject_margin']:g} (rejected: shown worse than that; driving score: at the margin), fresh seeds each gate. Every episode is the table's (`sensitivity.py table`: each "
             f"policy on the first 1000 gate seeds of each family, driven once); the census design judges that "
             f"population, the plain design samples it in pairs. Episodes: the gate's own (plain: both policies; "
             f"census: the candidate's, the champion's census of 2000 episodes being driven once per champion and "
             f"cached). Seconds: those episodes at the table's measured pace plus the gate's own computing.", "",
             "Regressions on the population (champion's success minus the candidate's, in points; per family):", ""]
    for label, x in t.items():
        fam = ", ".join(f"{f} {100 * v:+.1f}" for f, v in x["by_family"].items())
        lines.append(f"- `{label}`: {100 * x['regression']:+.2f} pooled ({fam})")
    lines += ["", "| kind | design | budget (per family) | candidate | rejected | promoted | inconclusive | episodes | seconds |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in doc["runs"]:
        lines.append(f"| {r['kind']} | {r['design']} | {r['budget']} | `{r['candidate']}` | {r['rejected']}/{doc['gates']} | "
                     f"{r['promoted']}/{doc['gates']} | {r['inconclusive']}/{doc['gates']} | {r['episodes_mean']:.0f} | "
                     f"{r['seconds_mean']:.0f} |")
    for d in doc.get("driven", []):
        lines += ["", f"Driven for real ({d['design']}, budget {d['budget']}, `{d['candidate']}`, the first gate): "
                      f"{d['verdict']}, {d['episodes']} episodes ({d['census_episodes']} of them the champion's census, "
                      f"cached for later gates) in {d['wall_s']:.0f} s; the same decisions, verdict and episode count "
                      f"as the table's gate: {'yes' if d['same_as_table'] else 'NO'}."]
    if doc.get("better"):
        b = doc["better"]
        lines += ["", f"Better: the candidate drives as the champion on the nominal families and as `{b['policy']}` on "
                      f"{b['family']} (champion {b['champion_success']:.1%} there, the candidate {b['gain']:+.1%}); "
                      f"{b['family']} is its target, margin {doc['tail_margin']:g}."]
    if doc.get("bank"):
        b = doc["bank"]
        lines += ["", f"Bank: {b['cases']} cases where `{b['ancestor']}` failed, {b['fixed_by_champion']} of them fixed by "
                      f"the champion; the bank cells test the candidate on them first (at most 200 per family)."]
        lines += [f"- `{r['candidate']}`: {r.get('reason', 'no bank rejection')}" for r in doc["runs"]
                  if r["kind"] == "forgets"]
    return "\n".join(lines) + "\n"


def render_importance(doc: dict) -> str:
    """The importance stage's report: each family's plain and importance-sampled estimates."""
    lines = ["# The gate's sensitivity: importance sampling of the nominal failure rate", "",
             f"Measured with `{doc.get('command', 'python benchmarks/sensitivity.py importance')}` on {doc['machine']}. "
             f"Plain: the champion (`policy@v1`) and the candidate (`{doc['candidate']}`) on the table's 1,000 gate seeds, "
             f"the 1,000 report seeds and the first collection seeds of each nominal family. Importance: "
             f"{doc['draws']} draws a family of the defensive mixture (the nominal's share ε = {doc['epsilon']:g}) of the "
             "cross-entropy fit of the declared parameters of the seeds where the champion failed in the table, each "
             "on a fresh collection seed, weighted by p/q. z: the two estimates' difference over its standard error. "
             "Plain-equivalent: the plain episodes that would give the importance estimate's standard error.", "",
             "| family | quantity | plain (n) | importance (n, ESS) | z | plain-equivalent episodes |",
             "|---|---|---|---|---|---|"]
    for f, d in doc["families"].items():
        for k, name in (("failure", "champion's failure rate"), ("regression", "candidate − champion failures")):
            a, b = d["importance"][k], d["plain"][k]
            lines.append(f"| {f} | {name} | {b['estimate']:.4f} ± {b['se']:.4f} ({b['n']}) | {a['estimate']:.4f} ± "
                         f"{a['se']:.4f} ({a['n']}, {a['ess']:.0f}) | {a['z_vs_plain']:+.2f} | {a['plain_equivalent']:.0f} |")
    lines.append("")
    for f, d in doc["families"].items():
        w = d["weights"]
        lines.append(f"- {f}: fitted on {d['fitted_on']} failures; weights {w['min']:.2f}–{w['max']:.2f} (mean "
                     f"{w['mean']:.3f}); the champion failed {d['importance']['draw_failure_rate']:.1%} of the proposal's "
                     f"draws against {d['plain']['failure']['estimate']:.1%} of plain ones.")
    return "\n".join(lines) + "\n"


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
    ap.add_argument("stage", choices=["calibrate", "table", "gates", "importance", "census-importance"])
    ap.add_argument("--repeats", type=int, default=2000, help="census-importance: estimates per design and family")
    ap.add_argument("--reference", default="champion", help="census-importance: the table's policy whose census it is")
    ap.add_argument("--candidate", default="", help="census-importance: the table's candidate (default p=--probability)")
    ap.add_argument("--min-failures", type=int, default=20, help="census-importance: fit on at least this many failures")
    ap.add_argument("--probability", type=float, default=0.33, help="importance: the candidate of the table to estimate")
    ap.add_argument("--epsilon", type=float, default=0.3, help="importance: the nominal's share of the defensive mixture")
    ap.add_argument("--draws", type=int, default=500, help="importance: draws of the proposal per family")
    ap.add_argument("--plain-report", type=int, default=1000, help="importance: report seeds per family driven beside the table's")
    ap.add_argument("--plain-more", type=int, default=500,
                    help="importance: collection seeds per family driven beside the table's and the report's")
    ap.add_argument("--families", type=lambda s: s.split(","), default=[], help="table: these families (default: the nominal ones)")
    ap.add_argument("--builtins", type=lambda s: [x for x in s.split(",") if x], default=[], help="table: built-in policies beside the champion")
    ap.add_argument("--table", default="table.json", help="the table's file in --work (gates, importance: several, comma-separated)")
    ap.add_argument("--gates", type=int, default=20, help="gates per design, budget and candidate")
    ap.add_argument("--margin", type=float, default=0.02, help="the gates' non-inferiority margin")
    ap.add_argument("--reject", type=float, default=0.0, help="the gates' rejection margin")
    ap.add_argument("--looks", type=int, default=3)
    ap.add_argument("--tail-margin", type=float, default=0.05, help="gates: the long-tail families' margin")
    ap.add_argument("--tail-seeds", type=int, default=200, help="gates: the long-tail family's paired seeds (census design)")
    ap.add_argument("--better", default="", help="gates: a built-in policy of the tables better than the champion on their long-tail family")
    ap.add_argument("--ancestor", default="", help="gates: the table's policy whose failures the bank holds (the champion fixed some)")
    ap.add_argument("--forgets", default="", help="gates: the table's policy that forgets the champion's fixes")
    ap.add_argument("--drive", default="", help="gates: also drive this candidate's first gate of each design for real (wall time; the table's verdict)")
    ap.add_argument("--builtins-skip", type=lambda s: s.split(","), default=["idm"], help="gates: table labels that are not candidates")
    ap.add_argument("--census-budgets", type=lambda s: [int(x) for x in s.split(",")], default=[100, 200, 400])
    ap.add_argument("--plain-budgets", type=lambda s: [int(x) for x in s.split(",")], default=[200, 500, 1000])
    ap.add_argument("--probabilities", type=lambda s: [float(x) for x in s.split(",") if x], default=[0.02, 0.05, 0.1, 0.2])
    ap.add_argument("--gap", type=float, default=60.0, help="a vehicle this close ahead [m] lets the coin force FASTER")
    ap.add_argument("--seeds", type=int, default=1000, help="report seeds per nominal family")
    ap.add_argument("--work", type=Path, default=Path("corevla-sensitivity"), help="cache folder of the pre-stage")
    ap.add_argument("--champion", default="v1", help="v1 (the default pre-stage) or a built-in policy (idm: a quick run)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--name", default="sensitivity-calibration", help="the results' file name (without .json / .md)")
    args = ap.parse_args()
    say = lambda m: print(m, flush=True)  # noqa: E731
    if args.stage in ("gates", "importance", "census-importance"):
        stage = {"gates": gates, "importance": importance, "census-importance": census_importance}[args.stage]
        doc = stage(args, say)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"{args.name}.json").write_text(json.dumps(doc, indent=1))
        doc["command"] = "python benchmarks/sensitivity.py " + _public_args(sys.argv[1:])
        (args.out / f"{args.name}.json").write_text(json.dumps(doc, indent=1))
        (args.out / f"{args.name}.md").write_text(
            render_gates(doc, doc["command"]) if args.stage == "gates" else
            render_importance(doc) if args.stage == "importance" else render_census_importance(doc))
        (args.out / f"{args.name}.json.partial").unlink(missing_ok=True)
        say(f"wrote {args.out / (args.name + '.json')}")
        return
    if args.stage == "table":
        args.work.mkdir(parents=True, exist_ok=True)
        doc = table(args, say)
        (args.work / args.table).write_text(json.dumps(doc))
        say(f"wrote {args.work / args.table}")
        return
    doc = calibrate(args, say)
    if args.champion != "v1":
        doc["note"] = f"a quick run with {args.champion} as the champion"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.json").write_text(json.dumps(doc, indent=1))
    (args.out / f"{args.name}.md").write_text(render(doc))
    say(render(doc))


if __name__ == "__main__":
    main()

"""Learner benchmark: the pre-stage, DPO throughput, and one honest before/after demonstration.

1. Pre-stage: ``run_pretrain`` with the config's defaults (idm demonstrations on the nominal
   families' collection seeds, behaviour cloning, DAgger rounds), its wall time and its success
   per family on ``--eval-seeds`` gate seeds (targets: nominal >= 90%, long tail fails >= 30%).
2. Throughput: a DPO round at batch 256 on 2,000 per-state pairs (plus 40 trajectory pairs of
   40 steps, anchor and retention batches) built from real recorded states; pairs/s and the
   round's wall time with the default epochs (target <= 60 s on 2 cores).
3. Demonstration: the pre-stage champion drives ``--family``'s collection seeds; its failures
   are answered by the lookahead oracle (up to ``--takeovers``); one round of each method
   (dpo, bc, dpo-no-anchor) on those takeovers; success on the family's first ``--gate``
   gate seeds and on ``--nominal-gate`` gate seeds of each nominal family, before and after.

Writes ``benchmarks/results/learner.{json,md}``.

    python benchmarks/learner.py [--workdir DIR] [--family cut-in] [--takeovers 20] [--gate 50] [--nominal-gate 25]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from corevla.config import load_config  # noqa: E402
from corevla.episode.evaluate import PolicyRef, evaluate, run_pool, success_table, worker_state  # noqa: E402
from corevla.registry_api import load_policy  # noqa: E402
from corevla.scenarios import ScenarioSuite  # noqa: E402
from corevla.scenarios.suite import FamilyKind  # noqa: E402
from learner.data import load_dataset  # noqa: E402
from learner.pairs import PairSet  # noqa: E402
from learner.pretrain import demos_dir, run_pretrain  # noqa: E402
from learner.rounds import round_params, run_round  # noqa: E402
from learner.train import RoundParams, clone, dpo_round  # noqa: E402
from orchestrator.wiring import open_registry_store  # noqa: E402

RESULTS = Path(__file__).parent / "results"


def _takeover(task: tuple[str, int]) -> dict:
    """One collection episode of the worker's policy; when it fails, the oracle's takeover."""
    from corevla.episode.rollout import run_episode
    from corevla.takeover import Claim, TakeoverOutcome
    from takeover.oracle import oracle_answer

    family, seed = task
    w = worker_state()
    res = run_episode(w["suite"].get(family), seed, w["policy"], w["detectors"])
    if res.failure_report is None or res.success:
        return {"seed": seed, "failed": False}
    claim = Claim(item_id=res.failure_report.episode_id, lease_id="bench", lease_expires=time.time() + 3600,
                  attempts=1, report=res.failure_report, takeover_before_s=3.0)
    rec = oracle_answer(claim, w["suite"], w["detectors"], worker_id="oracle-bench")
    return {"seed": seed, "failed": True, "reason": res.failure_reason.value if res.failure_reason else None,
            "recovered": rec.outcome == TakeoverOutcome.RECOVERED, "report": res.failure_report.model_dump_json(),
            "record": rec.model_dump_json(by_alias=True)}


def throughput(cfg, reference, demos: TensorDict) -> dict:
    """A DPO round on 2,000 pairs of real states (the chosen action: any other than the reference's)."""
    n, q, t = 2000, 40, 40
    g = torch.Generator().manual_seed(0)
    idx = torch.randint(0, demos.batch_size[0], (n,), generator=g)
    obs = demos["observation"][idx]
    with torch.no_grad():
        ref_act = reference(obs).argmax(-1)
    chosen = (ref_act + torch.randint(1, 5, (n,), generator=g)) % 5
    state = TensorDict({"observation": obs, "chosen": chosen, "rejected": ref_act, "weight": torch.ones(n),
                        "takeover": torch.arange(n) % 50, "step": torch.zeros(n, dtype=torch.long)}, batch_size=[n])
    anchor = TensorDict({"observation": obs, "action": chosen, "weight": torch.ones(n),
                         "takeover": torch.arange(n) % 50}, batch_size=[n])
    tidx = torch.randint(0, demos.batch_size[0], (2, q, t), generator=g)
    traj = TensorDict({"chosen_observation": demos["observation"][tidx[0]],
                       "rejected_observation": demos["observation"][tidx[1]],
                       "chosen_action": torch.randint(0, 5, (q, t), generator=g),
                       "rejected_action": torch.randint(0, 5, (q, t), generator=g),
                       "chosen_weight": torch.ones(q, t), "rejected_weight": torch.ones(q, t),
                       "takeover": torch.zeros(q, t, dtype=torch.long)}, batch_size=[q, t])
    # the pairs stand for 50 takeovers (their "takeover" index), as a round's manifest lists them
    manifest = {"takeovers": [{"id": f"synthetic-{i}"} for i in range(50)]}
    pairs = PairSet(state=state, trajectory=traj, anchor=anchor, manifest=manifest)
    hp = round_params(cfg, "dpo")
    policy = clone(reference)
    t0 = time.perf_counter()
    hist = dpo_round(policy, reference, pairs, demos[:4096], hp)
    wall = time.perf_counter() - t0
    steps = sum(row["steps"] for row in hist)
    # pure per-state DPO (no trajectory, anchor or KL batches) at batch 256, one pass an epoch
    pure = clone(reference)
    t1 = time.perf_counter()
    dpo_round(pure, reference, PairSet(state=state, trajectory=None, anchor=anchor, manifest=manifest), None,
              RoundParams(epochs=5, anchor=0.0, kl=0.0, batch_size=256, steps_per_takeover=0))
    pure_wall = time.perf_counter() - t1
    return {"pairs": n, "trajectory_pairs": q, "trajectory_len": t, "batch_size": hp.batch_size, "epochs": hp.epochs,
            "round_wall_s": wall, "steps": steps, "pairs_per_s": n * hp.epochs / wall,
            "pure_dpo_pairs_per_s": n * 5 / pure_wall, "threads": torch.get_num_threads()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", default=None, help="keep everything here (default: a temporary folder)")
    ap.add_argument("--family", default="cut-in")
    ap.add_argument("--takeovers", type=int, default=20)
    ap.add_argument("--collection-seeds", type=int, default=80, help="collection seeds tried for failures")
    ap.add_argument("--gate", type=int, default=50)
    ap.add_argument("--nominal-gate", type=int, default=25)
    ap.add_argument("--eval-seeds", type=int, default=20, help="gate seeds per family for the pre-stage table")
    ap.add_argument("--set", action="append", default=[], help="config override KEY=VALUE (repeatable)")
    ap.add_argument("--out", default=str(RESULTS / "learner"))
    args = ap.parse_args()
    wd = Path(args.workdir or tempfile.mkdtemp(prefix="corevla-learner-bench-"))
    cfg = load_config(None, [f"run.workdir={wd}", f"learner.eval_seeds={args.eval_seeds}", *args.set])
    store = open_registry_store(cfg)
    say = lambda m: print(m, flush=True)  # noqa: E731
    doc: dict = {"config": cfg.learner.model_dump(mode="json")}

    say("== pre-stage")
    pre = run_pretrain(cfg, store, say=say).to_json()
    doc["pretrain"] = {k: pre[k] for k in ("version", "metrics", "success", "dagger", "states", "timings")}
    say(json.dumps({k: v for k, v in pre["metrics"].items()}, indent=1))

    say("== throughput")
    reference, v1 = load_policy(store, pre["version"])
    demos, _ = load_dataset(demos_dir(cfg))
    doc["throughput"] = throughput(cfg, reference, demos)
    say(json.dumps(doc["throughput"], indent=1))

    say(f"== demonstration on {args.family}")
    suite = ScenarioSuite.default()
    fam = suite.get(args.family)
    ref = PolicyRef.of_network(reference, v1.label)
    t0 = time.perf_counter()
    tasks = [(fam.name, int(s)) for s in list(fam.seeds.collection)[:args.collection_seeds]]
    runs = run_pool(_takeover, tasks, policy=ref, processes=cfg.learner.processes,
                    detectors=cfg.detectors.model_dump(mode="json"))
    from corevla.schemas import FailureReport
    from corevla.takeover import AnsweredTakeover, TakeoverRecord

    failed = [r for r in runs if r["failed"]]
    records = [AnsweredTakeover(report=FailureReport.model_validate_json(r["report"]),
                                record=TakeoverRecord.model_validate_json(r["record"]))
               for r in failed if r["recovered"]][:args.takeovers]
    collect_s = time.perf_counter() - t0
    say(f"{len(failed)} failures in {len(runs)} collection episodes, {sum(r['recovered'] for r in failed)} recovered "
        f"by the oracle; using {len(records)} ({collect_s:.0f} s)")
    nominal = suite.by_kind(FamilyKind.NOMINAL)
    gate = [(fam.name, int(s)) for s in list(fam.seeds.gate)[:args.gate]]
    gate += [(f.name, int(s)) for f in nominal for s in list(f.seeds.gate)[:args.nominal_gate]]

    def measure(policy_ref) -> dict:
        table = success_table(evaluate(policy_ref, gate, processes=cfg.learner.processes,
                                       detectors=cfg.detectors.model_dump(mode="json")))
        nom = [table[f.name] for f in nominal]
        return {"family": table[fam.name], "nominal": {"successes": sum(r["successes"] for r in nom),
                                                       "episodes": sum(r["episodes"] for r in nom)}}

    demo = {"family": fam.name, "collection_episodes": len(runs), "failures": len(failed),
            "takeovers": len(records), "collect_s": collect_s, "policies": {}}
    demo["policies"][v1.label] = {"method": "pre-stage", **measure(ref)}
    say(f"{v1.label}: {demo['policies'][v1.label]}")
    for method in ("dpo", "bc", "dpo-no-anchor"):
        res = run_round(cfg, store, records, base=v1.label, method=method, say=say)
        net, rec = load_policy(store, res.version)
        row = {"method": method, "round_s": res.wall_s, "metrics": {k: res.metrics.get(k) for k in (
            "data/state_pairs", "data/trajectory_pairs", "pairs/chosen_greedy", "retention/agreement", "retention/kl")}}
        row.update(measure(PolicyRef.of_network(net, rec.label)))
        demo["policies"][rec.label] = row
        say(f"{rec.label} ({method}): {row}")
    doc["demonstration"] = demo
    store.close()

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1, default=str))
    out.with_suffix(".md").write_text(render(doc, args))
    print(render(doc, args))


def render(doc: dict, args) -> str:
    pre, tp, demo = doc["pretrain"], doc["throughput"], doc["demonstration"]
    tm = pre["timings"]
    lines = [f"Pre-stage (`run_pretrain`, defaults): {pre['states']} labelled states, {tm['total_s']:.0f} s in all "
             f"(demonstrations {tm['collect_s']:.0f} s, fitting with DAgger {tm['fit_s']:.0f} s, evaluation "
             f"{tm['eval_s']:.0f} s); held-out loss {pre['metrics'].get('holdout_loss_before', float('nan')):.3f} → "
             f"{pre['metrics'].get('holdout_loss', float('nan')):.3f}, accuracy "
             f"{pre['metrics'].get('holdout_accuracy', float('nan')):.1%}.", "",
             f"| family | pre-stage success ({args.eval_seeds} gate seeds) |", "|---|---|"]
    for fam, row in pre["success"].items():
        lines.append(f"| {fam} | {row['successes']}/{row['episodes']} |")
    lines += ["", f"Nominal {pre['metrics'].get('nominal_success', 0):.0%}, long tail "
                  f"{pre['metrics'].get('longtail_success', 0):.0%} success "
                  f"(fails {1 - pre['metrics'].get('longtail_success', 0):.0%}).", "",
              f"DPO round on {tp['pairs']} pairs + {tp['trajectory_pairs']} trajectory pairs ({tp['trajectory_len']} "
              f"steps), batch {tp['batch_size']}, {tp['epochs']} epochs, anchor and KL batches: "
              f"**{tp['round_wall_s']:.1f} s** ({tp['pairs_per_s']:.0f} pairs/s); per-state DPO alone "
              f"{tp['pure_dpo_pairs_per_s']:.0f} pairs/s ({tp['threads']} torch threads).", "",
              f"Demonstration on `{demo['family']}`: {demo['failures']} failures in {demo['collection_episodes']} "
              f"collection episodes of the pre-stage policy, {demo['takeovers']} oracle takeovers used; one round each:",
              "", f"| policy | method | {demo['family']} ({args.gate} gate seeds) | nominal ({args.nominal_gate} x 2) "
                  "| state pairs | retention agreement |", "|---|---|---|---|---|---|"]
    for label, row in demo["policies"].items():
        m = row.get("metrics", {})
        lines.append(f"| {label} | {row['method']} | {row['family']['successes']}/{row['family']['episodes']} | "
                     f"{row['nominal']['successes']}/{row['nominal']['episodes']} | {m.get('data/state_pairs', '-')} | "
                     + (f"{m['retention/agreement']:.0%}" if m.get("retention/agreement") is not None else "-") + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()

"""How far can the policy network go on the long tail, given abundant expert data?

The efficacy targets ask the refined student to pass its teacher on the collected long-tail
families (80%). This measures the ceiling that refinement works under: the same policy network
(the pre-stage's architecture, observation and action space), trained by behaviour cloning and
DAgger with the *lookahead oracle* (the takeover workers' driver) as the demonstrator on the
collected families' collection seeds, beside the pre-stage's ``idm`` demonstrations on the
nominal ones. It is the most data the loop could ever hand the learner on those families:
whole episodes, every state labelled, against the loop's 20 takeovers a round. Each stage is
driven on the report seeds of every family (the efficacy benchmark's episodes), so the rows read
beside ``benchmarks/results/efficacy.md``.

Usage:
    python benchmarks/ceiling.py [--episodes 150] [--dagger-rounds 2] [--dagger-episodes 150]
        [--report-seeds 10] [--embed-dim 64] [--hidden 128] [--heads 4] [--epochs N]
        [--set scenarios.observation.frames=10 ...] [--jobs 2] [--out benchmarks/results/ceiling]

``--embed-dim``, ``--hidden`` and ``--heads`` size the network (the pre-stage's by default) and
``--epochs`` the behaviour-cloning passes of each fit (the learner's pre-stage epochs by default),
so the same measurement asks whether a larger network, or longer training, lifts the ceiling.
``--set KEY.PATH=VALUE`` overrides the config as ``corevla --set`` does: with
``scenarios.observation.*`` it asks whether a longer history (``frames``) or seeing through
occlusion (``occlusion=false``) does.
Each stage also records the clone's last-epoch accuracy on its own training states: a clone
that cannot fit the oracle's actions reads low there.

Writes ``ceiling.json`` and ``ceiling.md``. Deterministic for its arguments (seeded fits, seeded
episodes).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

# efficacy's helpers, then the project ahead of them (benchmarks/learner.py must not shadow the
# learner package, here nor in the worker processes that inherit this path)
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from efficacy import COLLECTED, GROUPS, HELD_OUT, _machine, ci, group_stats, pct  # noqa: E402

RESULTS = Path(__file__).parent / "results"


def evaluate_stage(cfg, net, label: str, seeds: int) -> dict:
    """``net`` on the first ``seeds`` report seeds of every family: rows as the efficacy benchmark keeps them."""
    from corevla.episode.evaluate import PolicyRef
    from orchestrator.bench import ResolvedPolicy, Suite, run_bench

    res = run_bench(cfg, ResolvedPolicy(PolicyRef.of_network(net, label), label),
                    Suite(name=f"report-{label}", seed_set="report", seeds=seeds))
    return {"label": label, "wall_s": res.wall_s,
            "rows": [{k: r[k] for k in ("family", "seed", "success", "failure_reason", "metrics") if k in r}
                     for r in res.rows]}


def run(args) -> dict:
    import torch

    from corevla.config import load_config
    from corevla.episode.evaluate import PolicyRef
    from corevla.policy.network import build_policy
    from learner.demos import collect, nominal_tasks
    from learner.pretrain import plan_pretrain
    from learner.train import fit_bc

    t_start = time.perf_counter()

    def say(msg: str) -> None:
        print(f"[{(time.perf_counter() - t_start) / 60:5.1f} min] {msg}", flush=True)

    cfg = load_config(None, [*args.set, f"learner.processes={args.jobs}"])
    lc = cfg.learner
    plan = plan_pretrain(cfg)
    suite = plan.suite
    longtail = [suite.get(n) for n in COLLECTED]
    stages, data = [], []
    say(f"idm demonstrations: {plan.episodes} episodes on {', '.join(f.name for f in plan.nominal)}")
    names = suite.names()

    def marked(td, summaries, oracle: bool):
        """``td`` with who labelled each state and the state's family (for :func:`label_fit`)."""
        fam = torch.tensor([names.index(s["family"]) for s in summaries], dtype=torch.long)
        td["oracle"] = torch.full((int(td.batch_size[0]),), oracle)
        td["family"] = fam[td["episode"]] if len(fam) else torch.zeros(0, dtype=torch.long)
        return td

    td, summ = collect(plan.tasks, processes=args.jobs, record_idm=True)
    data.append(marked(td, summ, False))
    say(f"oracle demonstrations: {args.episodes} episodes on {', '.join(COLLECTED)}")
    td, summ = collect(nominal_tasks(longtail, args.episodes), processes=args.jobs, expert="oracle", record_idm=True)
    data.append(marked(td, summ, True))
    oracle_success = sum(s["success"] for s in summ) / len(summ)
    states = {"idm (nominal)": int(data[0].batch_size[0]), "oracle (collected)": int(td.batch_size[0])}
    spec = type(plan.spec)(**{**plan.spec.model_dump(), **network_sizes(args)})
    epochs = args.epochs or lc.pretrain_epochs
    net = build_policy(spec, seed=lc.seed)
    params = sum(p.numel() for p in net.parameters())
    train = torch.cat(data)
    say(f"behaviour cloning on {int(train.batch_size[0])} states: embed {spec.embed_dim}, hidden {spec.hidden}, "
        f"heads {spec.heads} ({params:,} parameters), {epochs} epochs a fit")
    hist = fit_bc(net, train, epochs=epochs, lr=lc.pretrain_lr, batch_size=lc.batch_size, seed=lc.seed)
    net = net.cpu().eval()
    ev = evaluate_stage(cfg, net, "ceiling-bc", args.report_seeds)
    stages.append({"stage": "behaviour cloning", "states": int(train.batch_size[0]), "eval": ev,
                   "train_accuracy": hist[-1]["accuracy"], "label_fit": label_fit(net, train, names)})
    say(f"behaviour cloning: collected {pct(group_stats([ev])['collected']['success'])}")
    lt_offset = math.ceil(args.episodes / len(longtail))
    nom_offset = math.ceil(plan.episodes / len(plan.nominal))
    for r in range(1, args.dagger_rounds + 1):
        beta = 0.5 ** r
        driver = PolicyRef.of_network(net, f"ceiling-dagger-{r}")
        say(f"DAgger round {r}: the clone drives {args.dagger_episodes} episodes on the collected families "
            f"(the oracle labels) and {lc.dagger_episodes} nominal (idm labels); expert executed at rate {beta:.2f}")
        td_lt, s_lt = collect(nominal_tasks(longtail, args.dagger_episodes, offset=lt_offset), driver=driver,
                              beta=beta, coin_seed=lc.seed + r, processes=args.jobs, expert="oracle",
                              record_idm=True)
        td_nom, s_nom = collect(nominal_tasks(plan.nominal, lc.dagger_episodes, offset=nom_offset), driver=driver,
                                beta=beta, coin_seed=lc.seed + r, processes=args.jobs, record_idm=True)
        marked(td_lt, s_lt, True)
        marked(td_nom, s_nom, False)
        lt_offset += math.ceil(args.dagger_episodes / len(longtail))
        nom_offset += math.ceil(lc.dagger_episodes / len(plan.nominal))
        for t in (td_lt, td_nom):
            t["episode"] = t["episode"] + 10_000 * r
        train = torch.cat([train, td_lt, td_nom])
        hist = fit_bc(net, train, epochs=epochs, lr=lc.pretrain_lr, batch_size=lc.batch_size, seed=lc.seed + r)
        net = net.cpu().eval()
        ev = evaluate_stage(cfg, net, f"ceiling-dagger-{r}", args.report_seeds)
        stages.append({"stage": f"DAgger round {r}", "states": int(train.batch_size[0]), "eval": ev,
                       "train_accuracy": hist[-1]["accuracy"], "label_fit": label_fit(net, train, names),
                       "clone_success_collecting": sum(s["success"] for s in s_lt) / len(s_lt)})
        say(f"DAgger round {r}: collected {pct(group_stats([ev])['collected']['success'])}")
    baseline_fit = None
    if (spec, epochs) != (plan.spec, lc.pretrain_epochs):
        # the pre-stage's network and epochs fitted on the last stage's states: does it fit them as well?
        say(f"the pre-stage's network ({plan.spec.embed_dim}/{plan.spec.hidden}/{plan.spec.heads}, "
            f"{lc.pretrain_epochs} epochs) on the same {int(train.batch_size[0])} states")
        small = build_policy(plan.spec, seed=lc.seed)
        hist = fit_bc(small, train, epochs=lc.pretrain_epochs, lr=lc.pretrain_lr, batch_size=lc.batch_size,
                      seed=lc.seed + args.dagger_rounds)
        baseline_fit = {"embed_dim": plan.spec.embed_dim, "hidden": plan.spec.hidden, "heads": plan.spec.heads,
                        "epochs": lc.pretrain_epochs, "parameters": sum(p.numel() for p in small.parameters()),
                        "states": int(train.batch_size[0]), "train_accuracy": hist[-1]["accuracy"]}
    for s in stages:
        s["stats"] = group_stats([s["eval"]])
        s["families"] = {f: sum(bool(r["success"]) for r in s["eval"]["rows"] if r["family"] == f)
                         for f in suite.names()}
    return {"command": command(args), "machine": _machine(), "groups": GROUPS, "sets": list(args.set),
            "observation": dict(plan.spec.observation),
            "args": {"episodes": args.episodes, "dagger_rounds": args.dagger_rounds,
                     "dagger_episodes": args.dagger_episodes, "report_seeds": args.report_seeds,
                     "embed_dim": spec.embed_dim, "hidden": spec.hidden, "heads": spec.heads,
                     "epochs": epochs, "parameters": params},
            "demonstration_states": states, "oracle_success_demonstrating": oracle_success,
            "stages": stages, "baseline_fit": baseline_fit, "wall_s": time.perf_counter() - t_start}


def label_fit(net, train, names: list[str]) -> dict:
    """Where the clone misses the labels it was fitted on. The oracle drives as ``idm`` does and
    intervenes only when its lookahead foresees a failure, so its states split into those where it
    acts as ``idm`` would and those where it intervenes; a clone that cannot tell the second kind
    from what it observes misses them, often by doing what ``idm`` would (the last share)."""
    import torch

    with torch.no_grad():
        pred = torch.cat([net(train["observation"][i:i + 4096]).argmax(-1)
                          for i in range(0, int(train.batch_size[0]), 4096)])
    act, idm, oracle = train["action"], train["idm_action"], train["oracle"]
    follow, intervene = oracle & (act == idm), oracle & (act != idm)

    def acc(mask) -> float | None:
        return float((pred[mask] == act[mask]).float().mean()) if int(mask.sum()) else None

    per_family = {}
    for i, name in enumerate(names):
        here = train["family"] == i
        if int(here.sum()):
            per_family[name] = {"states": int(here.sum()), "accuracy": acc(here),
                                "intervening_states": int((here & intervene).sum()),
                                "accuracy_follows_idm": acc(here & follow) if oracle[here].any() else None}
    return {"per_family": per_family,
            "oracle_states": int(oracle.sum()), "intervening_states": int(intervene.sum()),
            "accuracy_idm_labelled": acc(~oracle), "accuracy_oracle_follows_idm": acc(follow),
            "accuracy_oracle_intervenes": acc(intervene),
            "intervening_predicted_as_idm": (float((pred[intervene] == idm[intervene]).float().mean())
                                             if int(intervene.sum()) else None)}


def network_sizes(args) -> dict:
    """The network sizes given on the command line (the rest stay the pre-stage's)."""
    return {k: getattr(args, k) for k in ("embed_dim", "hidden", "heads") if getattr(args, k) is not None}


def command(args) -> str:
    defaults = {"episodes": 150, "dagger_rounds": 2, "dagger_episodes": 150, "report_seeds": 10,
                "embed_dim": None, "hidden": None, "heads": None, "epochs": None}
    return ("python benchmarks/ceiling.py" + "".join(f" --{k.replace('_', '-')} {getattr(args, k)}"
                                                     for k, v in defaults.items() if getattr(args, k, v) != v)
            + "".join(f" --set {item}" for item in getattr(args, "set", ())))


def write_report(doc: dict, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    Path(str(out) + ".json").write_text(json.dumps(doc, indent=1, default=float))
    a = doc["args"]
    lines = ["# The network's ceiling on the long tail: cloning the oracle", "",
             f"Command: `{doc['command']}` on {doc['machine']}; {doc['wall_s'] / 60:.0f} minutes.", "",
             f"The pre-stage's network, trained from scratch by behaviour cloning on {a['episodes']} episodes the "
             f"lookahead oracle drove on the collected families ({', '.join(COLLECTED)}; collection seeds; the "
             f"oracle succeeded on {pct(doc['oracle_success_demonstrating'])} of them) and the pre-stage's idm "
             f"demonstrations on the nominal ones, then {a['dagger_rounds']} DAgger rounds of "
             f"{a['dagger_episodes']} collected-family episodes each (the clone drives, the oracle labels; with the pre-stage's nominal DAgger episodes, idm labelling). "
             f"Held out, never demonstrated: {', '.join(HELD_OUT)}. Each stage on {a['report_seeds']} report seeds "
             "a family, [95% Wilson interval].", ""]
    if doc.get("sets"):
        obs = doc["observation"]
        lines += [f"Observation: {obs['frames']} frames of {obs['vehicles']} slots within {obs['range']:g} m, "
                  + ("in line of sight only" if obs["occlusion"] else "occlusion off (every object within range)")
                  + f" (`{'`, `'.join(doc['sets'])}`).", ""]
    fitted = "train_accuracy" in doc["stages"][0]  # reports from before the network options lack it
    if "parameters" in a:
        lines += [f"Network: embed {a['embed_dim']}, hidden {a['hidden']}, heads {a['heads']} "
                  f"({a['parameters']:,} parameters); {a['epochs']} epochs a fit. Train accuracy: the clone's "
                  "last-epoch agreement with the labels it was fitted on.", ""]
    lines += ["| stage | states | collected SR | held-out SR | nominal SR | collected DS |" + (" train accuracy |" if fitted else ""),
              "|---|---|---|---|---|---|" + ("---|" if fitted else "")]
    for s in doc["stages"]:
        st = s["stats"]
        cell = lambda g: f"{st[g]['successes']}/{st[g]['episodes']} {pct(st[g]['success'])}{ci(st[g]['success_episodes_ci'])}"  # noqa: E731
        lines.append(f"| {s['stage']} | {s['states']:,} | {cell('collected')} | {cell('held-out')} | "
                     f"{cell('nominal')} | {st['collected']['driving_score']:.3f} |"
                     + (f" {100 * s['train_accuracy']:.1f}% |" if fitted else ""))
    if "label_fit" in doc["stages"][0]:
        lines += ["", "Where the clone misses its own training labels. The oracle drives as idm does and intervenes "
                  "only when its lookahead foresees a failure; its states split into those where it acts as idm "
                  "would (follows) and those where it does not (intervenes):", "",
                  "| stage | oracle states | intervening | accuracy, idm-labelled (nominal) | accuracy, oracle follows idm "
                  "| accuracy, oracle intervenes | interventions predicted as idm's action |", "|---|---|---|---|---|---|---|"]
        p = lambda v: "-" if v is None else f"{100 * v:.1f}%"  # noqa: E731
        for s in doc["stages"]:
            f = s["label_fit"]
            lines.append(f"| {s['stage']} | {f['oracle_states']:,} | {f['intervening_states']:,} "
                         f"({p(f['intervening_states'] / max(f['oracle_states'], 1))}) | {p(f['accuracy_idm_labelled'])} | "
                         f"{p(f['accuracy_oracle_follows_idm'])} | {p(f['accuracy_oracle_intervenes'])} | "
                         f"{p(f['intervening_predicted_as_idm'])} |")
        last = doc["stages"][-1]["label_fit"].get("per_family")
        if last:
            lines += ["", f"Per family, {doc['stages'][-1]['stage']}: the clone's accuracy on its training states "
                      "(all of them; where the oracle follows idm), and the oracle's interventions:", "",
                      "| family | states | accuracy | accuracy, oracle follows idm | intervening |", "|---|---|---|---|---|"]
            for name, f in last.items():
                lines.append(f"| {name} | {f['states']:,} | {p(f['accuracy'])} | {p(f['accuracy_follows_idm'])} | "
                             f"{f['intervening_states']:,} |")
    b = doc.get("baseline_fit")
    if b:
        lines += ["", f"The pre-stage's network (embed {b['embed_dim']}, hidden {b['hidden']}, heads {b['heads']}; "
                  f"{b['parameters']:,} parameters; {b['epochs']} epochs) fitted on the last stage's {b['states']:,} "
                  f"states reaches a train accuracy of {100 * b['train_accuracy']:.1f}%."]
    fams = list(doc["stages"][0]["families"])
    lines += ["", "Per family (successes of " + str(a["report_seeds"]) + "):", "",
              "| stage | " + " | ".join(fams) + " |", "|---|" + "---|" * len(fams)]
    for s in doc["stages"]:
        lines.append(f"| {s['stage']} | " + " | ".join(str(s["families"][f]) for f in fams) + " |")
    Path(str(out) + ".md").write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=150, help="oracle episodes on the collected families")
    ap.add_argument("--dagger-rounds", type=int, default=2)
    ap.add_argument("--dagger-episodes", type=int, default=150, help="collected-family episodes per DAgger round")
    ap.add_argument("--report-seeds", type=int, default=10, help="report seeds per family")
    ap.add_argument("--embed-dim", type=int, default=None, help="network embedding size (the pre-stage's by default)")
    ap.add_argument("--hidden", type=int, default=None, help="network MLP width (the pre-stage's by default)")
    ap.add_argument("--heads", type=int, default=None, help="attention heads (the pre-stage's by default)")
    ap.add_argument("--epochs", type=int, default=None, help="epochs a fit (the pre-stage's by default)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY.PATH=VALUE",
                    help="a config override, as corevla --set (repeatable), e.g. scenarios.observation.frames=10")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    ap.add_argument("--out", default=str(RESULTS / "ceiling"))
    args = ap.parse_args()
    for k in ("episodes", "dagger_episodes", "report_seeds", "jobs", "embed_dim", "hidden", "heads", "epochs"):
        if getattr(args, k) is not None and getattr(args, k) < 1:
            ap.error(f"--{k.replace('_', '-')} {getattr(args, k)}: expected at least 1")
    import pydantic

    from corevla.config import ConfigError, load_config
    from corevla.policy.network import PolicySpec

    try:
        load_config(None, args.set)
    except ConfigError as exc:
        ap.error(str(exc))
    sizes = network_sizes(args)
    try:
        PolicySpec(**sizes)
    except pydantic.ValidationError as exc:
        ap.error(f"network sizes {sizes}: {'; '.join(e['msg'] for e in exc.errors())}")
    doc = run(args)
    write_report(doc, Path(args.out))
    print(f"wrote {args.out}.md and {args.out}.json")


if __name__ == "__main__":
    main()

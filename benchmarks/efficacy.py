"""Closed-loop efficacy of Collect-and-Refine, measured the way the paper does and further.

Every method starts from the same pre-stage checkpoint (the default ``corevla pretrain``, v1,
deterministic; ``--set`` overrides its config and every loop's, e.g. ``learner.pretrain_epochs=40``) and runs ``--rounds`` rounds of the real loop (:func:`orchestrator.launch.run_loop_serial`:
the controller, the actors on ``registry:@champion``, the oracle worker, the learner and the
sequential gate, each loop in a process of its own, its rounds fitted on one thread: ``learner.threads=1``,
as every committed run was) with ``--takeovers`` takeovers a round,
collecting on the *collected* long-tail families only, for each training seed. The *held-out*
long-tail families are never collected, gated or tuned on. Then every round's candidate (and so
the champion after every round) is driven on the report seeds of every family (never used for
collection or gating) by the benchmark of :mod:`orchestrator.bench`, beside two reference rows:
``idm`` (the demonstrator) and the lookahead oracle.

Two more studies on the same pre-stage:

- **budget sweep**: one round from v1 of the default method and of ``bc`` on the first N of a
  pool of takeovers (dealt round-robin across the collected families), N in ``--budgets``;
  nominal success at each budget shows whether the default collapses it. At each budget the
  default also runs at ``bc``'s optimiser steps (``dpo-equal-steps``: ``learner.epochs`` raised
  so that its steps match ``bc``'s), for the comparison at equal takeovers *and* equal compute.
- **open loop** (the analogue of the paper's QA table): on the pool's takeover states (never
  trained on by the loops' checkpoints), the agreement of each checkpoint's greedy action with
  the takeover's action and the mean log-likelihood of the takeover actions, per family.

Everything is cached under ``--work`` (a rerun picks up where it stopped); results go to
``--out`` (``efficacy.json``, ``efficacy.md``, ``efficacy-success.png``, ``efficacy-score.png``,
``efficacy-takeover-rate.png``).

Usage:
    python benchmarks/efficacy.py [--rounds 3] [--takeovers 20] [--seeds 0,1,2] [--jobs 2]
        [--methods dpo,bc,dpo-no-anchor] [--report-seeds 20] [--budgets 20,60,150] [--set KEY.PATH=VALUE ...]
        [--work DIR]

``--methods`` also takes the loop variants of :data:`VARIANTS`: ``dpo-from-root`` (the default method with
``loop.refine_from=root``) and ``dpo-no-aggregate`` (``learner.aggregate=false``); the defaults before the
loop run that chose beta 0.1 and ``learner.steps_per_takeover=0.5``: ``dpo-beta-0.5`` (beta 0.5, fixed
steps), ``dpo-beta-0.5-steps``, ``dpo-fixed-steps`` (beta 0.1, fixed steps), ``dpo-no-anchor-beta-0.5``; and
``dpo-beta-0.5-before-6`` (beta 0.5 with ``queue.takeover_before_s=6``: the takeover starts 6 s before the
failure); ``dpo-gate-20`` (the default method with the gate at its configured size, 20 seeds a family a look
up to 40, whatever ``--gate-look-seeds`` and ``--gate-max-seeds`` say); ``dpo-pool-long-tail`` (the loop's
gate pools the long-tail families on the promotion side: ``loop.gate_pool_long_tail=true``); ``dpo-floor-0.95``
(the loop's gate also shows the candidate's nominal success at 0.95 or more on 300 gate seeds of each nominal
family: ``loop.gate_nominal_floor=0.95``).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

RESULTS = Path(__file__).parent / "results"
COLLECTED = ["stalled-reveal", "cut-in", "hard-brake", "construction-zone", "merge-aggressive"]
# Held out: one collision family and one deadlock family, each with a cousin among the collected
# (a stopped obstacle ahead: stalled-reveal; a queue to stop for: construction-zone).
HELD_OUT = ["sudden-obstacle", "jam-tail"]
NOMINAL = ["highway-dense", "merge-ramp"]
GROUPS = {"collected": COLLECTED, "held-out": HELD_OUT, "nominal": NOMINAL}
#: ``dpo-collect-nominal``: the actors' weight of each nominal family against 1 for each collected one
NOMINAL_WEIGHT = 20


def _log(path: Path):
    def say(msg: str) -> None:
        with open(path, "a") as f:
            f.write(f"{time.strftime('%H:%M:%S')} {msg}\n")
    return say


#: loop variants: a name for the report → (learner.method, extra config of the loop)
VARIANTS = {
    "dpo-from-root": ("dpo", ["loop.refine_from=root"]),
    "dpo-no-aggregate": ("dpo", ["learner.aggregate=false"]),  # a round learns from its own takeovers only
    # the default before the loop run that chose beta 0.1 with steps that grow with the takeovers
    "dpo-beta-0.5": ("dpo", ["learner.beta=0.5", "learner.steps_per_takeover=0"]),
    "dpo-beta-0.5-steps": ("dpo", ["learner.beta=0.5"]),
    "dpo-fixed-steps": ("dpo", ["learner.steps_per_takeover=0"]),
    "dpo-no-anchor-beta-0.5": ("dpo-no-anchor", ["learner.beta=0.5", "learner.steps_per_takeover=0"]),
    # the takeover starts 6 s before the failure instead of 3: is the mistake earlier?
    "dpo-beta-0.5-before-6": ("dpo", ["learner.beta=0.5", "learner.steps_per_takeover=0", "queue.takeover_before_s=6"]),
    # the gate at its configured default size (20 seeds a family a look, up to 40), whatever --gate-*-seeds say
    "dpo-gate-20": ("dpo", ["loop.gate_look_seeds=20", "loop.gate_max_seeds=40"]),
    # the gate may show the long-tail families non-inferior together (each still rejects alone)
    "dpo-pool-long-tail": ("dpo", ["loop.gate_pool_long_tail=true"]),
    # the gate also shows the candidate's nominal success at 0.95 or more, absolute (gate.nominal_floor)
    "dpo-floor-0.95": ("dpo", ["loop.gate_nominal_floor=0.95"]),
    # the actors also drive the nominal families, 20 times as often as each collected family
    # (v1 flags about 5% of nominal episodes, 70% of collected ones): the loop also learns from
    # its nominal failures, on the same budget
    "dpo-collect-nominal": ("dpo", ["scenarios.mix={" + ", ".join(
        [f"{f}: 1" for f in COLLECTED] + [f"{f}: {NOMINAL_WEIGHT}" for f in NOMINAL]) + "}"]),
}
#: ``--grid``: one-round variants of the default (method, config overrides), run beside the
#: budget sweep at each of ``--budgets`` on the same pool: which term or setting helps when a
#: round has more takeovers
GRID = {
    "dpo-no-trajectory": ("dpo", ["learner.trajectory_pairs=false"]),
    "dpo-anchor-only": ("dpo", ["learner.kl=0"]),
    "dpo-kl-only": ("dpo", ["learner.anchor=0"]),
    "dpo-beta-0.5": ("dpo", ["learner.beta=0.5"]),
    "dpo-beta-2": ("dpo", ["learner.beta=2"]),
    "dpo-beta-0.03": ("dpo", ["learner.beta=0.03"]),
    "dpo-steps-1": ("dpo", ["learner.steps_per_takeover=1"]),
    "dpo-lr-1e-4": ("dpo", ["learner.lr=0.0001"]),
    "dpo-epochs-60": ("dpo", ["learner.epochs=60"]),
    "dpo-smoothing-0.2": ("dpo", ["learner.label_smoothing=0.2"]),
    "dpo-ipo": ("dpo", ["learner.loss=ipo"]),
    "dpo-no-anchor": ("dpo-no-anchor", []),
}
#: which waiting job a free worker takes first: the pool heads the sweep's chain of jobs, the
#: short evaluations and sweep rounds come next, the long loops fill the gaps
PRIORITY = {"pool": 0, "oracle": 1, "sweep": 2, "eval": 3, "loop": 4}


class Scheduler:
    """At most ``jobs`` jobs on the process pool at once, the most urgent waiting one first
    (:data:`PRIORITY`, then the order they were added): a pool executor alone runs its queue in
    order, so the sweep's rounds would wait behind every loop submitted before them."""

    def __init__(self, pool, jobs: int) -> None:
        self.pool, self.jobs = pool, jobs
        self.waiting: list[tuple[int, int, tuple, object, tuple]] = []
        self.running: dict = {}
        self._seq = 0

    def add(self, what: tuple, fn, *args) -> None:
        import heapq

        heapq.heappush(self.waiting, (PRIORITY[what[0]], self._seq, what, fn, args))
        self._seq += 1
        self._fill()

    def _fill(self) -> None:
        import heapq

        while self.waiting and len(self.running) < self.jobs:
            _, _, what, fn, args = heapq.heappop(self.waiting)
            self.running[self.pool.submit(fn, *args)] = what

    def __bool__(self) -> bool:
        return bool(self.waiting or self.running)

    def next_done(self) -> tuple[tuple, object]:
        """The next job to finish: (what, its result); a free worker takes the next waiting job."""
        fut = next(as_completed(self.running))
        what = self.running.pop(fut)
        self._fill()
        return what, fut.result()


def _single_thread() -> None:
    import torch

    torch.set_num_threads(1)


def _mix(families) -> str:
    return "scenarios.mix={" + ", ".join(f"{f}: 1" for f in families) + "}"


def _seed_workdir(base: Path, wd: Path) -> None:
    """A workdir holding the base's registry (v1, the champion) and its demonstrations."""
    if not (wd / "registry").is_dir():
        wd.mkdir(parents=True, exist_ok=True)
        shutil.copytree(base / "registry", wd / "registry")
        shutil.copytree(base / "learner" / "demos", wd / "learner" / "demos")


def loop_sets(method: str, seed: int, takeovers: int, gate: tuple[int, int], given: tuple[str, ...] = ()) -> list[str]:
    """The config overrides of one loop: the benchmark's, then ``--set``'s (``given``), then the
    variant's (last, so that a variant may also change the budget or the gate)."""
    learner_method, extra = VARIANTS.get(method, (method, []))
    return [f"learner.method={learner_method}", f"learner.seed={seed}", f"loop.takeovers={takeovers}",
            "learner.processes=1", "learner.threads=1", "actor.count=1", "actor.record=false", "run.serial=true", _mix(COLLECTED),
            f"loop.gate_look_seeds={gate[0]}", f"loop.gate_max_seeds={gate[1]}", *given, *extra]


# -- jobs (each in a worker process) ------------------------------------------------------------
def job_loop(base: str, wd: str, method: str, seed: int, rounds: int, takeovers: int, gate: tuple[int, int],
             given: tuple[str, ...] = ()) -> dict:
    """R rounds of the loop for one method and training seed (resumes a workdir that has some)."""
    from corevla.config import load_config
    from orchestrator.controller import Controller, Phase
    from orchestrator.launch import run_loop_serial

    _single_thread()
    wd_p = Path(wd)
    _seed_workdir(Path(base), wd_p)
    sets = loop_sets(method, seed, takeovers, gate, given)
    cfg = load_config(None, sets, wd_p)
    done = sum(r.phase == Phase.DONE for r in Controller.load_state(cfg).rounds)
    t0 = time.time()
    if done < rounds:
        cfg = load_config(None, sets + [f"loop.rounds={rounds - done}"], wd_p)
        run_loop_serial(cfg, say=_log(wd_p / "loop.log"))
    state = Controller.load_state(cfg)
    return {"method": method, "seed": seed, "workdir": wd, "wall_s": time.time() - t0,
            "rounds": [r.model_dump(mode="json") for r in state.rounds]}


def job_eval(registry_root: str | None, label: str, seeds: int, out: str, given: tuple[str, ...] = (),
             nominal_seeds: int | None = None) -> dict:
    """``label`` on the first ``seeds`` report seeds of every family, the nominal ones on their first
    ``nominal_seeds`` (None: ``seeds``) (cached in ``out``, for these counts)."""
    out_p = Path(out)
    nominal_seeds = nominal_seeds or seeds
    if out_p.is_file():
        doc = json.loads(out_p.read_text())
        if doc.get("seeds", seeds) == seeds and doc.get("nominal_seeds", seeds) == nominal_seeds:
            return doc
    from corevla.config import load_config
    from corevla.scenarios.suite import FamilyKind, ScenarioSuite
    from orchestrator.bench import Suite, resolve_policy, run_bench
    from registry.store import RegistryStore

    _single_thread()
    cfg = load_config(None, [*given, "learner.processes=1"])
    scenarios = ScenarioSuite.default(cfg.scenarios.extra)
    nominal = [f.name for f in scenarios.by_kind(FamilyKind.NOMINAL)]
    tail = [n for n in scenarios.names() if n not in nominal]
    registry = RegistryStore(registry_root, create=False) if registry_root else None
    rows, wall = [], 0.0
    try:
        policy = resolve_policy(label, registry)
        for families, n in ((tail, seeds), (nominal, nominal_seeds)) if nominal_seeds != seeds else ((None, seeds),):
            res = run_bench(cfg, policy, Suite(name=f"report-{label}", seed_set="report", seeds=n,
                                               families=families or []))
            rows += res.rows
            wall += res.wall_s
    finally:
        if registry is not None:
            registry.close()
    doc = {"label": label, "registry": registry_root, "wall_s": wall, "seeds": seeds, "nominal_seeds": nominal_seeds,
           "rows": [{k: r[k] for k in ("family", "seed", "success", "failure_reason", "metrics") if k in r}
                    for r in rows]}
    out_p.parent.mkdir(parents=True, exist_ok=True)
    out_p.write_text(json.dumps(doc))
    return doc


def job_oracle(idm_eval: str, out: str) -> dict:
    """The lookahead oracle on the report seeds ``idm`` failed (``idm``'s result stands elsewhere)."""
    out_p = Path(out)
    if out_p.is_file():
        return json.loads(out_p.read_text())
    from corevla.config import CorevlaConfig
    from corevla.episode.rollout import run_episode
    from corevla.scenarios import ScenarioSuite
    from corevla.search import LookaheadPlanner

    _single_thread()
    suite, det = ScenarioSuite.default(), CorevlaConfig().detectors
    idm = json.loads(Path(idm_eval).read_text())
    rows, t0 = [], time.perf_counter()
    for r in idm["rows"]:
        if r["success"]:
            rows.append({**r, "driver": "idm"})
            continue
        res = run_episode(suite.get(r["family"]), r["seed"], LookaheadPlanner(), det)
        rows.append({"family": r["family"], "seed": r["seed"], "success": res.success, "driver": "oracle",
                     "failure_reason": res.failure_reason.value if res.failure_reason else None,
                     "metrics": res.metrics})
    doc = {"label": "oracle", "wall_s": time.perf_counter() - t0, "rows": rows}
    out_p.write_text(json.dumps(doc, default=float))
    return doc


def job_pool(base: str, wd: str, families: list[str], episodes: int, seed: int, given: tuple[str, ...] = ()) -> dict:
    """Takeovers of v1 on ``families`` (collection seeds of run seed ``seed``, which no loop uses)."""
    from corevla.config import load_config
    from orchestrator.launch import run_embedded

    _single_thread()
    wd_p = Path(wd)
    if (wd_p / "pool.done").is_file():
        if not (wd_p / POOL_EXPORT).is_file():  # a cache from before the export
            _export_pool(wd_p)
        return json.loads((wd_p / "pool.done").read_text())
    _seed_workdir(Path(base), wd_p)
    cfg = load_config(None, [*given, "run.serial=true", f"run.seed={seed}", "actor.count=1",
                             f"actor.episodes={episodes}", "actor.record=false", "actor.policy=registry:v1",
                             _mix(families)], wd_p)
    rep = run_embedded(cfg, say=_log(wd_p / "pool.log"))
    doc = {"families": families, "episodes": len(rep.episodes),
           "answered": rep.queue_stats.depth.get("answered", 0) if rep.queue_stats else 0}
    _export_pool(wd_p)
    (wd_p / "pool.done").write_text(json.dumps(doc))
    return doc


POOL_EXPORT = "takeovers.jsonl"


def _export_pool(wd: Path) -> None:
    """The pool's recovered takeovers, one JSON line each, in ``wd/takeovers.jsonl``: the sweep's
    rounds run two at a time and read this file, since the queue has one owning process at a time."""
    from corevla.config import load_config
    from corevla.takeover import TakeoverOutcome, all_answered
    from orchestrator import wiring

    store = wiring.open_queue_store(load_config(None, [], wd), create=False)
    try:
        taken = [t for t in all_answered(store) if t.record.outcome == TakeoverOutcome.RECOVERED]
    finally:
        store.close()
    tmp = wd / (POOL_EXPORT + ".tmp")
    tmp.write_text("".join(t.model_dump_json(by_alias=True) + "\n" for t in taken))
    tmp.replace(wd / POOL_EXPORT)


def pool_takeovers(wd: Path, families: list[str] | None = None) -> list:
    """The pool's recovered takeovers, dealt round-robin across families (each family in id order)."""
    from corevla.takeover import AnsweredTakeover

    taken = [AnsweredTakeover.model_validate_json(line)
             for line in (wd / POOL_EXPORT).read_text().splitlines() if line]
    by_family: dict[str, list] = defaultdict(list)
    for t in sorted(taken, key=lambda t: t.episode_id):
        by_family[t.report.replay_key.family].append(t)
    order = [f for f in (families or sorted(by_family)) if f in by_family]
    dealt = []
    while any(by_family[f] for f in order):
        for f in order:
            if by_family[f]:
                dealt.append(by_family[f].pop(0))
    return dealt


EQUAL_STEPS = "dpo-equal-steps"  # the default method at bc's optimiser steps (budget sweep)


def job_sweep(base: str, pool_wd: str, wd: str, method: str, budget: int, seeds: int, epochs: int | None = None,
              label: str | None = None, sets: tuple[str, ...] = (), given: tuple[str, ...] = ()) -> dict:
    """One round from v1 on the pool's first ``budget`` takeovers (``epochs``: ``learner.epochs``
    for this round; ``sets``: the variant's config overrides, after ``--set``'s ``given``), then its
    report evaluation."""
    from corevla.config import load_config
    from learner.rounds import run_round
    from orchestrator import wiring

    _single_thread()
    wd_p = Path(wd)
    done = wd_p / "sweep.json"
    if done.is_file():
        return json.loads(done.read_text())
    _seed_workdir(Path(base), wd_p)
    cfg = load_config(None, [*given, f"learner.method={method}", "learner.processes=1", "learner.threads=1", *sets]
                      + ([f"learner.epochs={epochs}"] if epochs else []), wd_p)
    takeovers = pool_takeovers(Path(pool_wd), COLLECTED)[:budget]
    registry = wiring.open_registry_store(cfg)
    try:
        res = run_round(cfg, registry, takeovers, base="v1", method=method, say=_log(wd_p / "round.log"))
    finally:
        registry.close()
    ev = job_eval(str(cfg.registry.store_root(cfg.run.workdir)), res.version, seeds, str(wd_p / "eval.json"), given)
    doc = {"method": label or method, "budget": len(takeovers), "version": res.version, "wall_s": res.wall_s,
           "epochs": cfg.learner.epochs, "sets": list(sets),
           "metrics": res.metrics, "steps": _steps(res.history), "eval": "eval.json",
           "eval_wall_s": ev["wall_s"]}
    done.write_text(json.dumps(doc, default=float))
    return doc


def equal_steps_epochs(dpo: dict, bc: dict) -> int:
    """``learner.epochs`` at which the default's round takes about ``bc``'s optimiser steps on
    the same takeovers (its steps per epoch, from its own round at the default epochs)."""
    from corevla.config import CorevlaConfig

    per_epoch = dpo["steps"] / (dpo.get("epochs") or CorevlaConfig().learner.epochs)  # older caches: the default
    return max(1, round(bc["steps"] / per_epoch))


def _steps(history: list[dict]) -> int | None:
    """Optimiser steps of a round, from its epoch rows (None when they do not say)."""
    steps = [row.get("steps") for row in history]
    return int(sum(steps)) if steps and all(s is not None for s in steps) else None


# -- statistics ----------------------------------------------------------------------------------
def t_interval(values: list[float]) -> tuple[float, float, float]:
    """Mean and 95% t-interval across training seeds."""
    from scipy import stats

    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, math.nan, math.nan
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    h = stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n)
    return mean, mean - h, mean + h


def group_stats(evals: list[dict]) -> dict:
    from orchestrator.stats import wilson

    """Per group: success and driving score over the pooled episodes of ``evals`` (one per training
    seed), with the Wilson interval across episodes and the t-interval across seeds."""
    out = {}
    for group, fams in GROUPS.items():
        per_seed, pooled = [], []
        for ev in evals:
            rows = [r for r in ev["rows"] if r["family"] in fams]
            pooled += rows
            per_seed.append(rows)
        k, n = sum(bool(r["success"]) for r in pooled), len(pooled)
        sr = [sum(bool(r["success"]) for r in rows) / len(rows) for rows in per_seed if rows]
        ds = [sum(r["metrics"].get("driving_score", 0.0) for r in rows) / len(rows) for rows in per_seed if rows]
        km = sum(max(r["metrics"].get("route_progress_m", 0.0), 0.0) for r in pooled) / 1000.0
        coll = sum(1 for r in pooled for i in r["metrics"].get("infractions", []) if i in ("vehicle", "obstacle"))
        mean = lambda key: (sum(r["metrics"].get(key) or 0.0 for r in pooled) / n) if n else math.nan  # noqa: E731
        out[group] = {"episodes": n, "successes": k, "success": k / n if n else math.nan,
                      "success_episodes_ci": wilson(k, n), "success_seeds": sr,
                      "success_seeds_ci": t_interval(sr)[1:] if sr else (math.nan, math.nan),
                      "driving_score": sum(ds) / len(ds) if ds else math.nan, "driving_score_seeds": ds,
                      "driving_score_seeds_ci": t_interval(ds)[1:] if ds else (math.nan, math.nan),
                      "efficiency": mean("efficiency"), "comfort": mean("comfort"),
                      "collisions_per_km": coll / km if km > 0 else None}
    per_family = {}
    for fam in [f for fams in GROUPS.values() for f in fams]:
        rows = [r for ev in evals for r in ev["rows"] if r["family"] == fam]
        per_family[fam] = {"successes": sum(bool(r["success"]) for r in rows), "episodes": len(rows)}
    out["families"] = per_family
    return out


# -- open loop -----------------------------------------------------------------------------------
def open_loop(pool_wds: list[Path], checkpoints: dict[str, tuple[str, str]]) -> dict:
    """Agreement with the takeover actions and their mean log-likelihood, per family and checkpoint."""
    import torch

    from corevla.registry_api import load_policy
    from learner.pairs import build_pairs
    from registry.store import RegistryStore

    takeovers = [t for wd in pool_wds for t in pool_takeovers(wd)]
    if not takeovers:
        return {}
    first_root, first_label = next(iter(checkpoints.values()))
    reg = RegistryStore(first_root, create=False)
    try:
        ref, _ = load_policy(reg, first_label)
    finally:
        reg.close()
    pairs = build_pairs(takeovers, ref, trajectory_pairs=False, processes=2)
    anchor = pairs.anchor[pairs.anchor["weight"] > 0]
    fam_of = [e["family"] for e in pairs.manifest["takeovers"]]
    fams = torch.tensor([list(GROUPS["collected"] + GROUPS["held-out"]).index(fam_of[int(k)])
                         if fam_of[int(k)] in GROUPS["collected"] + GROUPS["held-out"] else -1
                         for k in anchor["takeover"]])
    out: dict[str, dict] = {"states": {}, "checkpoints": {}}
    names = GROUPS["collected"] + GROUPS["held-out"]
    for i, f in enumerate(names):
        out["states"][f] = int((fams == i).sum())
    for key, (root, label) in checkpoints.items():
        reg = RegistryStore(root, create=False)
        try:
            net, _ = load_policy(reg, label)
        finally:
            reg.close()
        with torch.inference_mode():
            logp = torch.log_softmax(net(anchor["observation"]), -1)
        act = anchor["action"].long()
        agree = (logp.argmax(-1) == act).float()
        ll = logp.gather(-1, act[:, None])[:, 0]
        row = {}
        for i, f in enumerate(names):
            m = fams == i
            if m.any():
                row[f] = {"agreement": float(agree[m].mean()), "log_likelihood": float(ll[m].mean())}
        for group in ("collected", "held-out"):
            m = torch.isin(fams, torch.tensor([names.index(f) for f in GROUPS[group]]))
            if m.any():
                row[group] = {"agreement": float(agree[m].mean()), "log_likelihood": float(ll[m].mean())}
        out["checkpoints"][key] = row
    return out


# -- the report ----------------------------------------------------------------------------------
def pct(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.0f}%"


def ci(lo_hi) -> str:
    lo, hi = lo_hi
    return "" if lo is None or math.isnan(lo) else f" [{100 * max(lo, 0):.0f}, {100 * min(hi, 1):.0f}]"


def _ll(cell: dict) -> str:
    """A mean log-likelihood, or "-" where the group had no states."""
    v = cell.get("log_likelihood")
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}"


def write_report(doc: dict, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    Path(str(out) + ".json").write_text(json.dumps(doc, indent=1, default=float))
    a = doc["args"]
    lines = ["# Closed-loop efficacy", "",
             f"Command: `{doc['command']}` on {doc['machine']}. Compute, in process-minutes (two at a time): "
             + ", ".join(f"{k} {v / 60:.0f}" for k, v in doc["compute_s"].items()) + ".", "",
             (f"Every method starts from the pre-stage v1 and runs {a['rounds']} rounds of the loop "
              f"({a['takeovers']} takeovers a round, collected on {', '.join(COLLECTED)}) for training seeds "
              f"{', '.join(map(str, a['seeds']))}" if doc["methods"] else
              "No loops in this report: the budget sweep alone (one round from v1 per budget and method, training "
              f"seed 0, on the first N takeovers of a pool collected by v1 on {', '.join(COLLECTED)})")
             + f"; held out entirely: {', '.join(HELD_OUT)}. Each cell: success over "
             f"the {a['report_seeds']} report seeds per family"
             + (f" ({a['nominal_report_seeds']} per nominal family)" if a.get("nominal_report_seeds") else "")
             + " of every training seed pooled, [95% Wilson interval "
             "across episodes]; then the mean of the per-seed rates and its [95% t-interval across seeds]. "
             "DS: the mean driving score.", "",
             "## After the last round: the champion the loop ships" if doc["methods"] else "## References", "",
             "| policy | collected SR | held-out SR | nominal SR | collected DS | held-out DS | nominal DS "
             "| collisions/km (long tail) | takeovers | promotions | wall |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]

    def cells(g: dict) -> list[str]:
        out_ = []
        for group in GROUPS:
            s = g[group]
            seeds = (f"; seeds {pct(sum(s['success_seeds']) / len(s['success_seeds']))}{ci(s['success_seeds_ci'])}"
                     if len(s["success_seeds"]) > 1 else "")
            out_.append(f"{s['successes']}/{s['episodes']} {pct(s['success'])}{ci(s['success_episodes_ci'])}{seeds}")
        out_ += [f"{g[group]['driving_score']:.3f}" for group in GROUPS]
        lt = [g[x]["collisions_per_km"] for x in ("collected", "held-out") if g[x]["collisions_per_km"] is not None]
        out_.append(f"{sum(lt) / len(lt):.2f}" if lt else "-")
        return out_

    for name, ref in doc["references"].items():
        lines.append(f"| {name} | " + " | ".join(cells(ref)) + " | - | - | - |")
    for m, res in doc["methods"].items():
        final = res["rounds"][-1]["champion"]
        lines.append(f"| **{m}** | " + " | ".join(cells(final)) + f" | {res['takeovers']} | {res['promotions']} | "
                     f"{res['wall_s'] / 60:.0f} min |")
    lines += ["", "## Per round (champion after the round; the candidate of the round in brackets)", "",
              "| method | round | collected SR | held-out SR | nominal SR | verdicts | takeover rate in collection |",
              "|---|---|---|---|---|---|---|"]
    for m, res in doc["methods"].items():
        for r in res["rounds"]:
            c = r["candidate"]
            row = [f"{pct(r['champion'][g]['success'])} ({pct(c[g]['success']) if c else '-'})" for g in GROUPS]
            lines.append(f"| {m} | {r['round']} | " + " | ".join(row) + f" | {', '.join(r['verdicts']) or '-'} | "
                         f"{pct(r['takeover_rate']) if r['takeover_rate'] is not None else '-'} |")
    lines += ["", "## Per family after the last round (champion, all seeds pooled)", "",
              "| family | " + " | ".join(["v1", *doc["references"], *doc["methods"]]) + " |",
              "|---|" + "---|" * (1 + len(doc["references"]) + len(doc["methods"]))]
    for group, fams in GROUPS.items():
        for f in fams:
            cells_ = [doc["prestage"]["families"][f]] + [doc["references"][n]["families"][f] for n in doc["references"]]
            cells_ += [res["rounds"][-1]["champion"]["families"][f] for res in doc["methods"].values()]
            lines.append(f"| {f} ({group}) | " + " | ".join(f"{c['successes']}/{c['episodes']}" for c in cells_) + " |")
    if doc.get("sweep"):
        lines += ["", "## Budget sweep: one round from v1 on the first N pool takeovers", "",
                  "| method | takeovers | collected SR | held-out SR | nominal SR | optimiser steps (epochs) "
                  "| round wall |", "|---|---|---|---|---|---|---|"]
        for s in doc["sweep"]:
            g = s["stats"]
            lines.append(f"| {s['method']} | {s['budget']} | " + " | ".join(
                f"{g[x]['successes']}/{g[x]['episodes']} {pct(g[x]['success'])}{ci(g[x]['success_episodes_ci'])}"
                for x in GROUPS)
                + f" | {s['steps'] if s['steps'] is not None else '-'} ({s.get('epochs', '-')}) | {s['wall_s']:.0f} s |")
        varied = {s["method"]: s["sets"] for s in doc["sweep"] if s.get("sets")}
        if varied:
            lines += ["", "Variants (`--grid`), the default method with: "
                      + "; ".join(f"`{m}` {' '.join(v)}" for m, v in varied.items()) + "."]
    if doc.get("open_loop", {}).get("checkpoints"):
        ol = doc["open_loop"]
        lines += ["", "## Open loop: the pool's takeover states (never trained on by these checkpoints)", "",
                  "States per family: " + ", ".join(f"{f} {n}" for f, n in ol["states"].items()) + ".", "",
                  "| checkpoint | collected agreement | collected log-lik | held-out agreement | held-out log-lik |",
                  "|---|---|---|---|---|"]
        for key, row in ol["checkpoints"].items():
            c, h = row.get("collected", {}), row.get("held-out", {})
            lines.append(f"| {key} | {pct(c.get('agreement'))} | {_ll(c)} | {pct(h.get('agreement'))} | {_ll(h)} |")
    lines += ["", "## Targets", "", *doc["targets"], ""]
    Path(str(out) + ".md").write_text("\n".join(lines))


def _plot_sweep(doc: dict, out: Path, plt) -> str:
    """Success against the budget, one line per method, with the Wilson interval over episodes."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharey=True)
    for ax, group in zip(axes, GROUPS):
        for m in sorted({s["method"] for s in doc["sweep"]}):
            rows = sorted((s for s in doc["sweep"] if s["method"] == m), key=lambda s: s["budget"])
            xs = [s["budget"] for s in rows]
            ys = [s["stats"][group]["success"] for s in rows]
            lo = [y - s["stats"][group]["success_episodes_ci"][0] for y, s in zip(ys, rows)]
            hi = [s["stats"][group]["success_episodes_ci"][1] - y for y, s in zip(ys, rows)]
            ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=m)
        v1 = doc["prestage"][group]["success"]
        ax.axhline(v1, ls=":", lw=1, color="black")
        ax.text(min(s["budget"] for s in doc["sweep"]), v1, " v1", va="bottom", fontsize=7)
        ax.set_title(f"{group} ({', '.join(GROUPS[group])})", fontsize=8)
        ax.set_xlabel("takeovers in the one round from v1")
        ax.set_xticks(sorted({s["budget"] for s in doc["sweep"]}))
    axes[0].set_ylabel("success rate (report seeds)")
    axes[-1].legend(fontsize=8)
    fig.suptitle("budget sweep: success after one round from v1 (bars: 95% Wilson interval over episodes)",
                 fontsize=10)
    fig.tight_layout()
    path = Path(f"{out}-sweep.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def plot(doc: dict, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = [_plot_sweep(doc, out, plt)] if doc.get("sweep") else []
    if not doc["methods"]:
        return files
    for key, label, fname in (("success", "success rate", "success"), ("driving_score", "driving score", "score")):
        fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharey=True)
        for ax, group in zip(axes, GROUPS):
            for m, res in doc["methods"].items():
                xs = [r["round"] for r in res["rounds"]]
                seeds = [r["champion"][group][f"{key}_seeds"] for r in res["rounds"]]
                mean = [sum(s) / len(s) for s in seeds]
                ax.errorbar(xs, mean, yerr=[[max(mu - min(s), 0.0) for mu, s in zip(mean, seeds)],
                                            [max(max(s) - mu, 0.0) for mu, s in zip(mean, seeds)]],
                            marker="o", capsize=3, label=m)
            for name, ref in doc["references"].items():
                ax.axhline(ref[group][key], ls="--", lw=1, color="grey" if name == "idm" else "black")
                ax.text(0, ref[group][key], f" {name}", va="bottom", fontsize=7)
            ax.set_title(f"{group} ({', '.join(GROUPS[group])})", fontsize=8)
            ax.set_xlabel("round (0: the pre-stage)")
            ax.set_xticks(range(doc["args"]["rounds"] + 1))
        axes[0].set_ylabel(f"{label}, champion after the round")
        axes[-1].legend(fontsize=8)
        fig.suptitle(f"{label} per round (mean over training seeds, bars: min-max)", fontsize=10)
        fig.tight_layout()
        path = Path(f"{out}-{fname}.png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(path.name)
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for m, res in doc["methods"].items():
        rs = [r for r in res["rounds"] if r["takeover_rate"] is not None]
        ax.plot([r["round"] for r in rs], [r["takeover_rate"] for r in rs], marker="o", label=m)
    ax.set_xlabel("round (collection under the round's champion)")
    ax.set_ylabel("takeover rate (flagged / episodes)")
    ax.set_xticks(range(1, doc["args"]["rounds"] + 1))
    ax.legend(fontsize=8)
    ax.set_title("takeover rate on the collected families", fontsize=10)
    fig.tight_layout()
    path = Path(f"{out}-takeover-rate.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    files.append(path.name)
    return files


def takeover_rates(wd: Path) -> dict[int, float]:
    """Flagged / episodes per round of a loop workdir (its serial runs' ``episodes.jsonl``)."""
    counts: dict[int, list[int]] = defaultdict(lambda: [0, 0])
    for f in sorted((wd / "runs").glob("*/episodes.jsonl")):
        for line in f.read_text().splitlines():
            e = json.loads(line)
            if e.get("round") is not None:
                counts[int(e["round"])][0] += bool(e["flagged"])
                counts[int(e["round"])][1] += 1
    return {r: k / n for r, (k, n) in counts.items() if n}


def targets(doc: dict) -> list[str]:
    """Each target of the issue with the measured figure beside it (the default method, pooled seeds)."""
    d = doc["methods"].get("dpo")
    out = [] if d else ["- (the loops of the default method did not run in this report)"]
    fin = d["rounds"][-1]["champion"] if d else {}
    for group, goal in (("collected", 0.80), ("held-out", 0.60), ("nominal", 0.99)) if d else ():
        got = fin[group]["success"]
        out.append(f"- {group} success ≥ {goal:.0%}: **{pct(got)}** ({fin[group]['successes']}/"
                   f"{fin[group]['episodes']}) — {'met' if got >= goal else f'missed by {100 * (goal - got):.0f} points'}")
    if doc.get("sweep"):
        worst = min((s for s in doc["sweep"] if s["method"] == "dpo"), key=lambda s: s["stats"]["nominal"]["success"],
                    default=None)
        if worst:
            out.append(f"- the default never collapses nominal over the budget sweep: lowest nominal "
                       f"{pct(worst['stats']['nominal']['success'])} at {worst['budget']} takeovers")
        for s in doc["sweep"]:
            if s["method"] != "dpo":
                continue
            bc = next((b for b in doc["sweep"] if b["method"] == "bc" and b["budget"] == s["budget"]), None)
            if bc:
                out.append(f"- dpo against bc at {s['budget']} takeovers: collected "
                           f"{pct(s['stats']['collected']['success'])} vs {pct(bc['stats']['collected']['success'])}, "
                           f"held-out {pct(s['stats']['held-out']['success'])} vs "
                           f"{pct(bc['stats']['held-out']['success'])}; optimiser steps {s['steps']} vs {bc['steps']}")
            eq = next((b for b in doc["sweep"] if b["method"] == EQUAL_STEPS and b["budget"] == s["budget"]), None)
            if bc and eq:
                out.append(f"- dpo against bc at {s['budget']} takeovers and equal optimiser steps ({eq['steps']} vs "
                           f"{bc['steps']}): collected {pct(eq['stats']['collected']['success'])} vs "
                           f"{pct(bc['stats']['collected']['success'])}, held-out "
                           f"{pct(eq['stats']['held-out']['success'])} vs {pct(bc['stats']['held-out']['success'])}, "
                           f"nominal {pct(eq['stats']['nominal']['success'])}")
    for m in ("bc", "dpo-no-anchor", *VARIANTS):
        if m in doc["methods"]:
            f2 = doc["methods"][m]["rounds"][-1]["champion"]
            out.append(f"- {m} after the last round: collected {pct(f2['collected']['success'])}, held-out "
                       f"{pct(f2['held-out']['success'])}, nominal {pct(f2['nominal']['success'])}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--takeovers", type=int, default=20, help="takeovers a round (the budget per round)")
    ap.add_argument("--seeds", default="0,1,2", help="training seeds (learner.seed)")
    ap.add_argument("--methods", default="dpo,bc,dpo-no-anchor")
    ap.add_argument("--report-seeds", type=int, default=20, help="report seeds per family")
    ap.add_argument("--nominal-report-seeds", type=int, default=None,
                    help="report seeds per nominal family (default: --report-seeds); 300 tell 99%% from 97%%")
    ap.add_argument("--budgets", default="20,60,150", help="budget sweep (empty: none)")
    ap.add_argument("--grid", default="", help=f"one-round variants at each budget: all, or some of {', '.join(GRID)}")
    ap.add_argument("--pool-episodes", type=int, default=180, help="v1 episodes that fill the takeover pool")
    ap.add_argument("--gate-look-seeds", type=int, default=20, help="the loops' gate: seeds per family per look")
    ap.add_argument("--gate-max-seeds", type=int, default=40, help="the loops' gate: seeds per family at most")
    ap.add_argument("--set", action="append", default=[], metavar="KEY.PATH=VALUE",
                    help="a config override for the pre-stage and every loop, round and evaluation, as corevla --set "
                         "(repeatable; a --work cache holds one set of them)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    ap.add_argument("--work", default="corevla-efficacy", help="cache folder (reruns resume from it)")
    ap.add_argument("--out", default=str(RESULTS / "efficacy"))
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s != ""]
    methods = [m for m in args.methods.split(",") if m]
    budgets = [int(b) for b in args.budgets.split(",") if b]
    from corevla.scenarios.suite import SeedSets

    for flag, n in (("--report-seeds", args.report_seeds), ("--nominal-report-seeds", args.nominal_report_seeds)):
        if n is not None and not 1 <= n <= len(SeedSets().report):
            ap.error(f"{flag} {n}: expected 1 to {len(SeedSets().report)} (a family's report seed set)")
    grid = list(GRID) if args.grid == "all" else [g for g in args.grid.split(",") if g]
    if any(g not in GRID for g in grid):
        ap.error(f"--grid: unknown {', '.join(g for g in grid if g not in GRID)}; expected all or some of {', '.join(GRID)}")
    work = Path(args.work).resolve()
    base = work / "base"
    t0 = time.time()
    given = tuple(args.set)
    from corevla.config import ConfigError, load_config

    try:
        load_config(None, list(given))
    except ConfigError as exc:
        ap.error(str(exc))
    sets_file = work / "sets.json"
    made_with = json.loads(sets_file.read_text()) if sets_file.is_file() else []  # a cache from before --set: none
    if (base / "registry").is_dir() and made_with != list(given):
        ap.error(f"--work {work} was made with --set {made_with}, not {list(given)}: give another --work")
    work.mkdir(parents=True, exist_ok=True)
    sets_file.write_text(json.dumps(list(given)))

    def say(msg: str) -> None:
        print(f"[{(time.time() - t0) / 60:5.1f} min] {msg}", flush=True)

    if not (base / "registry").is_dir():
        from learner.pretrain import run_pretrain
        from orchestrator import wiring

        say(f"the pre-stage (corevla pretrain{''.join(f' --set {g}' for g in given) or ', the default'}) in {base}")
        cfg = load_config(None, list(given), base)
        reg = wiring.open_registry_store(cfg)
        try:
            run_pretrain(cfg, reg, say=say)
        finally:
            reg.close()
    base_root = str(base / "registry")
    evals = work / "evals"
    loops: dict[tuple[str, int], dict] = {}
    with ProcessPoolExecutor(args.jobs, mp_context=get_context("spawn")) as pool:
        jobs = Scheduler(pool, args.jobs)
        pool_wds = [work / "pool-collected", work / "pool-held-out"]
        if budgets:
            jobs.add(("pool",), job_pool, str(base), str(pool_wds[0]), COLLECTED, args.pool_episodes, 1001, given)
        jobs.add(("pool",), job_pool, str(base), str(pool_wds[1]), HELD_OUT, max(args.pool_episodes // 6, 10), 1002,
                 given)
        jobs.add(("eval", "v1"), job_eval, base_root, "v1", args.report_seeds, str(evals / "v1.json"), given,
                 args.nominal_report_seeds)
        jobs.add(("eval", "idm"), job_eval, None, "idm", args.report_seeds, str(evals / "idm.json"), given,
                 args.nominal_report_seeds)
        for m in methods:
            for s in seeds:
                jobs.add(("loop", m, s), job_loop, str(base), str(work / "loops" / f"{m}-s{s}"), m, s, args.rounds,
                         args.takeovers, (args.gate_look_seeds, args.gate_max_seeds), given)
        sweeps = []
        while jobs:
            what, res = jobs.next_done()
            if what[0] == "loop":
                loops[(what[1], what[2])] = res
                say(f"loop {what[1]} seed {what[2]}: " + ", ".join(f"r{r['number']} {r['verdict']}" for r in res["rounds"])
                    + f" ({sum(sum(r['timings'].values()) for r in res['rounds']) / 60:.0f} min of rounds)")
                for r in res["rounds"]:
                    if r["candidate"]:
                        key = f"{what[1]}-s{what[2]}-{r['candidate'].split('@')[-1]}"
                        jobs.add(("eval", key), job_eval, str(Path(res["workdir"]) / "registry"), r["candidate"],
                                 args.report_seeds, str(evals / f"{key}.json"), given, args.nominal_report_seeds)
            elif what[0] == "pool":
                say(f"pool {res['families']}: {res['answered']} answered takeovers in {res['episodes']} episodes")
                if res["families"] == COLLECTED:
                    for b in budgets:
                        for m in ("dpo", "bc"):
                            jobs.add(("sweep", m, b), job_sweep, str(base), str(pool_wds[0]),
                                     str(work / "sweep" / f"{m}-{b}"), m, b, args.report_seeds, None, None, (),
                                     given)
                        for g in grid:
                            g_method, g_sets = GRID[g]
                            jobs.add(("sweep", g, b), job_sweep, str(base), str(pool_wds[0]),
                                     str(work / "sweep" / f"{g}-{b}"), g_method, b, args.report_seeds, None, g,
                                     tuple(g_sets), given)
            elif what[0] == "eval" and what[1] == "idm":
                say(f"eval idm: {sum(r['success'] for r in res['rows'])}/{len(res['rows'])}")
                jobs.add(("oracle",), job_oracle, str(evals / "idm.json"), str(evals / "oracle.json"))
            elif what[0] == "sweep":
                sweeps.append(res)
                say(f"sweep {what[1]} at {what[2]}: {res['version']} ({res['steps']} steps)")
                both = {s["method"]: s for s in sweeps if s["budget"] == res["budget"]}
                if what[1] in ("dpo", "bc") and "dpo" in both and "bc" in both and both["dpo"]["steps"]:
                    epochs = equal_steps_epochs(both["dpo"], both["bc"])
                    jobs.add(("sweep", EQUAL_STEPS, what[2]), job_sweep, str(base), str(pool_wds[0]),
                             str(work / "sweep" / f"{EQUAL_STEPS}-{what[2]}"), "dpo", what[2], args.report_seeds,
                             epochs, EQUAL_STEPS, (), given)
            else:
                say(f"{what[0]} {what[1] if len(what) > 1 else ''}: {len(res['rows'])} episodes in "
                    f"{res['wall_s']:.0f} s")

    def load_eval(key: str) -> dict:
        return json.loads((evals / f"{key}.json").read_text())

    prestage = group_stats([load_eval("v1")])
    command = ("python benchmarks/efficacy.py"  # what decides the results (not the cache or the output folder)
               + "".join(f" --{k.replace('_', '-')} {v if v != '' else chr(34) * 2}" for k, v in vars(args).items()
                         if k not in ("work", "out", "jobs", "set") and v != ap.get_default(k))
               + "".join(f" --set {item}" for item in given))
    doc: dict = {"command": command, "machine": _machine(),
                 "args": {"rounds": args.rounds, "takeovers": args.takeovers, "seeds": seeds,
                          "report_seeds": args.report_seeds, "nominal_report_seeds": args.nominal_report_seeds,
                          "budgets": budgets,
                          "gate_seeds": [args.gate_look_seeds, args.gate_max_seeds], "sets": list(given)},
                 "groups": GROUPS, "prestage": prestage,
                 "references": {"idm": group_stats([load_eval("idm")]), "oracle": group_stats([load_eval("oracle")])},
                 "methods": {}}
    checkpoints = {"v1 (pre-stage)": (base_root, "v1")}
    for m in methods:
        runs = [loops[(m, s)] for s in seeds]
        rounds_out = [{"round": 0, "champion": prestage, "candidate": None, "verdicts": [], "takeover_rate": None}]
        rates = [takeover_rates(Path(r["workdir"])) for r in runs]
        for n in range(1, args.rounds + 1):
            champs, cands, verdicts = [], [], []
            for run in runs:
                rs = {r["number"]: r for r in run["rounds"]}
                r = rs.get(n)
                if r is None:
                    continue
                verdicts.append(r["verdict"] or "-")
                champ = r["promoted"] and r["candidate"] or r["champion"]
                key = lambda label: "v1" if label.endswith("@v1") else f"{m}-s{run['seed']}-{label.split('@')[-1]}"  # noqa: E731
                champs.append(load_eval(key(champ)))
                if r["candidate"]:
                    cands.append(load_eval(key(r["candidate"])))
                    if n == args.rounds:
                        checkpoints[f"{m} s{run['seed']} round {n}"] = (str(Path(run["workdir"]) / "registry"),
                                                                        r["candidate"])
            rate = [x[n] for x in rates if n in x]
            rounds_out.append({"round": n, "champion": group_stats(champs),
                               "candidate": group_stats(cands) if cands else None, "verdicts": verdicts,
                               "takeover_rate": sum(rate) / len(rate) if rate else None})
        doc["methods"][m] = {
            "rounds": rounds_out,
            "takeovers": sum(len(r["takeovers"]) for run in runs for r in run["rounds"]),
            "promotions": sum(bool(r["promoted"]) for run in runs for r in run["rounds"]),
            "wall_s": sum(sum(r["timings"].values()) for run in runs for r in run["rounds"]),  # from the records
            "phase_s": {ph: sum(r["timings"].get(ph, 0.0) for run in runs for r in run["rounds"])
                        for ph in ("collect", "learn", "gate")},
            "loops": [{"seed": run["seed"], "rounds": [{k: r[k] for k in ("number", "champion", "candidate", "verdict",
                                                                           "promoted", "families", "timings")}
                                                        for r in run["rounds"]]} for run in runs]}
    doc["sweep"] = [{**s, "eval": f"sweep/{s['method']}-{s['budget']}/eval.json",
                     "stats": group_stats([json.loads((work / "sweep" / f"{s['method']}-{s['budget']}" / "eval.json")
                                                      .read_text())])}
                    for s in sorted(sweeps, key=lambda s: (s["method"], s["budget"]))]
    say("open loop: the pool's takeover states")
    doc["open_loop"] = open_loop([p for p in pool_wds if (p / "pool.done").is_file()], checkpoints)
    doc["wall_s"] = time.time() - t0
    doc["compute_s"] = {
        "the loops' rounds": sum(res["wall_s"] for res in doc["methods"].values()),
        "report evaluations": sum(json.loads(f.read_text()).get("wall_s", 0.0) for f in evals.glob("*.json")),
        "budget sweep (rounds and their evaluations)": sum(s["wall_s"] + s.get("eval_wall_s", 0.0) for s in sweeps)}
    doc["targets"] = targets(doc)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc["plots"] = plot(doc, out)
    write_report(doc, out)
    say(f"wrote {out}.md, {out}.json and {', '.join(doc['plots'])}")
    print(Path(str(out) + ".md").read_text())


def _machine() -> str:
    """The machine, as the reports name it: cores, the CPU model, Python. The CPU is named because
    the same pre-stage weights gave other closed-loop tables in reports that did not name theirs."""
    import os
    import platform

    cpu = ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        pass
    return f"{os.cpu_count()} cores, {platform.machine()}{f' ({cpu})' if cpu else ''}, Python {platform.python_version()}"


if __name__ == "__main__":
    main()

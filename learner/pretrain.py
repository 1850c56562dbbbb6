"""The pre-stage: behaviour cloning of the ``idm`` demonstrator on nominal traffic, with DAgger
rounds, published as the first version (the paper's SFT stage).

1. The demonstrator drives ``demo_episodes`` episodes on the nominal families' collection
   seeds (in ``processes`` processes); every state is labelled with its meta-action.
2. The network is fitted by cross-entropy on the frame-history observation (full fine-tuning;
   the network is small enough that adapters would save nothing).
3. ``dagger_rounds`` times: the clone drives fresh collection seeds, the demonstrator labels
   the states it visits (its own action executed at rate 0.5^round), the labelled states join
   the data and the fit continues.
4. The loss on held-out demonstration episodes and the success per family on gate seeds are
   measured; the version is published with lineage (producer ``pretrain``, the data
   manifest) and becomes ``champion`` when the registry has none.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict import TensorDict

from corevla.config import CorevlaConfig
from corevla.episode.evaluate import PolicyRef, evaluate, gate_tasks, success_table
from corevla.errors import CorevlaError
from corevla.policy.checkpoint import weights_bytes
from corevla.policy.network import PolicySpec, build_policy
from corevla.registry_api import AliasConflictError, Registry, VersionDraft, code_version
from corevla.scenarios import ScenarioSuite
from corevla.scenarios.suite import FamilyKind
from learner.data import save_dataset
from learner.demos import collect, nominal_tasks
from learner.train import bc_eval, check_device, fit_bc

log = logging.getLogger(__name__)

Say = Callable[[str], None]
ProgressFn = Callable[[str, int, int], None]  # (phase, done, total)


def demos_dir(cfg: CorevlaConfig) -> Path:
    """Where the pre-stage keeps its demonstrations (the learner's retention set comes from there)."""
    return Path(cfg.run.workdir) / "learner" / "demos"


def save_demos(cfg: CorevlaConfig, demos: TensorDict, summaries: list[dict], families) -> None:
    """Keep idm demonstrations on the nominal ``families``' collection seeds in :func:`demos_dir`."""
    save_dataset(demos_dir(cfg), demos, {"kind": "demonstrations", "demonstrator": "idm", "episodes": summaries,
                                         "families": [f.name for f in families], "seed_set": "collection"})


def observation_spec(suite: ScenarioSuite) -> PolicySpec:
    """The policy spec that fits the suite's observation (every family must share it)."""
    configs = {}
    for fam in suite:
        obs = fam.env_class.default_config()["observation"]
        configs[fam.name] = {k: obs[k] for k in sorted(obs)}
    distinct = {tuple(sorted(c.items())) for c in configs.values()}
    if len(distinct) != 1:
        raise CorevlaError("the scenario families observe differently, one policy cannot drive them all: "
                           + "; ".join(f"{k}: {v}" for k, v in configs.items()))
    obs = next(iter(configs.values()))
    return PolicySpec(frames=int(obs["frames"]), vehicles=int(obs["vehicles"]), observation=obs)


def check_spec(spec: PolicySpec, suite: ScenarioSuite) -> None:
    """A clear error when a policy's spec does not fit the suite's observation."""
    want = observation_spec(suite)
    problems = []
    if spec.obs_shape != want.obs_shape:
        problems.append(f"observation shape (frames, vehicles, features) {spec.obs_shape}, the scenarios give "
                        f"{want.obs_shape}")
    if spec.observation and spec.observation != want.observation:
        problems.append(f"observation config {spec.observation}, the scenarios use {want.observation}")
    if problems:
        raise CorevlaError("the policy spec does not match the observation config: " + "; ".join(problems))


def run_pretrain(cfg: CorevlaConfig, registry: Registry, *, episodes: int | None = None, device: str | None = None,
                 say: Say | None = None, progress: ProgressFn | None = None) -> dict[str, Any]:
    """Collect, clone, DAgger, measure, publish. Returns the summary ``corevla pretrain`` prints."""
    say = say or log.info
    lc = cfg.learner
    device = device or lc.device
    check_device(device)  # before any collection
    episodes = int(episodes if episodes is not None else lc.demo_episodes)
    if episodes < 2:
        raise CorevlaError(f"--episodes {episodes}: the pre-stage needs at least 2 demonstration episodes")
    suite = ScenarioSuite.default(cfg.scenarios.extra)
    nominal = suite.by_kind(FamilyKind.NOMINAL)
    if not nominal:
        raise CorevlaError("the scenario suite has no nominal family to demonstrate on")
    spec = observation_spec(suite)
    t_start = time.perf_counter()

    def phase(name):
        return (lambda d, t: progress(name, d, t)) if progress else None

    tasks = nominal_tasks(nominal, episodes)
    n_hold = max(1, math.ceil(lc.holdout * episodes)) if lc.holdout > 0 else 0
    say(f"collecting {episodes} idm demonstrations on {', '.join(f.name for f in nominal)} "
        f"({lc.processes} processes; {n_hold} held out)")
    t0 = time.perf_counter()
    demos, summaries = collect(tasks, processes=lc.processes, extra_families=cfg.scenarios.extra,
                               progress=phase("demonstrations"))
    collect_s = time.perf_counter() - t0
    hold_mask = demos["episode"] >= episodes - n_hold
    train, holdout = demos[~hold_mask], demos[hold_mask]
    say(f"{demos.batch_size[0]} demonstration states in {collect_s:.0f} s; fitting the clone")
    net = build_policy(spec, seed=lc.seed)
    before = bc_eval(net, holdout, device) if n_hold else {}
    t0 = time.perf_counter()
    history = fit_bc(net, train, epochs=lc.pretrain_epochs, lr=lc.pretrain_lr, batch_size=lc.batch_size,
                     seed=lc.seed, device=device, holdout=holdout if n_hold else None)
    dagger = []
    offset = math.ceil(episodes / len(nominal))
    for r in range(1, lc.dagger_rounds + 1):
        beta = 0.5 ** r
        say(f"DAgger round {r}/{lc.dagger_rounds}: the clone drives {lc.dagger_episodes} episodes, idm labels "
            f"(its own action executed at rate {beta:.2f})")
        driver = PolicyRef.of_network(net.cpu(), f"pretrain-dagger-{r}")
        d_tasks = nominal_tasks(nominal, lc.dagger_episodes, offset=offset)
        offset += math.ceil(lc.dagger_episodes / len(nominal))
        td, d_sum = collect(d_tasks, driver=driver, beta=beta, coin_seed=lc.seed + r, processes=lc.processes,
                            extra_families=cfg.scenarios.extra, progress=phase(f"dagger {r}"))
        td["episode"] = td["episode"] + 10_000 * r
        train = torch.cat([train, td])
        history += fit_bc(net, train, epochs=lc.pretrain_epochs, lr=lc.pretrain_lr, batch_size=lc.batch_size,
                          seed=lc.seed + r, device=device, holdout=holdout if n_hold else None)
        dagger.append({"round": r, "beta": beta, "episodes": len(d_tasks), "states": int(td.batch_size[0]),
                       "clone_success": sum(s["success"] for s in d_sum) / len(d_sum)})
    fit_s = time.perf_counter() - t0
    net = net.cpu().eval()
    after = bc_eval(net, holdout) if n_hold else {}
    table: dict = {}
    eval_s = 0.0
    if lc.eval_seeds > 0:
        say(f"measuring the clone on {lc.eval_seeds} gate seeds of each of {len(suite.names())} families")
        t0 = time.perf_counter()
        results = evaluate(PolicyRef.of_network(net, "pretrain-candidate"), gate_tasks(suite, lc.eval_seeds),
                           processes=lc.processes, extra_families=cfg.scenarios.extra,
                           detectors=cfg.detectors.model_dump(mode="json"), progress=phase("evaluation"))
        eval_s = time.perf_counter() - t0
        table = success_table(results)
    kinds = {f.name: f.kind.value for f in suite}
    nominal_rate = _pooled(table, [n for n, k in kinds.items() if k == "nominal"])
    longtail_rate = _pooled(table, [n for n, k in kinds.items() if k == "long-tail"])
    save_demos(cfg, demos, summaries, nominal)
    metrics = {"holdout_loss_before": before.get("loss"), "holdout_loss": after.get("loss"),
               "holdout_accuracy": after.get("accuracy"), "nominal_success": nominal_rate,
               "longtail_success": longtail_rate,
               **{f"success/{k}": v["rate"] for k, v in table.items()}}
    metrics = {k: v for k, v in metrics.items() if v is not None}
    hyper = {"epochs": lc.pretrain_epochs, "lr": lc.pretrain_lr, "batch_size": lc.batch_size, "seed": lc.seed,
             "dagger_rounds": lc.dagger_rounds, "dagger_episodes": lc.dagger_episodes, "device": device,
             "fine_tuning": "full"}
    manifest = {"demonstrations": {"demonstrator": "idm", "episodes": episodes, "held_out": n_hold,
                                   "states": int(demos.batch_size[0]), "families": [f.name for f in nominal],
                                   "seed_set": "collection", "tasks": [list(t) for t in tasks]},
                "dagger": dagger}
    draft = VersionDraft(name=cfg.registry.model, producer="pretrain", data_manifest=manifest, hyperparams=hyper,
                         metrics=metrics, config={"learner": lc.model_dump(mode="json")}, code_version=code_version(),
                         tags={"stage": "pretrain"})
    record = registry.publish(weights_bytes(net), spec.model_dump(mode="json"), draft)
    champion = None
    key = f"{cfg.registry.model}@champion"
    if key not in registry.aliases(cfg.registry.model):
        try:
            registry.set_alias("champion", record.label, expect="none", by="pretrain",
                               why="first version: the pre-stage clone")
            champion = record.label
        except AliasConflictError:  # someone set it meanwhile: leave theirs
            pass
    return {"version": record.label, "champion": champion or registry.aliases(cfg.registry.model).get(key),
            "metrics": metrics, "success": table, "dagger": dagger, "history": history[-1] if history else {},
            "states": int(demos.batch_size[0]) + sum(d["states"] for d in dagger),
            "timings": {"collect_s": collect_s, "fit_s": fit_s, "eval_s": eval_s,
                        "total_s": time.perf_counter() - t_start}}


def _pooled(table: dict, names: list[str]) -> float | None:
    rows = [table[n] for n in names if n in table]
    if not rows:
        return None
    return sum(r["successes"] for r in rows) / sum(r["episodes"] for r in rows)

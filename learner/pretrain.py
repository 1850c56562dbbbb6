"""The pre-stage: behaviour cloning of a demonstrator (``learner.pretrain_expert``: ``idm`` by
default, or the lookahead oracle) on nominal traffic, with DAgger rounds, published as the first
version (the paper's SFT stage).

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

:func:`run_pretrain` runs the steps in order, each a function with a typed result:
:func:`plan_pretrain` (:class:`PretrainPlan`), :func:`collect_demonstrations`
(:class:`Demonstrations`), :func:`fit_pretrain` (:class:`PretrainFit`), :func:`measure_pretrain`
(:class:`PretrainMeasure`) and :func:`publish_pretrain` (:class:`PretrainPublication`); it returns
a :class:`PretrainResult`.
"""

from __future__ import annotations

import logging
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict import TensorDict

from corevla.config import CorevlaConfig
from corevla.episode.evaluate import PolicyRef, evaluate, gate_tasks, success_table
from corevla.errors import BadInputError, CorevlaError
from corevla import numerics
from corevla.policy.checkpoint import weights_bytes
from corevla.policy.network import PolicySpec, build_policy, observation_spec
from corevla.registry_api import AliasConflictError, Registry, VersionDraft, code_version
from corevla.scenarios import ScenarioSuite
from corevla.scenarios.suite import FamilyKind, ScenarioFamily
from corevla.curves import CURVES_DIR, Curves
from learner.data import save_dataset
from learner.demos import collect, nominal_tasks
from learner.train import bc_eval, check_device, fit_bc

log = logging.getLogger(__name__)

Say = Callable[[str], None]
ProgressFn = Callable[[str, int, int], None]  # (phase, done, total)


def demos_dir(cfg: CorevlaConfig) -> Path:
    """Where the pre-stage keeps its demonstrations (the learner's retention set comes from there)."""
    return Path(cfg.run.workdir) / "learner" / "demos"


def save_demos(cfg: CorevlaConfig, demos: TensorDict, summaries: list[dict], families,
               demonstrator: str = "idm") -> None:
    """Keep demonstrations on the nominal ``families``' collection seeds in :func:`demos_dir`."""
    save_dataset(demos_dir(cfg), demos, {"kind": "demonstrations", "demonstrator": demonstrator, "episodes": summaries,
                                         "families": [f.name for f in families], "seed_set": "collection"})


@dataclass(frozen=True)
class PretrainPlan:
    """What the pre-stage will do, checked before any collection (:func:`plan_pretrain`)."""

    suite: ScenarioSuite
    nominal: list[ScenarioFamily]  # the families the demonstrator drives
    spec: PolicySpec  # the clone's network, fitted to the suite's observation
    tasks: list[tuple[str, int]]  # (family, collection seed) of each demonstration episode
    episodes: int
    held_out: int  # the last this many episodes are held out to measure the loss
    device: str  # torch device of the fits


@dataclass(frozen=True)
class Demonstrations:
    """The idm demonstrations (:func:`collect_demonstrations`), split by episode."""

    demos: TensorDict  # every labelled state (what :func:`save_demos` keeps)
    summaries: list[dict]  # one per episode
    train: TensorDict  # the states of the first ``episodes - held_out`` episodes
    holdout: TensorDict  # the rest
    collect_s: float  # [s] wall time of the collection

    @property
    def states(self) -> int:
        return int(self.demos.batch_size[0])


@dataclass(frozen=True)
class PretrainFit:
    """The clone after behaviour cloning and the DAgger rounds (:func:`fit_pretrain`)."""

    net: torch.nn.Module  # on the CPU, in eval mode
    holdout_before: dict[str, float]  # bc_eval of the initial weights on the held-out states ({} when none)
    history: list[dict]  # one row per epoch, every fit in order
    dagger: list[dict]  # per DAgger round: round, beta, episodes, states, clone_success
    fit_s: float  # [s] wall time of the fits and the DAgger collections


@dataclass(frozen=True)
class PretrainMeasure:
    """The clone measured (:func:`measure_pretrain`): held-out loss and success on gate seeds."""

    holdout: dict[str, float]  # bc_eval on the held-out states after training ({} when none)
    success: dict  # family -> success_table row ({} when eval_seeds is 0)
    metrics: dict[str, float]  # what the version is published with
    eval_s: float  # [s] wall time of the evaluation


@dataclass(frozen=True)
class PretrainPublication:
    """The published version (:func:`publish_pretrain`)."""

    version: str  # its label, e.g. policy@v1
    champion: str | None  # the champion alias after publishing (this version when it had none)


@dataclass(frozen=True)
class PretrainResult:
    """What ``corevla pretrain`` reports (:func:`run_pretrain`); :meth:`to_json` is the printed summary."""

    version: str
    champion: str | None
    metrics: dict[str, float]
    success: dict
    dagger: list[dict]
    history: dict  # the last epoch's row ({} when none)
    states: int  # labelled states: demonstrations + DAgger
    collect_s: float  # [s]
    fit_s: float  # [s]
    eval_s: float  # [s]
    total_s: float  # [s]

    def to_json(self) -> dict[str, Any]:
        return {"version": self.version, "champion": self.champion, "metrics": self.metrics, "success": self.success,
                "dagger": self.dagger, "history": self.history, "states": self.states,
                "timings": {"collect_s": self.collect_s, "fit_s": self.fit_s, "eval_s": self.eval_s,
                            "total_s": self.total_s}}


def _phase(progress: ProgressFn | None, name: str):
    return (lambda d, t: progress(name, d, t)) if progress else None


def plan_pretrain(cfg: CorevlaConfig, *, episodes: int | None = None, device: str | None = None) -> PretrainPlan:
    """Check the device and the episode count, and lay out the demonstration episodes.

    Raises:
        BadInputError: no such torch device on this machine (before anything is collected).
        CorevlaError: fewer than 2 episodes, no nominal family, or families that observe differently.
    """
    lc = cfg.learner
    device = device or lc.device
    check_device(device)  # before any collection
    episodes = int(episodes if episodes is not None else lc.demo_episodes)
    if episodes < 2:
        raise BadInputError(f"--episodes {episodes}: the pre-stage needs at least 2 demonstration episodes")
    suite = ScenarioSuite.default(cfg.scenarios.extra)
    nominal = suite.by_kind(FamilyKind.NOMINAL)
    if not nominal:
        raise CorevlaError("the scenario suite has no nominal family to demonstrate on")
    spec = observation_spec(suite)
    tasks = nominal_tasks(nominal, episodes)
    n_hold = max(1, math.ceil(lc.holdout * episodes)) if lc.holdout > 0 else 0
    return PretrainPlan(suite=suite, nominal=nominal, spec=spec, tasks=tasks, episodes=episodes, held_out=n_hold,
                        device=device)


def collect_demonstrations(cfg: CorevlaConfig, plan: PretrainPlan, *, say: Say,
                           progress: ProgressFn | None = None) -> Demonstrations:
    """The demonstrator (``learner.pretrain_expert``) drives the plan's episodes (in
    ``learner.processes`` processes)."""
    lc = cfg.learner
    say(f"collecting {plan.episodes} {lc.pretrain_expert} demonstrations on {', '.join(f.name for f in plan.nominal)} "
        f"({lc.processes} processes; {plan.held_out} held out)")
    t0 = time.perf_counter()
    demos, summaries = collect(plan.tasks, processes=lc.processes, extra_families=cfg.scenarios.extra,
                               progress=_phase(progress, "demonstrations"), expert=lc.pretrain_expert)
    collect_s = time.perf_counter() - t0
    hold_mask = demos["episode"] >= plan.episodes - plan.held_out
    return Demonstrations(demos=demos, summaries=summaries, train=demos[~hold_mask], holdout=demos[hold_mask],
                          collect_s=collect_s)


def curves_dir(cfg: CorevlaConfig) -> Path:
    """Where the pre-stage's training curves go (:mod:`corevla.curves`)."""
    return Path(cfg.run.workdir) / "learner" / "pretrain" / CURVES_DIR


def fit_pretrain(cfg: CorevlaConfig, plan: PretrainPlan, demos: Demonstrations, *, say: Say,
                 progress: ProgressFn | None = None) -> PretrainFit:
    """Behaviour cloning on the demonstrations, then ``learner.dagger_rounds`` DAgger rounds: the
    clone drives fresh collection seeds, the demonstrator labels the states (its own action
    executed at rate 0.5^round), and the fit continues on the aggregate."""
    lc = cfg.learner
    device, n_hold, nominal = plan.device, plan.held_out, plan.nominal
    holdout = demos.holdout
    say(f"{demos.states} demonstration states in {demos.collect_s:.0f} s; fitting the clone")
    net = build_policy(plan.spec, seed=lc.seed)
    before = bc_eval(net, holdout, device) if n_hold else {}
    t0 = time.perf_counter()
    train = demos.train
    folder = curves_dir(cfg)
    shutil.rmtree(folder, ignore_errors=True)  # a rerun's curves start afresh
    curves = Curves(folder, "bc", lc.curves)
    history = fit_bc(net, train, epochs=lc.pretrain_epochs, lr=lc.pretrain_lr, batch_size=lc.batch_size,
                     seed=lc.seed, device=device, holdout=holdout if n_hold else None, on_step=curves)
    curves.close()
    dagger = []
    offset = math.ceil(plan.episodes / len(nominal))
    for r in range(1, lc.dagger_rounds + 1):
        beta = 0.5 ** r
        say(f"DAgger round {r}/{lc.dagger_rounds}: the clone drives {lc.dagger_episodes} episodes, {lc.pretrain_expert} labels "
            f"(its own action executed at rate {beta:.2f})")
        driver = PolicyRef.of_network(net.cpu(), f"pretrain-dagger-{r}")
        d_tasks = nominal_tasks(nominal, lc.dagger_episodes, offset=offset)
        offset += math.ceil(lc.dagger_episodes / len(nominal))
        td, d_sum = collect(d_tasks, driver=driver, beta=beta, coin_seed=lc.seed + r, processes=lc.processes,
                            extra_families=cfg.scenarios.extra, progress=_phase(progress, f"dagger {r}"),
                            expert=lc.pretrain_expert)
        td["episode"] = td["episode"] + 10_000 * r
        train = torch.cat([train, td])
        curves = Curves(folder, f"dagger-{r}", lc.curves)
        history += fit_bc(net, train, epochs=lc.pretrain_epochs, lr=lc.pretrain_lr, batch_size=lc.batch_size,
                          seed=lc.seed + r, device=device, holdout=holdout if n_hold else None, on_step=curves)
        curves.close()
        dagger.append({"round": r, "beta": beta, "episodes": len(d_tasks), "states": int(td.batch_size[0]),
                       "clone_success": sum(s["success"] for s in d_sum) / len(d_sum)})
    fit_s = time.perf_counter() - t0
    return PretrainFit(net=net.cpu().eval(), holdout_before=before, history=history, dagger=dagger, fit_s=fit_s)


def measure_pretrain(cfg: CorevlaConfig, plan: PretrainPlan, demos: Demonstrations, fit: PretrainFit, *, say: Say,
                     progress: ProgressFn | None = None) -> PretrainMeasure:
    """The held-out loss after training and the success per family on ``learner.eval_seeds`` gate
    seeds (pooled into nominal and long-tail rates)."""
    lc = cfg.learner
    suite, net = plan.suite, fit.net
    after = bc_eval(net, demos.holdout) if plan.held_out else {}
    table: dict = {}
    eval_s = 0.0
    if lc.eval_seeds > 0:
        say(f"measuring the clone on {lc.eval_seeds} gate seeds of each of {len(suite.names())} families")
        t0 = time.perf_counter()
        results = evaluate(PolicyRef.of_network(net, "pretrain-candidate"), gate_tasks(suite, lc.eval_seeds),
                           processes=lc.processes, extra_families=cfg.scenarios.extra,
                           detectors=cfg.detectors.model_dump(mode="json"), progress=_phase(progress, "evaluation"))
        eval_s = time.perf_counter() - t0
        table = success_table(results)
    kinds = {f.name: f.kind.value for f in suite}
    nominal_rate = _pooled(table, [n for n, k in kinds.items() if k == "nominal"])
    longtail_rate = _pooled(table, [n for n, k in kinds.items() if k == "long-tail"])
    before = fit.holdout_before
    metrics = {"holdout_loss_before": before.get("loss"), "holdout_loss": after.get("loss"),
               "holdout_accuracy": after.get("accuracy"), "nominal_success": nominal_rate,
               "longtail_success": longtail_rate,
               **{f"success/{k}": v["rate"] for k, v in table.items()}}
    metrics = {k: v for k, v in metrics.items() if v is not None}
    return PretrainMeasure(holdout=after, success=table, metrics=metrics, eval_s=eval_s)


def publish_pretrain(cfg: CorevlaConfig, registry: Registry, plan: PretrainPlan, demos: Demonstrations,
                     fit: PretrainFit, measure: PretrainMeasure, *, set_champion: bool = True) -> PretrainPublication:
    """Keep the demonstrations (:func:`save_demos`), publish the clone with lineage (producer
    ``pretrain``, the data manifest) and, with ``set_champion``, make it ``champion`` when the
    registry has none (the learner role leaves that to the controller: only it moves ``champion``)."""
    lc = cfg.learner
    save_demos(cfg, demos.demos, demos.summaries, plan.nominal, lc.pretrain_expert)
    hyper = {"epochs": lc.pretrain_epochs, "lr": lc.pretrain_lr, "batch_size": lc.batch_size, "seed": lc.seed,
             "dagger_rounds": lc.dagger_rounds, "dagger_episodes": lc.dagger_episodes, "device": plan.device,
             "fine_tuning": "full", **numerics.record(lc.threads)}
    manifest = {"demonstrations": {"demonstrator": lc.pretrain_expert, "episodes": plan.episodes, "held_out": plan.held_out,
                                   "states": demos.states, "families": [f.name for f in plan.nominal],
                                   "seed_set": "collection", "tasks": [list(t) for t in plan.tasks]},
                "dagger": fit.dagger}
    draft = VersionDraft(name=cfg.registry.model, producer="pretrain", data_manifest=manifest, hyperparams=hyper,
                         metrics=measure.metrics, config={"learner": lc.model_dump(mode="json")},
                         code_version=code_version(), tags={"stage": "pretrain"})
    record = registry.publish(weights_bytes(fit.net), plan.spec.model_dump(mode="json"), draft)
    champion = None
    key = f"{cfg.registry.model}@champion"
    if set_champion and key not in registry.aliases(cfg.registry.model):
        try:
            registry.set_alias("champion", record.label, expect="none", by="pretrain",
                               why="first version: the pre-stage clone")
            champion = record.label
        except AliasConflictError:  # someone set it meanwhile: leave theirs
            pass
    return PretrainPublication(version=record.label,
                               champion=champion or registry.aliases(cfg.registry.model).get(key))


def run_pretrain(cfg: CorevlaConfig, registry: Registry, *, episodes: int | None = None, device: str | None = None,
                 say: Say | None = None, progress: ProgressFn | None = None,
                 set_champion: bool = True) -> PretrainResult:
    """Plan, collect, clone + DAgger, measure, publish. Returns what ``corevla pretrain`` prints
    (:meth:`PretrainResult.to_json`).

    Deterministic for a config: the same demonstrations, weights and success table on every
    x86-64 machine (the AVX2 kernels, ``learner.threads`` threads: :mod:`corevla.numerics`).
    """
    say = say or log.info
    plan = plan_pretrain(cfg, episodes=episodes, device=device)
    t_start = time.perf_counter()
    with numerics.fit_threads(cfg.learner.threads):
        demos = collect_demonstrations(cfg, plan, say=say, progress=progress)
        fit = fit_pretrain(cfg, plan, demos, say=say, progress=progress)
        measure = measure_pretrain(cfg, plan, demos, fit, say=say, progress=progress)
    pub = publish_pretrain(cfg, registry, plan, demos, fit, measure, set_champion=set_champion)
    return PretrainResult(version=pub.version, champion=pub.champion, metrics=measure.metrics,
                          success=measure.success, dagger=fit.dagger, history=fit.history[-1] if fit.history else {},
                          states=demos.states + sum(d["states"] for d in fit.dagger), collect_s=demos.collect_s,
                          fit_s=fit.fit_s, eval_s=measure.eval_s, total_s=time.perf_counter() - t_start)


def _pooled(table: dict, names: list[str]) -> float | None:
    rows = [table[n] for n in names if n in table]
    if not rows:
        return None
    return sum(r["successes"] for r in rows) / sum(r["episodes"] for r in rows)

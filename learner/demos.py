"""Demonstrations for the pre-stage: the ``idm`` demonstrator's meta-actions on the states a
driver visits.

With no driver the demonstrator drives (behaviour cloning data). With a driver (the clone
being trained) the clone drives and the demonstrator labels every state it visits, with the
demonstrator's action executed instead at a rate ``beta`` (DAgger, Ross et al. 2011): the
clone learns what to do in the situations its own mistakes lead to.

The demonstrator is ``idm`` unless ``expert="oracle"`` (the lookahead oracle of
:mod:`corevla.search`, which the takeover workers drive): ``benchmarks/ceiling.py`` clones it on
the long-tail families to measure how far the policy network can go there.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from corevla.episode.evaluate import PolicyRef, Progress, run_pool, worker_state


EXPERTS = ("idm", "oracle")


def _expert(name: str):
    if name == "idm":
        from corevla.policy.builtin import IDMPolicy

        return IDMPolicy()
    if name == "oracle":
        from corevla.search import LookaheadPlanner

        return LookaheadPlanner()
    raise ValueError(f"demonstrator {name!r}: expected one of {', '.join(EXPERTS)}")


def _episode(task: tuple[str, int, float, int, str, bool]) -> dict:
    family, seed, beta, coin_seed, expert_name, record_idm = task
    w = worker_state()
    fam = w["suite"].get(family)
    driver = w["policy"]
    expert = _expert(expert_name)
    expert.reset(seed)
    idm = _expert("idm") if record_idm else None
    if driver is not None:
        driver.reset(seed)
    coin = np.random.default_rng([int(coin_seed), int(seed)])
    env, obs = fam.make_env(seed)
    observations, labels, idm_labels = [], [], []
    done = False
    try:
        while not done:
            label = expert.act(obs, env).action
            observations.append(np.asarray(obs, dtype=np.float32))
            labels.append(int(label))
            if idm is not None:
                idm_labels.append(int(label) if expert_name == "idm" else int(idm.act(obs, env).action))
            action = label if driver is None or coin.random() < beta else driver.act(obs, env).action
            obs, _, terminated, truncated, _ = env.step(int(action))
            done = terminated or truncated
        success = bool(env.route_completed) and not env.vehicle.crashed
    finally:
        env.close()
    return {"family": family, "seed": int(seed), "obs": np.stack(observations), "labels": np.asarray(labels),
            "idm_labels": np.asarray(idm_labels, np.int64), "success": success}


def collect(tasks: Sequence[tuple[str, int]], *, driver: PolicyRef | None = None, beta: float = 1.0,
            coin_seed: int = 0, processes: int = 1, extra_families: Iterable[str] = (),
            progress: Progress | None = None, expert: str = "idm",
            record_idm: bool = False) -> tuple[TensorDict, list[dict]]:
    """Label the states of one episode per (family, seed) with the demonstrator's action
    (``expert``: ``idm`` or ``oracle``).

    Returns the states as a TensorDict (``observation`` (M, F, N, D) float32, ``action`` (M,)
    int64, ``episode`` (M,) index into ``tasks``, ``step`` (M,); with ``record_idm`` also
    ``idm_action`` (M,), what ``idm`` would do in the same state, which tells the states where
    the oracle intervenes) and one summary per episode (family, seed, steps, success of the
    driven episode).
    """
    _expert(expert)  # an unknown demonstrator is refused here, before any episode
    runs = run_pool(_episode, [(f, int(s), float(beta), int(coin_seed), expert, bool(record_idm)) for f, s in tasks],
                    policy=driver, processes=processes, extra_families=extra_families, progress=progress)
    obs = np.concatenate([r["obs"] for r in runs]) if runs else np.zeros((0, 1, 1, 1), np.float32)
    labels = np.concatenate([r["labels"] for r in runs]) if runs else np.zeros(0, np.int64)
    episode = np.concatenate([np.full(len(r["labels"]), i) for i, r in enumerate(runs)]) if runs else np.zeros(0)
    step = np.concatenate([np.arange(len(r["labels"])) for r in runs]) if runs else np.zeros(0)
    td = TensorDict({"observation": torch.from_numpy(obs), "action": torch.from_numpy(labels).long(),
                     "episode": torch.from_numpy(episode).long(), "step": torch.from_numpy(step).long()},
                    batch_size=[len(labels)])
    if record_idm:
        td["idm_action"] = torch.from_numpy(np.concatenate([r["idm_labels"] for r in runs]) if runs
                                            else np.zeros(0, np.int64)).long()
    summaries = [{"family": r["family"], "seed": r["seed"], "steps": int(len(r["labels"])), "success": r["success"]}
                 for r in runs]
    return td, summaries


def nominal_tasks(families: Sequence, episodes: int, offset: int = 0) -> list[tuple[str, int]]:
    """``episodes`` (family, seed) pairs from the collection seeds of ``families``, round robin,
    starting ``offset`` seeds into each family's set (so DAgger rounds see fresh seeds)."""
    out: list[tuple[str, int]] = []
    seeds = {f.name: list(f.seeds.collection) for f in families}
    k = 0
    while len(out) < episodes:
        f = families[k % len(families)]
        i = offset + k // len(families)
        if i >= len(seeds[f.name]):
            raise ValueError(f"family {f.name} has {len(seeds[f.name])} collection seeds; asked for seed #{i}")
        out.append((f.name, seeds[f.name][i]))
        k += 1
    return out

"""Closed-loop evaluation of a policy on many (family, seed) episodes, in parallel processes.

The pre-stage reports its success table with it, the learner's benchmarks measure rounds with
it, and the regression gate drives its paired episodes with it. A policy crosses the process
boundary as a :class:`PolicyRef` (a built-in name, or a network's spec and safetensors bytes),
never as a pickled module.

Example:
    >>> ref = PolicyRef.builtin("idm")
    >>> results = evaluate(ref, [("cut-in", s) for s in range(3)], processes=2)
    >>> success_table(results)["cut-in"]["rate"]
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import multiprocessing as mp
import os
import sys
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]  # (done, total)


@dataclass(frozen=True)
class PolicyRef:
    """A picklable description of a policy: ``name`` is a built-in (idm, constant, random), or
    ``"network"`` with the network's spec (a :class:`~corevla.policy.network.PolicySpec` dict)
    and its safetensors bytes."""

    name: str
    version: str = ""
    spec: dict | None = None
    weights: bytes | None = None
    faster: tuple[float, float] | None = None  # (probability, gap [m]): made worse on purpose (ForcedFaster;
    # the policy it builds says so in its version)

    def made_faster(self, probability: float, gap_m: float = 25.0) -> PolicyRef:
        """This policy made worse on purpose (:class:`corevla.policy.perturbed.ForcedFaster`)."""
        return dataclasses.replace(self, faster=(float(probability), float(gap_m)))

    @classmethod
    def builtin(cls, name: str) -> PolicyRef:
        from corevla.policy.builtin import BUILTIN_POLICIES

        if name not in BUILTIN_POLICIES:
            raise ValueError(f"unknown built-in policy {name!r}; expected one of {', '.join(BUILTIN_POLICIES)}")
        return cls(name=name, version=name)

    @classmethod
    def of_network(cls, net, version: str) -> PolicyRef:
        from corevla.policy.checkpoint import weights_bytes

        return cls(name="network", version=str(version), spec=net.spec.model_dump(mode="json"),
                   weights=weights_bytes(net))

    def build(self):
        """The policy object (in the calling process)."""
        if self.faster is not None:
            from corevla.policy.perturbed import ForcedFaster

            return ForcedFaster(dataclasses.replace(self, faster=None).build(), *self.faster)
        from corevla.policy.builtin import NetworkPolicy, make_policy

        if self.name != "network":
            return make_policy(self.name)
        from corevla.policy.checkpoint import net_from_bytes
        from corevla.policy.network import PolicySpec

        data = self.weights or b""
        net = net_from_bytes(PolicySpec.model_validate(self.spec), data, hashlib.sha256(data).hexdigest(),
                             where=f"policy {self.version}")
        return NetworkPolicy(net, self.version, f"network:{self.version}")


# -- a process pool whose workers hold one policy ---------------------------------------------
_WORKER: dict[str, Any] = {}


def die_with_parent() -> None:
    """Linux: have the kernel kill this process when the thread that spawned it ends, so a
    ``kill -9`` of a gate or a controller leaves no pool workers behind (``PR_SET_PDEATHSIG``).
    Elsewhere a no-op. A pool's workers are spawned by the thread that enters the pool and maps
    on it, which outlives them."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    parent = os.getppid()
    ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # 1: PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before the request took hold
        os._exit(1)


def _init_worker(ref: PolicyRef | dict[str, PolicyRef] | None, extra_families: tuple[str, ...],
                 detectors: dict | None, one_thread: bool = True) -> None:
    if one_thread:  # a spawned worker: one torch thread each, the pool is the parallelism
        die_with_parent()
        import torch

        torch.set_num_threads(1)
    from corevla.config import DetectorsSection
    from corevla.scenarios import ScenarioSuite

    if isinstance(ref, dict):  # an EpisodePool: every policy, by name
        _WORKER["policies"] = {name: r.build() for name, r in ref.items()}
        _WORKER["policy"] = None
    else:
        _WORKER["policy"] = ref.build() if ref is not None else None
    _WORKER["suite"] = ScenarioSuite.default(extra_families)
    _WORKER["detectors"] = DetectorsSection.model_validate(detectors or {})


def worker_state() -> dict[str, Any]:
    """Inside a pool worker: ``policy``, ``suite`` and ``detectors`` set up by the initializer."""
    return _WORKER


class WorkerPool:
    """Spawned worker processes that each build the policy (or the policies, by name), the
    scenario suite and the detectors once (:func:`worker_state`), kept alive across calls of
    :meth:`map`; with ``processes`` 1 everything runs in this process.
    """

    def __init__(self, policy: PolicyRef | dict[str, PolicyRef] | None, *, processes: int = os.cpu_count() or 1,
                 extra_families: Iterable[str] = (), detectors: dict | None = None) -> None:
        self.processes = max(1, int(processes))
        self.args = (policy, tuple(extra_families), detectors)
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self):
        if self.processes > 1:
            self._pool = ProcessPoolExecutor(max_workers=self.processes, mp_context=mp.get_context("spawn"),
                                             initializer=_init_worker, initargs=self.args)
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def map(self, fn: Callable, tasks: Sequence, progress: Progress | None = None) -> list:
        """``[fn(task) for task in tasks]`` on the workers, in task order."""
        tasks = list(tasks)
        out: list = [None] * len(tasks)
        if self._pool is None:
            saved = dict(_WORKER)
            try:
                _init_worker(*self.args, one_thread=False)
                for i, t in enumerate(tasks):
                    out[i] = fn(t)
                    if progress:
                        progress(i + 1, len(tasks))
            finally:
                _WORKER.clear()
                _WORKER.update(saved)
            return out
        futures = {self._pool.submit(fn, t): i for i, t in enumerate(tasks)}
        for done, fut in enumerate(as_completed(futures), 1):
            out[futures[fut]] = fut.result()
            if progress:
                progress(done, len(tasks))
        return out


#: the fewest tasks :func:`run_pool` spawns a worker for: a spawned worker takes seconds to start
#: (it imports torch and highway-env and builds the policy), more than a few short episodes take
TASKS_PER_WORKER = 4


def run_pool(fn: Callable, tasks: Sequence, *, policy: PolicyRef | None, processes: int,
             extra_families: Iterable[str] = (), detectors: dict | None = None,
             progress: Progress | None = None) -> list:
    """``[fn(task) for task in tasks]`` over up to ``processes`` spawned workers, in task order.

    Each worker builds ``policy``, the scenario suite and the detectors once
    (:func:`worker_state`). A worker is spawned for every :data:`TASKS_PER_WORKER` tasks at most,
    so with ``processes`` 1, or fewer tasks than that, everything runs in this process.
    """
    tasks = list(tasks)
    workers = min(processes, max(1, len(tasks) // TASKS_PER_WORKER))
    with WorkerPool(policy, processes=workers, extra_families=extra_families,
                    detectors=detectors) as pool:
        return pool.map(fn, tasks, progress)


# -- evaluation -------------------------------------------------------------------------------
def _episode(task: tuple) -> dict:
    """(family, seed), or (family, seed, config overrides): a seed's instance with some of its
    drawn parameters replaced (an importance-sampling draw)."""
    from corevla.episode.rollout import run_episode

    family, seed, *rest = task
    w = worker_state()
    res = run_episode(w["suite"].get(family), int(seed), w["policy"], w["detectors"],
                      config_overrides=rest[0] if rest else None)
    return {"family": family, "seed": int(seed), "success": bool(res.success),
            "failure_reason": res.failure_reason.value if res.failure_reason else None,
            "steps": int(res.steps), "digest": res.digest, "flagged": res.failure_report is not None,
            "metrics": res.metrics}


def _named_episode(task: tuple[str, str, int]) -> dict:
    from corevla.episode.rollout import run_episode

    name, family, seed = task
    w = worker_state()
    res = run_episode(w["suite"].get(family), int(seed), w["policies"][name], w["detectors"])
    return {"policy": name, "family": family, "seed": int(seed), "success": bool(res.success),
            "failure_reason": res.failure_reason.value if res.failure_reason else None,
            "steps": int(res.steps), "digest": res.digest, "flagged": res.failure_report is not None,
            "metrics": res.metrics}


class EpisodePool(WorkerPool):
    """A :class:`WorkerPool` whose workers hold several policies by name and drive episodes of any
    of them (the gate's candidate and baseline, one batch per look).

    Example:
        >>> with EpisodePool({"a": PolicyRef.builtin("idm"), "b": PolicyRef.builtin("constant")}, processes=2) as pool:
        ...     rows = pool.run([("a", "cut-in", 3), ("b", "cut-in", 3)])          # doctest: +SKIP
    """

    def __init__(self, policies: dict[str, PolicyRef], *, processes: int = os.cpu_count() or 1,
                 extra_families: Iterable[str] = (), detectors: dict | None = None) -> None:
        super().__init__(dict(policies), processes=processes, extra_families=extra_families, detectors=detectors)

    def run(self, tasks: Sequence[tuple[str, str, int]], progress: Progress | None = None) -> list[dict]:
        """One result per (policy name, family, seed), in task order (see :func:`evaluate`), with ``policy``."""
        return self.map(_named_episode, tasks, progress)


def evaluate(policy: PolicyRef, tasks: Sequence[tuple[str, int]], *, processes: int = os.cpu_count() or 1,
             extra_families: Iterable[str] = (), detectors: dict | None = None,
             progress: Progress | None = None) -> list[dict]:
    """Drive ``policy`` on every (family, seed) of ``tasks``; one result dict per task, in order:
    family, seed, success, failure_reason, steps, digest, flagged, metrics."""
    return run_pool(_episode, tasks, policy=policy, processes=processes, extra_families=extra_families,
                    detectors=detectors, progress=progress)


def gate_tasks(families: Iterable, seeds: int) -> list[tuple[str, int]]:
    """The first ``seeds`` gate seeds of each family (ScenarioFamily objects)."""
    return [(f.name, int(s)) for f in families for s in list(f.seeds.gate)[:seeds]]


def success_table(results: Iterable[dict]) -> dict[str, dict]:
    """Per family: episodes, successes, rate and the failure reasons counted."""
    table: dict[str, dict] = {}
    for r in results:
        row = table.setdefault(r["family"], {"episodes": 0, "successes": 0, "failures": Counter()})
        row["episodes"] += 1
        row["successes"] += int(r["success"])
        if not r["success"]:
            row["failures"][r["failure_reason"] or "unknown"] += 1
    for row in table.values():
        row["rate"] = row["successes"] / row["episodes"]
        row["failures"] = dict(row["failures"])
    return table

"""The actor role: drive episodes in closed loop and hand on what they found.

The algorithm lives in :mod:`corevla.episode.rollout`; :class:`Actor` is the thin host around
it: choose the next (family, seed) from the configured mix, follow the policy (a registry
alias is re-resolved between episodes, so actors hot-swap to a newly promoted champion), run
the episode, hand the failure report to ``submit`` and the summary to ``publish``. What those
are is the wiring's business (:mod:`orchestrator.wiring`): over zenoh, ``submit`` spools and
sends the report to the queue service once and ``publish`` puts the summary on the bus; in the
serial mode they are the queue's store and the launcher's own list.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Callable

import numpy as np

from corevla.config import CorevlaConfig
from corevla.episode.rollout import EpisodeResult, run_episode
from corevla.episode.writer import RecordingWriter
from corevla.errors import ServiceUnavailable
from corevla.policy.builtin import REGISTRY_PREFIX, make_policy
from corevla.registry_api import Registry
from corevla.retry import retry
from corevla.scenarios.suite import ScenarioSuite
from corevla.schemas import EpisodeSummary, FailureReport

log = logging.getLogger(__name__)


class EpisodePlan:
    """Which (family, seed) an actor drives next: weighted families, seeds from one seed set.

    Deterministic for a given run seed and actor index, and different across actors.
    """

    def __init__(self, cfg: CorevlaConfig, suite: ScenarioSuite, actor_index: int) -> None:
        mix = cfg.scenarios.mix or {name: 1.0 for name in suite.names()}
        self.families = [suite.get(n) for n, w in mix.items() if w > 0]
        w = np.array([mix[f.name] for f in self.families], dtype=float)
        self.weights = w / w.sum()
        self.seed_set = cfg.actor.seed_set
        self.rng = np.random.default_rng([cfg.run.seed, actor_index])

    def next(self):
        fam = self.families[int(self.rng.choice(len(self.families), p=self.weights))]
        seeds = fam.seeds.of(self.seed_set)
        return fam, int(seeds[int(self.rng.integers(len(seeds)))])


def summary_of(res: EpisodeResult, sender: str) -> EpisodeSummary:
    return EpisodeSummary(episode_id=res.replay_key.episode_id, sender=sender, family=res.family, seed=res.seed,
                          policy_version=res.replay_key.policy_version, success=res.success,
                          failure_reason=res.failure_reason, flagged=res.failure_report is not None,
                          steps=res.steps, digest=res.digest, metrics=res.metrics,
                          mcap_path=str(res.mcap_path) if res.mcap_path else None, wall_s=res.wall_s)


class PolicySource:
    """The actor's policy: a fixed one, or a registry version that follows its alias.

    With ``actor.policy = registry:@champion`` the policy is loaded from ``registry`` (waiting
    up to ``wait_s`` for it to answer) and, between episodes, the reference is resolved again:
    when it names another version (the alias moved), that version is loaded.
    """

    def __init__(self, spec: str, registry: Registry | None = None, wait_s: float = 60.0) -> None:
        self.spec = spec
        self.registry = registry
        if not spec.startswith(REGISTRY_PREFIX):
            self.policy = make_policy(spec)
            return
        if registry is None:
            raise ValueError(f"actor.policy {spec!r} needs a registry")
        self.ref = spec[len(REGISTRY_PREFIX):]
        self.label = retry(lambda: registry.resolve(self.ref).label, on=(ServiceUnavailable,), max_wait_s=wait_s,
                           cap_s=1.0, what=f"resolving {spec}")
        self.policy = make_policy(REGISTRY_PREFIX + self.label, registry=registry)
        log.info("policy %s is %s", spec, self.policy.version)

    def current(self):
        """The policy for the next episode (reloaded when its reference names another version)."""
        if self.registry is None:
            return self.policy
        try:
            label = self.registry.resolve(self.ref).label
        except ServiceUnavailable as exc:  # keep driving the last one; the registry may come back
            log.warning("policy %s: the registry did not answer (%s); keeping %s", self.spec, exc, self.label)
            return self.policy
        if label != self.label:
            old = self.policy.version
            self.policy = make_policy(REGISTRY_PREFIX + label, registry=self.registry)
            self.label = label
            log.info("policy %s swapped: %s -> %s", self.spec, old, self.policy.version)
        return self.policy


class Actor:
    """Drive episodes and hand on what they found.

    Args:
        cfg: the run config (mix, seed set, detectors, recording, step cap).
        ident: the actor id (unique in the run; the sender of its reports).
        index: decorrelates its episode plan from the other actors'.
        policy: where its policy comes from.
        submit: called with every failure report (None: reports are only published).
        publish: called with every episode summary, and with a failure report when ``submit`` is None.
        writer: records through this writer process instead of in the actor's own process.
        heartbeat: beats after each episode (a :class:`~corevla.transport.Heartbeat`), closed with the actor.
        hold: asked before each episode; while it says True the actor waits (beating ``paused``).
        submitter: what ``submit`` hands reports to, when it keeps them until acknowledged (a
            :class:`~corevla.queue_client.SpoolingSubmitter`): flushed by :meth:`flush`, closed with the actor.
    """

    def __init__(self, cfg: CorevlaConfig, ident: str, index: int, policy: PolicySource, *,
                 submit: Callable[[FailureReport], object] | None,
                 publish: Callable[[EpisodeSummary | FailureReport], None],
                 writer: RecordingWriter | None = None, suite: ScenarioSuite | None = None,
                 heartbeat=None, submitter=None, hold: Callable[[], bool] | None = None) -> None:
        self.cfg, self.ident = cfg, ident
        self.suite = suite or ScenarioSuite.default(cfg.scenarios.extra)
        self.plan = EpisodePlan(cfg, self.suite, index)
        self.policy, self.submit, self.publish, self.writer = policy, submit, publish, writer
        self.heartbeat, self.submitter = heartbeat, submitter
        self.hold = hold  # true while the actor is to wait between episodes (the loop gates on its cores)
        self.record_dir = Path(cfg.run.workdir) / "episodes" / ident if cfg.actor.record else None
        self.done = 0
        self.live = None  # the live view of its episodes (corevla run --rerun: the first rerun.actors actors)
        if cfg.rerun.url and index < cfg.rerun.actors:
            from corevla.viz.live import LiveActor, open_stream

            self.live = LiveActor(open_stream(cfg), ident)

    def episode(self) -> EpisodeResult:
        """Drive the next episode of the plan; hand on its report (once) and its summary."""
        policy = self.policy.current()
        fam, seed = self.plan.next()
        res = run_episode(fam, seed, policy, self.cfg.detectors, record_dir=self.record_dir, sender=self.ident,
                          max_steps=self.cfg.actor.max_steps, writer=self.writer, live=self.live)
        self.done += 1
        if res.failure_report is not None:
            if self.submit is not None:
                self.submit(res.failure_report)
            else:
                self.publish(res.failure_report)
        self.publish(summary_of(res, self.ident))
        self.beat(state="running", policy=policy.version)
        log.info("%s: %s seed %d -> %s", self.ident, fam.name, seed, "success" if res.success else res.failure_reason)
        return res

    def run(self, episodes: int | None = None, stop=None) -> int:
        """Drive ``episodes`` episodes (forever when None, or until ``stop`` is set); returns how many."""
        self.beat(state="starting")
        while (episodes is None or self.done < episodes) and not (stop is not None and stop.is_set()):
            if self.hold is not None and self.hold():
                self.beat(state="paused")
                if stop is not None:
                    stop.wait(1.0)
                else:
                    time.sleep(1.0)
                continue
            self.episode()
        return self.done

    def beat(self, **progress) -> None:
        if self.heartbeat is not None:
            self.heartbeat.beat(episodes=self.done, **progress)

    def flush(self, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` for the reports still unacknowledged; returns how many are left."""
        left = self.submitter.flush(timeout_s) if self.submitter is not None else 0
        if left:
            log.warning("%s: %d failure report(s) not acknowledged by the queue yet; they stay in the spool "
                        "and are resubmitted at the next start", self.ident, left)
        return left

    def close(self) -> None:
        for part in (self.writer, self.submitter, self.heartbeat, self.hold):
            if part is not None and hasattr(part, "close"):
                part.close()

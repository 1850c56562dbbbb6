"""The actor role: a process that drives episodes and publishes what it found over zenoh.

The algorithm lives in :mod:`corevla.episode.rollout`; this is the thin shell around it: choose the
next (family, seed) from the configured mix, run it, publish the episode summary and any
failure report, beat a heartbeat, hold a liveliness token.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np

from corevla.episode.rollout import EpisodeResult, run_episode
from corevla.episode.writer import RecordingWriter
from corevla.config import CorevlaConfig
from corevla.policy.builtin import REGISTRY_PREFIX, make_policy
from corevla.scenarios.suite import ScenarioSuite
from corevla.schemas import EpisodeSummary, encode
from corevla.transport import Heartbeat, Keys, open_session, put_reliable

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
                          failure_reason=res.failure_reason, steps=res.steps, digest=res.digest,
                          metrics=res.metrics, mcap_path=str(res.mcap_path) if res.mcap_path else None,
                          wall_s=res.wall_s)


class PolicySource:
    """The actor's policy: a fixed one, or a registry version that follows its alias.

    With ``actor.policy = registry:@champion`` the policy is loaded from the registry
    service (waiting up to ``wait`` seconds for it to answer) and reloaded between episodes
    after every move of that alias, so actors hot-swap to a newly promoted champion.
    """

    def __init__(self, cfg: CorevlaConfig, session, keys: Keys, wait: float = 60.0) -> None:
        self.spec = cfg.actor.policy
        self.registry = None
        self._moved = threading.Event()
        if not self.spec.startswith(REGISTRY_PREFIX):
            self.policy = make_policy(self.spec)
            return
        from corevla.registry_api import ServiceError, parse_ref
        from corevla.registry_client import RemoteRegistry

        self.ref = self.spec[len(REGISTRY_PREFIX):]
        self.registry = RemoteRegistry(session, keys, timeout=cfg.registry.timeout,
                                       chunk_bytes=cfg.registry.chunk_kib * 1024)
        parsed = parse_ref(self.ref)
        if parsed.alias is not None:
            self.registry.on_alias_move(lambda move: self._moved.set(), model=parsed.name, alias=parsed.alias)
        deadline = time.monotonic() + wait
        while True:
            try:
                self.policy = make_policy(self.spec, registry=self.registry)
                break
            except ServiceError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        log.info("policy %s is %s", self.spec, self.policy.version)

    def current(self):
        """The policy for the next episode (reloaded when its alias moved)."""
        if self._moved.is_set():
            self._moved.clear()
            old = self.policy.version
            self.policy = make_policy(self.spec, registry=self.registry)
            log.info("policy %s swapped: %s -> %s", self.spec, old, self.policy.version)
        return self.policy

    def close(self) -> None:
        if self.registry is not None:
            self.registry.close()


def run_actor(cfg: CorevlaConfig, actor_id: str, actor_index: int, connect: list[str],
              episodes: int | None = None) -> int:
    """Run one actor until ``episodes`` are done (forever when None); returns episodes driven."""
    suite = ScenarioSuite.default(cfg.scenarios.extra)
    plan = EpisodePlan(cfg, suite, actor_index)
    keys = Keys(cfg.zenoh.prefix, cfg.run.name)
    record_dir = Path(cfg.run.workdir) / "episodes" / actor_id if cfg.actor.record else None
    session = open_session("client" if connect else "peer", connect=connect, scouting=cfg.zenoh.scouting)
    beat = Heartbeat(session, keys, "actor", actor_id)
    source = submitter = None
    writer = RecordingWriter() if record_dir is not None and cfg.actor.record_writer else None
    done = 0
    try:
        beat.beat(episodes=0, state="starting")
        if cfg.queue.submit:
            from corevla.queue_client import QueueClient, Spool, SpoolingSubmitter

            submitter = SpoolingSubmitter(QueueClient(session, keys, timeout=cfg.queue.timeout),
                                          Spool(Path(cfg.run.workdir) / "spool" / actor_id))
        source = PolicySource(cfg, session, keys)
        while episodes is None or done < episodes:
            policy = source.current()
            fam, seed = plan.next()
            res = run_episode(fam, seed, policy, cfg.detectors, record_dir=record_dir, sender=actor_id,
                              max_steps=cfg.actor.max_steps, writer=writer)
            done += 1
            if res.failure_report is not None:
                if submitter is not None:
                    submitter.submit(res.failure_report)  # spooled first, acknowledged in the background
                put_reliable(session, keys.failure(actor_id), encode(res.failure_report))
            put_reliable(session, keys.episode(actor_id), encode(summary_of(res, actor_id)))
            beat.beat(episodes=done, state="running", policy=policy.version)
            log.info("%s: %s seed %d -> %s", actor_id, fam.name, seed,
                     "success" if res.success else res.failure_reason)
        if submitter is not None:
            left = submitter.flush(cfg.queue.flush_s)
            if left:
                log.warning("%s: %d failure report(s) not acknowledged by the queue yet; they stay in the spool "
                            "and are resubmitted at the next start", actor_id, left)
        beat.beat(episodes=done, state="finished")
        time.sleep(0.2)  # let the last puts leave before the session closes
    finally:
        if writer is not None:
            writer.close()
        if submitter is not None:
            submitter.close()
        if source is not None:
            source.close()
        beat.close()
        session.close()
    return done

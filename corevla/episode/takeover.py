"""Takeover episodes: replay a failure to a point, continue with other actions, judge the result.

Workers (oracle, human) and the queue's answer check share this: the verdict on a takeover
is the same closed-loop judgement as an actor's episode (:func:`run_episode`), on the same
env config and seed, so "the takeover avoided the failure" means the same thing everywhere.
"""

from __future__ import annotations

import math

import numpy as np

from corevla.config import DetectorsSection
from corevla.episode.rollout import EpisodeResult, run_episode
from corevla.policy.builtin import IDLE, Decision
from corevla.replay import first_divergence
from corevla.scenarios import ACTIONS
from corevla.scenarios.geometry import kind_of, objects_ahead
from corevla.schemas import FailureReport, ReplayKey
from corevla.takeover import AnswerRejected, AttentionTarget, TakeoverOutcome, TakeoverRecord


class ScriptedPolicy:
    """Replays ``actions``, then hands over to ``then`` (``IDLE`` forever when None).

    ``on_handover(env)`` is called once, at the state where ``then`` takes over.
    """

    name = "scripted"

    def __init__(self, actions: list[int], then=None, on_handover=None, version: str = "takeover") -> None:
        self.actions, self.then, self.on_handover = list(actions), then, on_handover
        self.version = version
        self.k = 0

    def reset(self, seed: int) -> None:
        self.k = 0
        if self.then is not None:
            self.then.reset(seed)

    def act(self, obs, env) -> Decision:
        k, self.k = self.k, self.k + 1
        if k < len(self.actions):
            return Decision(int(self.actions[k]))
        if k == len(self.actions) and self.on_handover is not None:
            self.on_handover(env)
        return Decision(IDLE) if self.then is None else self.then.act(obs, env)


def attention_target(env, involved_uid: int | None = None) -> AttentionTarget | None:
    """What the takeover reacts to: the object the failure involved (hit or nearly hit) when it
    is on the road, else the one with the lowest time to collision in the ego's path, else the
    nearest one."""
    ego = env.vehicle
    others = [o for o in env.road.vehicles + env.road.objects if o is not ego]
    ahead = {id(a.obj): a for a in objects_ahead(env)}
    involved = next((o for o in others if involved_uid is not None and getattr(o, "uid", None) == involved_uid), None)
    if involved is not None:
        a = ahead.get(id(involved))
        return AttentionTarget(uid=involved_uid, kind=kind_of(involved),
                               ttc=float(a.ttc) if a is not None and math.isfinite(a.ttc) else None,
                               gap=float(np.linalg.norm(involved.position - ego.position)), how="failure-object")
    finite = [a for a in ahead.values() if math.isfinite(a.ttc)]
    if finite:
        a = min(finite, key=lambda a: a.ttc)
        return AttentionTarget(uid=getattr(a.obj, "uid", None), kind=kind_of(a.obj), ttc=float(a.ttc),
                               gap=float(a.gap))
    if not others:
        return None
    o = min(others, key=lambda o: float(np.linalg.norm(o.position - ego.position)))
    return AttentionTarget(uid=getattr(o, "uid", None), kind=kind_of(o), ttc=None,
                           gap=float(np.linalg.norm(o.position - ego.position)), how="nearest")


def takeover_start(report: FailureReport, before_s: float) -> int:
    """The decision step ``before_s`` seconds before the report's failure step (at least 0)."""
    freq = float(report.replay_key.config.get("policy_frequency", 2))
    return max(0, int(report.step) - int(round(before_s * freq)))


def run_takeover(report: FailureReport, start: int, then, suite, detectors: DetectorsSection,
                 on_handover=None) -> EpisodeResult:
    """Replay the report's episode to decision step ``start``, then drive with ``then``."""
    key: ReplayKey = report.replay_key
    fam = suite.get(key.family)
    policy = ScriptedPolicy(key.actions[:start], then=then, on_handover=on_handover)
    return run_episode(fam, key.seed, policy, detectors, config_overrides=key.config)


def verify_record(record: TakeoverRecord, report: FailureReport, suite, detectors: DetectorsSection) -> EpisodeResult:
    """Re-simulate a takeover record and refuse it (:class:`AnswerRejected`) unless it holds.

    Checks: actions are meta-action indices; the start step lies inside the episode; the
    replayed prefix reproduces the reported episode's states digest for digest; the claimed
    success, failure and trajectory digest are what the re-simulation gives; a record that
    claims ``recovered`` really succeeded.
    """
    key = report.replay_key
    bad = [a for a in record.takeover_actions if not 0 <= int(a) < len(ACTIONS)]
    if bad:
        raise AnswerRejected(f"takeover actions {bad[:5]} are not meta-action indices 0..{len(ACTIONS) - 1}")
    if not 0 <= record.start_step <= len(key.actions):
        raise AnswerRejected(f"start step {record.start_step} is outside the episode (0..{len(key.actions)})")
    if record.outcome == TakeoverOutcome.RECOVERED and not record.takeover_actions:
        raise AnswerRejected("a recovered takeover needs its actions")
    res = run_takeover(report, record.start_step, ScriptedPolicy(record.takeover_actions), suite, detectors)
    prefix = record.start_step + 1
    if res.replay_key.step_digests[:prefix] != key.step_digests[:prefix]:
        first = first_divergence(res.replay_key.step_digests, key.step_digests)
        if first is None:
            first = min(len(res.replay_key.step_digests), len(key.step_digests))
        raise AnswerRejected(f"the record does not replay to the claimed episode: states differ from step {first} "
                             f"(the takeover starts at step {record.start_step})")
    if res.replay_key.actions[record.start_step:record.start_step + len(record.takeover_actions)] != \
            list(record.takeover_actions):
        raise AnswerRejected(f"the episode ended after {res.steps} steps, before the record's "
                             f"{record.start_step + len(record.takeover_actions)} actions were used")
    got_reason = res.failure_reason.value if res.failure_reason else None
    if res.success != record.success or (not res.success and got_reason != record.failure_reason):
        raise AnswerRejected(f"claimed outcome does not hold: the record says success={record.success} "
                             f"({record.failure_reason}), re-simulation gives success={res.success} ({got_reason})")
    if record.outcome == TakeoverOutcome.RECOVERED and not res.success:
        raise AnswerRejected(f"claimed 'recovered', but the takeover episode fails ({got_reason})")
    if record.digest and record.digest != res.digest:
        raise AnswerRejected(f"trajectory digest {record.digest[:16]}… differs from the re-simulation's "
                             f"{res.digest[:16]}…")
    return res

"""One closed-loop episode: policy → env → detectors → recording → replay key.

:func:`run_episode` is the algorithm, free of any process or transport concern; the actor
service and the ``corevla rollout`` command both call it.

Example:
    >>> from corevla.config import CorevlaConfig
    >>> fam = ScenarioSuite.default().get("cut-in")
    >>> res = run_episode(fam, fam.seeds.gate[0], make_policy("idm"), CorevlaConfig().detectors)
    >>> res.success, res.failure_reason
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from corevla.config import DetectorsSection
from corevla.episode.detectors import StepContext, build_detectors, worst
from corevla.episode.metrics import episode_metrics
from corevla.episode.recording import CompactScene, EpisodeRecorder
from corevla.episode.writer import RecordingWriter
from corevla.policy.builtin import Policy
from corevla.replay import TrajectoryDigest, package_versions
from corevla.scenarios import ACTIONS
from corevla.scenarios.geometry import kind_of, lane_lines
from corevla.scenarios.suite import ScenarioFamily, jsonable
from corevla.schemas import Detection, FailureReason, FailureReport, ReplayKey

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EpisodeResult:
    """The outcome of one episode."""

    family: str
    seed: int
    success: bool
    failure_reason: FailureReason | None
    steps: int
    digest: str
    replay_key: ReplayKey
    detections: list[Detection]
    metrics: dict
    failure_report: FailureReport | None
    mcap_path: Path | None
    wall_s: float

    def to_json(self) -> dict:
        """The ``corevla rollout --json`` object."""
        return {
            "family": self.family, "seed": self.seed, "success": self.success,
            "failure_reason": self.failure_reason.value if self.failure_reason else None,
            "steps": self.steps, "digest": self.digest,
            "mcap_path": str(self.mcap_path) if self.mcap_path else None,
            "metrics": self.metrics,
            "detections": [d.model_dump(mode="json") for d in self.detections],
            "failure_report": self.failure_report.model_dump(mode="json", by_alias=True) if self.failure_report else None,
        }


class _Live:
    """Calls a live view's methods; the first fault is logged and the view switched off (a
    viewer must never stop an episode)."""

    def __init__(self, view) -> None:
        self.view = view

    def __call__(self, method: str, *args) -> None:
        if self.view is None:
            return
        try:
            getattr(self.view, method)(*args)
        except Exception as exc:  # noqa: BLE001 - anything the viewer side raises
            log.warning("live view off for this episode: %s failed (%r)", method, exc)
            self.view = None


def observed_uids(env) -> list[str] | None:
    """The uids of the road objects in the policy's last observation, in slot order (slot 0,
    the ego, left out); None when the observation does not say (not line of sight)."""
    uids = getattr(env.observation_type, "visible_uids", None)
    return None if uids is None else [str(u) for u in uids]


def attention_by_uid(decision, observed: list[str] | None) -> list[list] | None:
    """The decision's attention over vehicle slots as ``[[uid, weight], ...]`` (the ego's own
    slot as ``"ego"``); None when the policy has no attention or the slots are unknown."""
    att = decision.attention
    if att is None or observed is None:
        return None
    names = ["ego", *observed]
    return [[names[i], float(w)] for i, w in enumerate(np.asarray(att).reshape(-1)[:len(names)])]


def scene(env) -> tuple[dict, CompactScene]:
    """The ego state and every road object (the ego first), as the recorder takes them."""
    ego = env.vehicle
    ego_d = {"x": float(ego.position[0]), "y": float(ego.position[1]), "heading": float(ego.heading),
             "speed": float(ego.speed), "acceleration": float(ego.action.get("acceleration", 0.0)),
             "lane": int(ego.lane_index[2]), "crashed": bool(ego.crashed), "on_road": bool(ego.on_road)}
    objs = [ego, *(o for o in env.road.vehicles + env.road.objects if o is not ego)]
    values = np.array([(o.position[0], o.position[1], o.heading, o.speed, o.LENGTH, o.WIDTH) for o in objs],
                      dtype=np.float64)
    return ego_d, CompactScene(ids=tuple(str(o.uid) for o in objs),
                               kinds=("ego", *(kind_of(o) for o in objs[1:])), values=values)


def situation(ctx: StepContext, detection: Detection) -> dict:
    """The state at a detection, as the takeover queue clusters failures: ego speed and lane,
    and the object involved (the one hit or nearly hit, else the nearest one ahead in the
    ego's path): its gap, closing speed, kind and uid."""
    ego = ctx.env.vehicle
    out = {"ego_speed": float(ego.speed), "ego_lane": int(ego.lane_index[2]), "step": int(ctx.step)}
    uid = detection.detail.get("other_uid")
    other = next((o for o in ctx.env.road.vehicles + ctx.env.road.objects if uid is not None
                  and getattr(o, "uid", None) == uid), None)
    if other is not None:
        gap = float(max(0.0, abs(other.position[0] - ego.position[0]) - (ego.LENGTH + other.LENGTH) / 2))
        out.update(gap=gap, closing_speed=float(ego.speed - other.speed), other_kind=kind_of(other), other_uid=uid)
    elif ctx.ahead:
        a = ctx.ahead[0]
        out.update(gap=float(a.gap), closing_speed=float(ego.speed - a.obj.speed), other_kind=kind_of(a.obj),
                   other_uid=getattr(a.obj, "uid", None))
    return out


def key_header(family: ScenarioFamily, seed: int, config: dict, policy_version: str) -> dict:
    """The part of a replay key known before the episode runs (written first to the MCAP)."""
    return {"family": family.name, "family_source": family.source, "env_id": family.env_id, "config": config,
            "seed": int(seed), "policy_version": policy_version, "versions": package_versions()}


def run_episode(family: ScenarioFamily, seed: int, policy: Policy, detectors: DetectorsSection, *,
                record_dir: Path | None = None, sender: str = "local", max_steps: int | None = None,
                config_overrides: dict | None = None, writer: RecordingWriter | None = None,
                live=None) -> EpisodeResult:
    """Drive one episode of ``family`` on ``seed`` with ``policy`` and flag its failures.

    Args:
        record_dir: write ``<family>-<seed>-<episode id>.mcap`` there when given.
        sender: the actor id that goes into the failure report.
        max_steps: cap on decision steps (the family's duration applies otherwise).
        writer: record through this writer process (off the loop) instead of in this process.
        live: a live view (:class:`corevla.viz.live.LiveActor`) told of the episode's start, every
            step, every detection and the end; its faults are logged, never raised.
    """
    t0 = time.perf_counter()
    config = family.env_config(seed, config_overrides)
    env, obs = family.make_env(seed, config=config)
    config = jsonable(env.config)  # the full resolved config, defaults included
    policy.reset(seed)
    dets = build_detectors(detectors)
    memory: dict = {}
    digest = TrajectoryDigest()
    digest.update(env)
    actions: list[int] = []
    found: list[Detection] = []
    situations: dict[int, dict] = {}
    min_ttc = math.inf
    header = key_header(family, seed, config, policy.version)
    recorder = None
    if record_dir is not None:
        record_dir.mkdir(parents=True, exist_ok=True)
        path = record_dir / f"{family.name}-{seed}-{int(time.time() * 1000)}.mcap"
        lanes = lane_lines(env.road)
        recorder = (writer.open(path, header, lanes) if writer is not None
                    else EpisodeRecorder(path, header, lanes=lanes))
    step, done, stopped = 0, False, False
    show = _Live(live)
    show("begin", env, family.name, seed, policy.version)
    try:
        while not done:
            decision = policy.act(obs, env)
            if recorder is not None:
                ego_d, objects = scene(env)
                ego_d["digest"] = digest.steps[-1]
                seen = observed_uids(env)
                if seen is not None:
                    ego_d["observed"] = seen
                recorder.log_scene(step, float(env.time), ego_d, objects, ACTIONS[decision.action],
                                  decision.action, None if decision.probs is None else [float(p) for p in decision.probs],
                                  policy.version, attention=attention_by_uid(decision, seen))
            memory["prev_ego_speed"] = float(env.vehicle.speed)
            obs, _, terminated, truncated, _ = env.step(decision.action)
            actions.append(int(decision.action))
            digest.update(env)
            step += 1
            show("step", env)
            ctx = StepContext(env, step, float(env.time), decision, memory)
            for _, detect in dets:
                d = detect(ctx)
                if d is not None:
                    found.append(d)
                    if d.step not in situations:  # near misses can fire every step: snapshot once
                        situations[d.step] = situation(ctx, d)
                    if recorder is not None:
                        recorder.log_failure(d.step, d.time, d.reason.value, d.severity, d.score, d.detail)
                    show("detection", d.reason.value, d.step)
                    stopped |= d.reason.terminal
            if ctx.ahead:
                min_ttc = min(min_ttc, min(a.ttc for a in ctx.ahead))
            done = terminated or truncated or stopped or (max_steps is not None and step >= max_steps)
        completed = bool(env.route_completed)
        success = completed and not any(d.reason.terminal for d in found) and not env.vehicle.crashed
        key = ReplayKey(**header, actions=actions, digest=digest.hexdigest, step_digests=digest.steps)
        metrics = episode_metrics(env, found, min_ttc, completed)
        top = worst(found)
        reason = None
        if top is not None and top.reason.terminal:
            reason = top.reason
        elif not success:
            reason = FailureReason.TIMEOUT  # route not completed in time; not flagged by itself
        report = None
        if top is not None:
            report = FailureReport(episode_id=key.episode_id, sender=sender, reason=top.reason,
                                   severity=top.severity, step=top.step, time=top.time,
                                   policy_version=policy.version, trigger_score=top.score, detections=found,
                                   replay_key=key, metrics=metrics, created_at=time.time(),
                                   situation=situations.get(top.step, {}))
        show("end", success, reason.value if reason else None)
        if recorder is not None:
            ego_d, objects = scene(env)
            ego_d["digest"] = digest.steps[-1]
            if (seen := observed_uids(env)) is not None:
                ego_d["observed"] = seen
            recorder.log_scene(step, float(env.time), ego_d, objects, None, None, None, policy.version)
            recorder.finish({"replay_key": key.model_dump(mode="json", by_alias=True), "success": success,
                             "failure_reason": reason.value if reason else None, "metrics": metrics})
    except BaseException:
        if recorder is not None:
            recorder.abort()
        raise
    finally:
        env.close()
    return EpisodeResult(family=family.name, seed=int(seed), success=success, failure_reason=reason, steps=step,
                         digest=digest.hexdigest, replay_key=key, detections=found, metrics=metrics,
                         failure_report=report, mcap_path=recorder.path if recorder else None,
                         wall_s=time.perf_counter() - t0)

"""A privileged lookahead planner over meta-actions, on copies of the simulator.

It drives like a default policy (the ``idm`` demonstrator) and intervenes only when a
lookahead predicts a failure: at every decision it rolls the default policy forward on a
deep copy of the env for ``horizon`` steps; if that fails (collision, off-road, or stuck
behind a stationary object), it tries short manoeuvres — a few steps of one meta-action, or
a lane change followed by braking — each followed by the default policy, and takes the
first that stays safe (in an order that prefers small interventions), or else the one that
fails latest. It sees the scripted future, so it is an oracle and a solvability check, not a
fair baseline.

Work is reused across decisions: the rollout whose first action the planner takes is kept,
and at the next decision the lookahead that continues it (the same remaining manoeuvre, then
the default policy) is read from it, one step further, instead of being re-simulated on a
fresh copy. Its steps are the very steps a fresh lookahead would simulate, because the
simulation is deterministic and the default policy keeps no state, so the answers are the
same; the planner checks the env really is where the rollout said (the action taken, and every
object's exact state) before it reuses anything.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

from corevla.policy.builtin import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER, IDMPolicy
from corevla.replay import state_bytes
from corevla.scenarios.geometry import objects_ahead

# Manoeuvres tried when the default continuation fails, smallest intervention first.
MANOEUVRES: tuple[tuple[int, ...], ...] = (
    (SLOWER,), (SLOWER, SLOWER), (LANE_LEFT,), (LANE_RIGHT,), (SLOWER,) * 4, (LANE_LEFT, SLOWER),
    (LANE_RIGHT, SLOWER), (IDLE,) * 2, (SLOWER,) * 8, (FASTER,), (LANE_LEFT, FASTER), (LANE_RIGHT, FASTER),
    (FASTER, FASTER), (IDLE, LANE_LEFT), (IDLE, LANE_RIGHT),
    # Match the speed of a gap first, then change lanes (merging into dense traffic).
    (SLOWER, SLOWER, LANE_LEFT), (SLOWER, SLOWER, LANE_RIGHT), (FASTER, LANE_LEFT), (FASTER, LANE_RIGHT),
    (IDLE, IDLE, LANE_LEFT), (IDLE, IDLE, LANE_RIGHT), (SLOWER,) * 4 + (LANE_LEFT,), (SLOWER,) * 4 + (LANE_RIGHT,),
)


@dataclass(frozen=True)
class Outcome:
    """How a lookahead ended: failed (and when, in steps), and the progress made [m]."""

    failed: bool
    fail_step: int
    progress: float
    reason: str | None


def stuck(env, speed: float = 0.5, lookahead: float = 40.0) -> bool:
    """Stopped behind a stationary object in the ego's path."""
    ego = env.vehicle
    if ego.speed >= speed:
        return False
    ahead = [a for a in objects_ahead(env) if a.gap <= lookahead]
    return bool(ahead) and abs(ahead[0].obj.speed) < speed


def lookahead(env, first: tuple[int, ...], default, horizon: int) -> Outcome:
    """Roll ``first`` then ``default`` on a copy of ``env`` for ``horizon`` decision steps."""
    return Rollout(env, first, default).outcome(0, horizon)


STUCK_FAIL_S = 4.0  # [s] stuck behind a stationary object this long is a failure


@dataclass(frozen=True)
class _Step:
    action: int
    crashed: bool
    offroad: bool
    stuck: bool
    ended: bool  # terminated or truncated
    x: float  # the ego's x after the step [m]
    state: bytes  # every object's exact state after the step (:func:`corevla.replay.state_bytes`)


class Rollout:
    """One lookahead's simulation, kept: ``prefix`` then the default policy, on a copy of the
    env, stepped only as far as some window asks (:meth:`outcome`)."""

    def __init__(self, env, prefix: tuple[int, ...], default) -> None:
        self.sim = copy.deepcopy(env)
        self.prefix, self.default = tuple(prefix), default
        self.x_start = float(self.sim.vehicle.position[0])
        self.freq = float(self.sim.config["policy_frequency"])
        self.steps: list[_Step] = []

    def _step(self) -> _Step:
        k = len(self.steps)
        a = self.prefix[k] if k < len(self.prefix) else self.default.act(None, self.sim).action
        _, _, terminated, truncated, _ = self.sim.step(a)
        ego = self.sim.vehicle
        step = _Step(int(a), bool(ego.crashed), not ego.on_road, stuck(self.sim), bool(terminated or truncated),
                     float(ego.position[0]), state_bytes(self.sim))
        self.steps.append(step)
        return step

    def outcome(self, offset: int, horizon: int) -> Outcome:
        """What :func:`lookahead` returns from the state after ``offset`` of this rollout's steps
        (0: where it started), with this rollout's actions from there, for ``horizon`` steps."""
        x0 = self.x_start if offset == 0 else self.steps[offset - 1].x
        stuck_steps = 0
        x = x0
        for k in range(horizon):
            i = offset + k
            step = self.steps[i] if i < len(self.steps) else self._step()
            x = step.x
            if step.crashed:
                return Outcome(True, k, x - x0, "collision")
            if step.offroad:
                return Outcome(True, k, x - x0, "offroad")
            stuck_steps = stuck_steps + 1 if step.stuck else 0
            if stuck_steps * (1.0 / self.freq) >= STUCK_FAIL_S:
                return Outcome(True, k, x - x0, "stuck")
            if step.ended:
                break
        return Outcome(False, horizon, x - x0, None)


@dataclass
class _Window:
    """A lookahead as a view on a rollout: from its state after ``offset`` steps."""

    rollout: Rollout
    offset: int

    def outcome(self, horizon: int) -> Outcome:
        return self.rollout.outcome(self.offset, horizon)

    def first_action(self) -> int | None:
        steps = self.rollout.steps
        return steps[self.offset].action if self.offset < len(steps) else None


class LookaheadPlanner:
    """The oracle: the default policy, overridden when a lookahead predicts a failure.

    Args:
        horizon: lookahead length in decision steps (8 s at 2 Hz by default).
        default: the policy driven when nothing is predicted to go wrong.
        reuse: continue the rollout of the action taken at the next decision (see the module
            doc); needs a default policy without state (``stateless = True``), else it is off.
    """

    name = version = "oracle"

    def __init__(self, horizon: int = 16, default=None, reuse: bool = True) -> None:
        self.horizon = int(horizon)
        self.default = default or IDMPolicy()
        self.reuse = bool(reuse) and bool(getattr(self.default, "stateless", False))
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.plan: list[int] = []
        self.interventions = self.rollouts = 0
        self.reused = 0  # lookaheads read from the kept rollout instead of simulated afresh
        self._kept: _Window | None = None

    def _resume(self, env) -> _Window | None:
        """The kept rollout one decision on, if the env is exactly where it said it would be."""
        kept, self._kept = self._kept, None
        if kept is None or kept.offset >= len(kept.rollout.steps):
            return None
        if kept.rollout.steps[kept.offset].state != state_bytes(env):
            return None
        return _Window(kept.rollout, kept.offset + 1)

    def _window(self, env, prefix: tuple[int, ...], resumed: _Window | None) -> _Window:
        self.rollouts += 1
        if resumed is not None and resumed.rollout.prefix[resumed.offset:] == prefix:
            self.reused += 1
            return resumed
        return _Window(Rollout(env, prefix, self.default), 0)

    def _take(self, action: int, window: _Window | None):
        from corevla.policy.builtin import Decision

        if self.reuse and window is not None and window.first_action() == action:
            self._kept = window
        return Decision(action)

    def act(self, obs, env):
        resumed = self._resume(env) if self.reuse else None
        if self.plan:
            # Keep executing a chosen manoeuvre while it still looks safe.
            w = self._window(env, tuple(self.plan), resumed)
            if not w.outcome(self.horizon).failed:
                return self._take(self.plan.pop(0), w)
            self.plan = []
        base_w = self._window(env, (), resumed)
        base = base_w.outcome(self.horizon)
        if not base.failed:
            return self._take(self.default.act(obs, env).action, base_w)
        best, best_w, best_key = None, None, (base.fail_step, base.progress)
        for seq in MANOEUVRES:
            w = self._window(env, seq, resumed)
            out = w.outcome(self.horizon)
            if not out.failed:
                best, best_w = seq, w
                break
            if (out.fail_step, out.progress) > best_key:
                best, best_w, best_key = seq, w, (out.fail_step, out.progress)
        if best is None:
            return self._take(self.default.act(obs, env).action, base_w)
        self.interventions += 1
        self.plan = list(best[1:])
        return self._take(best[0], best_w)

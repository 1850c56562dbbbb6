"""A privileged lookahead planner over meta-actions, on copies of the simulator.

It drives like a default policy (the ``idm`` demonstrator) and intervenes only when a
lookahead predicts a failure: at every decision it rolls the default policy forward on a
deep copy of the env for ``horizon`` steps; if that fails (collision, off-road, or stuck
behind a stationary object), it tries short manoeuvres — a few steps of one meta-action, or
a lane change followed by braking — each followed by the default policy, and takes the
first that stays safe (in an order that prefers small interventions), or else the one that
fails latest. It sees the scripted future, so it is an oracle and a solvability check, not a
fair baseline.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

from corevla.scenarios.geometry import objects_ahead
from corevla.policy.builtin import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER, IDMPolicy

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
    sim = copy.deepcopy(env)
    x0 = float(sim.vehicle.position[0])
    stuck_steps = 0
    for k in range(horizon):
        a = first[k] if k < len(first) else default.act(None, sim).action
        _, _, terminated, truncated, _ = sim.step(a)
        ego = sim.vehicle
        if ego.crashed:
            return Outcome(True, k, float(ego.position[0]) - x0, "collision")
        if not ego.on_road:
            return Outcome(True, k, float(ego.position[0]) - x0, "offroad")
        stuck_steps = stuck_steps + 1 if stuck(sim) else 0
        if stuck_steps * (1.0 / sim.config["policy_frequency"]) >= 4.0:
            return Outcome(True, k, float(ego.position[0]) - x0, "stuck")
        if terminated or truncated:
            break
    return Outcome(False, horizon, float(sim.vehicle.position[0]) - x0, None)


class LookaheadPlanner:
    """The oracle: the default policy, overridden when a lookahead predicts a failure.

    Args:
        horizon: lookahead length in decision steps (8 s at 2 Hz by default).
        default: the policy driven when nothing is predicted to go wrong.
    """

    name = version = "oracle"

    def __init__(self, horizon: int = 16, default=None) -> None:
        self.horizon = int(horizon)
        self.default = default or IDMPolicy()
        self.plan: list[int] = []
        self.interventions = 0
        self.rollouts = 0

    def reset(self, seed: int) -> None:
        self.plan, self.interventions, self.rollouts = [], 0, 0

    def act(self, obs, env):
        from corevla.policy.builtin import Decision

        if self.plan:
            # Keep executing a chosen manoeuvre while it still looks safe.
            out = lookahead(env, tuple(self.plan), self.default, self.horizon)
            self.rollouts += 1
            if not out.failed:
                return Decision(self.plan.pop(0))
            self.plan = []
        base = lookahead(env, (), self.default, self.horizon)
        self.rollouts += 1
        if not base.failed:
            return Decision(self.default.act(obs, env).action)
        best, best_key = None, (base.fail_step, base.progress)
        for seq in MANOEUVRES:
            out = lookahead(env, seq, self.default, self.horizon)
            self.rollouts += 1
            if not out.failed:
                best = seq
                break
            if (out.fail_step, out.progress) > best_key:
                best, best_key = seq, (out.fail_step, out.progress)
        if best is None:
            return Decision(self.default.act(obs, env).action)
        self.interventions += 1
        self.plan = list(best[1:])
        return Decision(best[0])

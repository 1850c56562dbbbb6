"""Policies made worse on purpose, by a known, small amount: for measuring what a gate can see.

:class:`ForcedFaster` wraps any policy: when a vehicle is close ahead in the ego's lane, it
decides FASTER instead, with a small probability. Its coin comes from the episode's seed, so an
episode of the perturbed policy is as reproducible as any other (and replays from its actions).
A sensitivity benchmark measures the true size of the regression once, on thousands of plain
episodes, then asks how often a gate sees it.

Example:
    >>> from corevla.policy.builtin import make_policy
    >>> worse = ForcedFaster(make_policy("idm"), probability=0.05, gap_m=25.0)
    >>> worse.version
    'idm+faster(0.05,25m)'
"""

from __future__ import annotations

import hashlib

import numpy as np

from corevla.policy.builtin import FASTER, Decision, Policy


class ForcedFaster:
    """``inner``, except that with ``probability`` a decision taken while a vehicle is within
    ``gap_m`` ahead in the ego's lane is FASTER."""

    def __init__(self, inner: Policy, probability: float, gap_m: float = 25.0) -> None:
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"probability {probability}: expected a value in [0, 1]")
        if gap_m <= 0:
            raise ValueError(f"gap_m {gap_m}: expected a positive distance [m]")
        self.inner, self.probability, self.gap_m = inner, float(probability), float(gap_m)
        self.name = inner.name
        self.version = self.label(inner.version, self.probability, self.gap_m)
        self._salt = int.from_bytes(hashlib.sha256(self.version.encode()).digest()[:8], "little")
        self._rng = np.random.default_rng(self._salt)
        self.forced = 0  # decisions forced this episode

    @staticmethod
    def label(version: str, probability: float, gap_m: float) -> str:
        """The perturbed policy's version: the inner one's, and what was done to it."""
        return f"{version}+faster({probability:g},{gap_m:g}m)"

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)
        self._rng = np.random.default_rng([self._salt, int(seed)])
        self.forced = 0

    def act(self, obs: np.ndarray, env) -> Decision:
        decision = self.inner.act(obs, env)
        gap = gap_ahead(env)
        if gap is not None and gap <= self.gap_m and self._rng.random() < self.probability:
            self.forced += 1
            return Decision(FASTER, decision.probs, decision.attention)
        return decision


def gap_ahead(env) -> float | None:
    """The distance [m] to the vehicle ahead of the ego in its lane, or None when there is none."""
    base = getattr(env, "unwrapped", env)
    ego, road = base.vehicle, base.road
    front, _ = road.neighbour_vehicles(ego, ego.lane_index)
    if front is None:
        return None
    return float(front.position[0] - ego.position[0])

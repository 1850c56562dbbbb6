"""Replay keys: trajectory digests, package versions and bit-exact re-simulation.

highway-env is deterministic: the same package versions, env id, full config, seed and
action sequence reproduce every vehicle's state bit for bit. The digest of a step hashes the
exact float64 state of every road object (sorted by uid) into a SHA-256 chain, so a replay
can name the first step at which it diverged.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import struct
from dataclasses import dataclass, field
from importlib import metadata

import numpy as np

from corevla.errors import ReplayError
from corevla.schemas import ReplayKey

log = logging.getLogger(__name__)

#: Packages whose versions change simulation results.
SIM_PACKAGES = ("corevla", "highway-env", "gymnasium", "numpy")


@functools.cache
def _package_versions() -> tuple[tuple[str, str], ...]:
    out = {}
    for name in SIM_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "unknown"
    return tuple(out.items())


def package_versions() -> dict[str, str]:
    """Versions of the packages that determine a trajectory (read once per process)."""
    return dict(_package_versions())


def state_bytes(env) -> bytes:
    """The exact state of every road object: uid, x, y, heading, speed, crashed (float64)."""
    objs = sorted(env.road.vehicles + env.road.objects, key=lambda o: o.uid)
    arr = np.array([[o.uid, o.position[0], o.position[1], o.heading, o.speed, float(o.crashed)]
                    for o in objs], dtype=np.float64)
    return struct.pack("<d", float(env.time)) + arr.tobytes()


class TrajectoryDigest:
    """A SHA-256 chain over the per-step states of an episode."""

    def __init__(self) -> None:
        self._head = hashlib.sha256(b"corevla.trajectory/1").digest()
        self.steps: list[str] = []

    def update(self, env) -> str:
        """Fold in the current state; returns the step digest (16 hex characters)."""
        self._head = hashlib.sha256(self._head + state_bytes(env)).digest()
        self.steps.append(self._head.hex()[:16])
        return self.steps[-1]

    @property
    def hexdigest(self) -> str:
        return self._head.hex()


@dataclass
class ReplayResult:
    """How a re-simulation compared with its key."""

    matched: bool
    steps: int  # decision steps re-simulated
    digest: str
    expected_digest: str
    first_divergence: int | None  # first decision step whose state differs, None when matched
    version_mismatch: dict[str, tuple[str, str]] = field(default_factory=dict)  # package: (key, here)

    def to_dict(self) -> dict:
        return {"matched": self.matched, "steps": self.steps, "digest": self.digest,
                "expected_digest": self.expected_digest, "first_divergence": self.first_divergence,
                "version_mismatch": {k: {"recorded": a, "here": b} for k, (a, b) in self.version_mismatch.items()}}


def version_mismatch(key: ReplayKey) -> dict[str, tuple[str, str]]:
    here = package_versions()
    return {k: (v, here.get(k, "missing")) for k, v in key.versions.items() if here.get(k) != v}


def _family(key: ReplayKey, suite):
    from corevla.scenarios.suite import ScenarioSuite, load_user_family

    if suite is None:
        suite = ScenarioSuite.default()
    if key.family in suite.names():
        return suite.get(key.family)
    if key.family_source:
        return load_user_family(key.family_source)
    return suite.get(key.family)  # raises NotFoundError listing the known ones


def replay_env(key: ReplayKey, steps: int | None = None, suite=None):
    """Re-simulate the first ``steps`` actions of ``key`` (all when None).

    Returns ``(env, obs, digest)``: the env at decision step ``steps``, its observation, and the
    digest chain so far. Workers continue from there (take over) on the returned env.
    """
    fam = _family(key, suite)
    n = len(key.actions) if steps is None else steps
    if not 0 <= n <= len(key.actions):
        raise ReplayError(f"cannot replay {n} steps of a key with {len(key.actions)} actions")
    env, obs = fam.make_env(key.seed, config=key.config)
    digest = TrajectoryDigest()
    digest.update(env)
    for a in key.actions[:n]:
        obs, *_ = env.step(int(a))
        digest.update(env)
    return env, obs, digest


def first_divergence(steps, recorded) -> int | None:
    """The first step whose digest differs from the recorded one, over the steps both have."""
    return next((i for i, (a, b) in enumerate(zip(steps, recorded)) if a != b), None)


def verify(key: ReplayKey, suite=None) -> ReplayResult:
    """Re-simulate the whole key and compare every step digest with the recorded ones."""
    mismatch = version_mismatch(key)
    if mismatch:
        log.warning("replaying under other package versions: %s",
                    ", ".join(f"{k} {a} (recorded) vs {b} (here)" for k, (a, b) in mismatch.items()))
    env, _, digest = replay_env(key, suite=suite)
    first = first_divergence(digest.steps, key.step_digests)
    partial = not key.digest  # rebuilt from a truncated recording: check the steps we have
    if first is None and not partial and len(digest.steps) != len(key.step_digests):
        first = min(len(digest.steps), len(key.step_digests))
    env.close()
    whole = partial or digest.hexdigest == key.digest
    return ReplayResult(matched=first is None and whole, steps=len(key.actions),
                        digest=digest.hexdigest, expected_digest=key.digest, first_divergence=first,
                        version_mismatch=mismatch)

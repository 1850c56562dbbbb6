"""The scenario suite: family metadata, disjoint seed sets, lookup and user families.

A :class:`ScenarioFamily` names an env class, says what it tests and how success is judged,
and owns three disjoint seed sets. ``family.env_config(seed)`` is the *full* env config of one
instance: defaults merged with the parameters drawn for that seed, so a replay key that holds
it (with the seed and the actions) reproduces the episode.

Example:
    >>> suite = ScenarioSuite.default()
    >>> fam = suite.get("stalled-reveal")
    >>> env, obs = fam.make_env(fam.seeds.gate[0])
"""

from __future__ import annotations

import copy
import enum
import functools
import hashlib
import importlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from corevla.errors import ConfigError, NotFoundError

if TYPE_CHECKING:  # the env classes import highway-env: resolved on first use (a config check needs names only)
    from corevla.scenarios.base import CorevlaEnv


class FamilyKind(enum.StrEnum):
    NOMINAL = "nominal"
    LONG_TAIL = "long-tail"


@dataclass(frozen=True)
class SeedSets:
    """Three disjoint seed ranges, fixed by construction.

    Collection seeds drive the actors, gate seeds the regression gate, report seeds the
    final efficacy report; no seed is in two sets, whatever the family.
    """

    collection: range = range(0, 100_000)
    gate: range = range(1_000_000, 1_001_000)
    report: range = range(2_000_000, 2_001_000)

    def __post_init__(self) -> None:
        sets = [self.collection, self.gate, self.report]
        for i, a in enumerate(sets):
            for b in sets[i + 1:]:
                if a.start < b.stop and b.start < a.stop:
                    raise ConfigError([f"seed sets overlap: {a} and {b}"])

    def of(self, name: str) -> range:
        if name not in ("collection", "gate", "report"):
            raise ValueError(f"unknown seed set {name!r}; expected collection, gate or report")
        return getattr(self, name)

    def sizes(self) -> dict[str, int]:
        return {"collection": len(self.collection), "gate": len(self.gate), "report": len(self.report)}


def deep_merge(base: dict, over: dict) -> dict:
    """A copy of ``base`` with ``over`` merged in, dicts recursively."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def jsonable(x):
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return [jsonable(v) for v in x.tolist()]
    if isinstance(x, np.generic):
        return x.item()
    return x


@dataclass(frozen=True)
class ScenarioFamily:
    """One scenario family: what it tests, how it is judged, and its seed sets.

    ``env_class`` is the env class, or the import path (``"package.module:Class"``) of one, imported
    on first use (:meth:`env_type`): the built-ins name theirs, so that listing or checking the
    families imports no simulator.
    """

    name: str
    kind: FamilyKind
    description: str
    success: str
    env_class: type[CorevlaEnv] | str
    seeds: SeedSets = field(default_factory=SeedSets)
    source: str | None = None  # import path of a user family, None for built-ins

    def env_type(self) -> type[CorevlaEnv]:
        """The env class (imported here when ``env_class`` is an import path)."""
        return _import_env(self.env_class) if isinstance(self.env_class, str) else self.env_class

    @property
    def env_id(self) -> str:
        return f"corevla/{self.name}-v0"

    def _rng(self, seed: int) -> np.random.Generator:
        tag = int.from_bytes(hashlib.sha256(self.name.encode()).digest()[:8], "little")
        return np.random.default_rng([tag, int(seed)])

    def env_config(self, seed: int, overrides: dict | None = None) -> dict:
        """The full, JSON-able env config of the instance drawn for ``seed``."""
        env_class = self.env_type()
        config = deep_merge(env_class.default_config(), env_class.sample_scenario(self._rng(seed)))
        if overrides:
            config = deep_merge(config, overrides)
        return jsonable(config)

    def make_env(self, seed: int, config: dict | None = None) -> tuple[CorevlaEnv, np.ndarray]:
        """A fresh env reset with ``seed``, and its first observation.

        ``config`` replaces the config drawn for ``seed`` when given (a replay key's config).
        """
        import gymnasium as gym

        self.register()
        cfg = config if config is not None else self.env_config(seed)
        env = gym.make(self.env_id, config=cfg, disable_env_checker=True).unwrapped
        obs, _ = env.reset(seed=int(seed))
        return env, obs

    def register(self) -> None:
        import gymnasium as gym

        if self.env_id not in gym.registry:
            gym.register(id=self.env_id, entry_point=self.env_type())

    def describe(self) -> dict:
        return {"name": self.name, "kind": self.kind.value, "description": self.description,
                "success": self.success, "env_id": self.env_id, "seed_sets": self.seeds.sizes(),
                "source": self.source}

    def parameters(self) -> list | None:
        """The parameters the family draws per seed (:class:`~corevla.scenarios.params.Param`, in
        draw order), or None when its env class draws them in code of its own (a user family that
        overrides ``sample_scenario``). Imports the env class."""
        from corevla.scenarios.base import CorevlaEnv

        env = self.env_type()
        if getattr(env.sample_scenario, "__func__", None) is not CorevlaEnv.sample_scenario.__func__:
            return None
        return list(env.PARAMETERS)


_FAMILIES = "corevla.scenarios.families:"  # where the built-ins' env classes live
_SUCCESS = "no collision, stays on the road, no deadlock, and completes the route within the time limit"

BUILTIN_FAMILIES: tuple[ScenarioFamily, ...] = (
    ScenarioFamily("highway-dense", FamilyKind.NOMINAL,
                   "Dense four-lane highway traffic (16-24 IDM vehicles) around the ego.", _SUCCESS,
                   _FAMILIES + "HighwayDenseEnv"),
    ScenarioFamily("merge-ramp", FamilyKind.NOMINAL,
                   "Three-lane highway with on-ramp traffic merging into the right lane.", _SUCCESS,
                   _FAMILIES + "MergeRampEnv"),
    ScenarioFamily("stalled-reveal", FamilyKind.LONG_TAIL,
                   "On a wet road (the ego brakes at 4-5 m/s2 at most) the lead changes lanes late (6-20 m before it) and "
                   "reveals a broken-down car standing in the ego's lane; cars beside the ego keep the escape lanes busy; "
                   "under line-of-sight observation the car is hidden until the lead moves away.",
                   _SUCCESS, _FAMILIES + "StalledRevealEnv"),
    ScenarioFamily("cut-in", FamilyKind.LONG_TAIL,
                   "A car in the next lane cuts in abruptly a few metres ahead and then brakes.",
                   _SUCCESS, _FAMILIES + "CutInEnv"),
    ScenarioFamily("hard-brake", FamilyKind.LONG_TAIL,
                   "A stop wave on a wet road: the traffic ahead in every lane brakes hard (8-9.5 m/s2) to a "
                   "stop while the ego can brake at only 3.5-4.5 m/s2; then it drives on.",
                   _SUCCESS, _FAMILIES + "HardBrakeEnv"),
    ScenarioFamily("construction-zone", FamilyKind.LONG_TAIL,
                   "The ego's lane is closed by cones ahead while dense traffic fills the open lanes.",
                   _SUCCESS, _FAMILIES + "ConstructionZoneEnv"),
    ScenarioFamily("merge-aggressive", FamilyKind.LONG_TAIL,
                   "A car on the on-ramp merges into the ego's lane without yielding.", _SUCCESS,
                   _FAMILIES + "MergeAggressiveEnv"),
    ScenarioFamily("sudden-obstacle", FamilyKind.LONG_TAIL,
                   "An object steps into the ego's lane at short notice from behind a van parked on the "
                   "shoulder; under line-of-sight observation it is hidden by the van until it emerges.",
                   _SUCCESS, _FAMILIES + "SuddenObstacleEnv"),
    ScenarioFamily("jam-tail", FamilyKind.LONG_TAIL,
                   "The tail of a stopped queue, hidden by a lead that changes lanes late; the queue "
                   "moves off after some seconds, and the neighbouring lanes are queued too.",
                   _SUCCESS, _FAMILIES + "JamTailEnv"),
)


def _import_attr(path: str, what: str, expected: str):
    """The attribute at ``"package.module:attribute"``; a config error names ``what`` and the path."""
    module_name, sep, attr = path.partition(":")
    if not sep or not module_name or not attr:
        raise ConfigError([f"{what}: {path!r} is not an import path; expected '{expected}'"])
    try:
        return getattr(importlib.import_module(module_name), attr)
    except Exception as exc:  # a user module may fail in any way while importing
        raise ConfigError([f"{what}: cannot import {path!r}: {type(exc).__name__}: {exc}"]) from exc


@functools.cache
def _import_env(path: str) -> type[CorevlaEnv]:
    """The env class at ``"package.module:Class"``, which must subclass :class:`CorevlaEnv`."""
    from corevla.scenarios.base import CorevlaEnv

    cls = _import_attr(path, "env_class", "package.module:Class")
    if not (isinstance(cls, type) and issubclass(cls, CorevlaEnv)):
        raise ConfigError([f"env_class {path!r} gave {cls!r}; expected a subclass of corevla.scenarios.CorevlaEnv"])
    return cls


def load_user_family(path: str) -> ScenarioFamily:
    """Import a user family from ``"package.module:attribute"``.

    The attribute is a :class:`ScenarioFamily`, or a callable returning one.
    """
    obj = _import_attr(path, "scenarios.extra", "package.module:attribute")
    try:
        family = obj() if callable(obj) and not isinstance(obj, ScenarioFamily) else obj
    except Exception as exc:  # the user's factory may fail in any way too
        raise ConfigError([f"scenarios.extra: {path!r} failed when called: {type(exc).__name__}: {exc}"]) from exc
    if not isinstance(family, ScenarioFamily):
        raise ConfigError([f"scenarios.extra: {path!r} gave {type(family).__name__}; expected a ScenarioFamily"])
    from corevla.scenarios.base import CorevlaEnv

    try:
        env_class = family.env_type()
    except ConfigError as exc:
        raise ConfigError([f"scenarios.extra: {path!r}: {p}" for p in exc.problems]) from None
    if not (isinstance(env_class, type) and issubclass(env_class, CorevlaEnv)):
        raise ConfigError([f"scenarios.extra: {path!r}: env_class must subclass corevla.scenarios.CorevlaEnv"])
    return ScenarioFamily(**{**family.__dict__, "source": path})


class ScenarioSuite:
    """The families known to a run: the built-ins plus the user's own."""

    def __init__(self, families: tuple[ScenarioFamily, ...] | list[ScenarioFamily]) -> None:
        self._by_name: dict[str, ScenarioFamily] = {}
        for fam in families:
            if fam.name in self._by_name:
                raise ConfigError([f"scenario family {fam.name!r} is defined twice"])
            self._by_name[fam.name] = fam

    @classmethod
    def default(cls, extra: list[str] | tuple[str, ...] = ()) -> ScenarioSuite:
        return cls([*BUILTIN_FAMILIES, *(load_user_family(p) for p in extra)])

    def names(self) -> list[str]:
        return list(self._by_name)

    def __iter__(self):
        return iter(self._by_name.values())

    def get(self, name: str) -> ScenarioFamily:
        """The family called ``name``; a :class:`~corevla.errors.NotFoundError` names the known ones."""
        try:
            return self._by_name[name]
        except KeyError:
            import difflib

            known = self.names()
            close = difflib.get_close_matches(name, known, n=3)
            hint = f"; known families: {', '.join(known)}." + (f" Did you mean {', '.join(close)}?" if close else "")
            raise NotFoundError("scenario family", name, known, hint=hint) from None

    def by_kind(self, kind: FamilyKind) -> list[ScenarioFamily]:
        return [f for f in self if f.kind is kind]

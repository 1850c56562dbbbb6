"""Scenario suite: highway-env families with seeded instances and line-of-sight observation.

The suite (family names, kinds, seed sets) imports no simulator; the env classes and the
observation import highway-env when first used, so that checking a config or listing the
families stays fast.
"""

from corevla.scenarios.suite import (
    BUILTIN_FAMILIES,
    FamilyKind,
    ScenarioFamily,
    ScenarioSuite,
    SeedSets,
    deep_merge,
)

ACTIONS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")

#: names this package gives from the modules that import highway-env, imported on first use
_LAZY = {"LANE_WIDTH": "base", "TARGET_SPEEDS": "base", "CorevlaEnv": "base",
         "FEATURES": "observation", "OcclusionKinematicsObservation": "observation"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"corevla.scenarios.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'corevla.scenarios' has no attribute {name!r}")


__all__ = [
    "ACTIONS", "BUILTIN_FAMILIES", "FEATURES", "LANE_WIDTH", "TARGET_SPEEDS", "CorevlaEnv",
    "FamilyKind", "OcclusionKinematicsObservation", "ScenarioFamily", "ScenarioSuite", "SeedSets",
    "deep_merge",
]

"""Scenario suite: highway-env families with seeded instances and line-of-sight observation."""

from corevla.scenarios.base import LANE_WIDTH, TARGET_SPEEDS, CorevlaEnv
from corevla.scenarios.observation import FEATURES, OcclusionKinematicsObservation
from corevla.scenarios.suite import (
    BUILTIN_FAMILIES,
    FamilyKind,
    ScenarioFamily,
    ScenarioSuite,
    SeedSets,
    deep_merge,
)

ACTIONS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")

__all__ = [
    "ACTIONS", "BUILTIN_FAMILIES", "FEATURES", "LANE_WIDTH", "TARGET_SPEEDS", "CorevlaEnv",
    "FamilyKind", "OcclusionKinematicsObservation", "ScenarioFamily", "ScenarioSuite", "SeedSets",
    "deep_merge",
]

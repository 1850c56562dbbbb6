"""The two process-wide switches of the scenarios, set from the config and read by the envs.

Each lives in an environment variable, so child processes started afterwards inherit it. They
are here, apart from the modules that use them, because setting them (every ``load_config``
does) must not import the simulator.

- ``COREVLA_OBSERVATION``: the observation settings (see :mod:`corevla.scenarios.observation`);
- ``COREVLA_FAST_ROAD``: the fast road or the stock one (see :mod:`corevla.scenarios.road`).
"""

from __future__ import annotations

import json
import os

OBSERVATION_VAR = "COREVLA_OBSERVATION"
#: The observation every family uses by default: 8 slots (the ego included) over the last 5
#: policy steps (2.5 s at 2 Hz), within 150 m, in line of sight only.
DEFAULT_OBSERVATION = {"vehicles": 8, "frames": 5, "range": 150.0, "occlusion": True}
#: Settings an env config holds only when they are on (so the default config, its replay keys and
#: the checkpoints trained on it stay as they were before the setting existed).
OPTIONAL_OBSERVATION = {"ego_target_speed": False}


def observation_config() -> dict:
    """The observation settings envs made in this process use (the env config's ``observation``)."""
    raw = os.environ.get(OBSERVATION_VAR, "").strip()
    if not raw:
        return dict(DEFAULT_OBSERVATION)
    try:
        over = json.loads(raw)
    except ValueError:
        over = None
    if not isinstance(over, dict) or set(over) - set(DEFAULT_OBSERVATION) - set(OPTIONAL_OBSERVATION):
        from corevla.errors import ConfigError

        raise ConfigError([f"{OBSERVATION_VAR}={raw!r}: expected a JSON object with keys among "
                           f"{sorted({**DEFAULT_OBSERVATION, **OPTIONAL_OBSERVATION})}"])
    out = {**DEFAULT_OBSERVATION, **over}
    return {k: v for k, v in out.items() if k not in OPTIONAL_OBSERVATION or v != OPTIONAL_OBSERVATION[k]}


def use_observation(settings: dict) -> None:
    """Set the process-wide observation (child processes started afterwards inherit it)."""
    os.environ[OBSERVATION_VAR] = json.dumps({k: settings[k] for k in sorted(settings)})


FAST_ROAD_VAR = "COREVLA_FAST_ROAD"


def fast_road_enabled() -> bool:
    """Whether envs made in this process use :class:`FastRoad` (the default) or the stock road."""
    value = os.environ.get(FAST_ROAD_VAR, "1").strip().lower()
    if value in ("1", "true", "yes", "on", ""):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    from corevla.errors import ConfigError

    raise ConfigError([f"{FAST_ROAD_VAR}={value!r}: expected 1 or 0 (true/false, on/off)"])


def use_fast_road(enabled: bool) -> None:
    """Set the process-wide switch (child processes started afterwards inherit it)."""
    os.environ[FAST_ROAD_VAR] = "1" if enabled else "0"

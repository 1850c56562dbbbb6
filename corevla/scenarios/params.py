"""Scenario parameters as declared distributions.

Each family declares the parameters it samples per seed (:class:`Param`: a name, a
distribution, its bounds and units) in the order they are drawn; :func:`draw` draws them from
the seed's generator exactly as the family's code once did, call for call, so that every config
and every trajectory digest stays what it was. The family then turns the values into its config
(``CorevlaEnv.scenario_from``). Declared, the parameters can be listed (``corevla scenarios show
FAMILY``), and a sampler other than the nominal one (a proposal concentrated where failures
happen) can draw them, with the likelihood ratio :func:`log_density` gives.

This module imports no simulator: listing the parameters needs none.

Example:
    >>> import numpy as np
    >>> p = Param("ego.speed", Dist.UNIFORM, 21.0, 25.0, units="m/s", doc="the ego's initial speed")
    >>> 21.0 <= draw((p,), np.random.default_rng(0))["ego.speed"] < 25.0
    True
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np


class Dist(enum.StrEnum):
    UNIFORM = "uniform"  # a float in [low, high), rounded to ``decimals``
    INTEGER = "integer"  # an int in [low, high)
    CHOICE = "choice"  # one of ``values``, each as likely
    BERNOULLI = "bernoulli"  # True with probability ``p``


@dataclass(frozen=True)
class Param:
    """One parameter a family draws per seed.

    ``present`` (optional parameters): the probability that it is drawn at all; a coin is
    tossed first and, when it fails, the value is None (the draw after it is skipped).
    """

    name: str  # dotted: where it goes in the config, or a family's own name for a derived value
    dist: Dist
    low: float | None = None
    high: float | None = None
    values: tuple = ()
    p: float | None = None
    present: float | None = None
    units: str = ""
    doc: str = ""
    decimals: int = 3

    def __post_init__(self) -> None:
        bounded = self.dist in (Dist.UNIFORM, Dist.INTEGER)
        if bounded and not (self.low is not None and self.high is not None and self.low < self.high):
            raise ValueError(f"parameter {self.name}: a {self.dist} needs low < high, got {self.low}, {self.high}")
        if self.dist is Dist.CHOICE and not self.values:
            raise ValueError(f"parameter {self.name}: a choice needs values")
        if self.dist is Dist.BERNOULLI and not (self.p is not None and 0.0 <= self.p <= 1.0):
            raise ValueError(f"parameter {self.name}: a bernoulli needs p in [0, 1], got {self.p}")
        if self.present is not None and not 0.0 < self.present <= 1.0:
            raise ValueError(f"parameter {self.name}: present must be in (0, 1], got {self.present}")

    def draw(self, rng: np.random.Generator) -> Any:
        """One value, with the generator calls the families always made."""
        if self.present is not None and not rng.random() < self.present:
            return None
        if self.dist is Dist.UNIFORM:
            return round(float(rng.uniform(self.low, self.high)), self.decimals)
        if self.dist is Dist.INTEGER:
            return int(rng.integers(int(self.low), int(self.high)))
        if self.dist is Dist.CHOICE:
            return rng.choice(list(self.values)).item()
        return bool(rng.random() < self.p)

    def log_density(self, value: Any) -> float:
        """log of the nominal density (uniform: per unit) or mass of ``value``; −inf outside the
        support."""
        lp = 0.0
        if self.present is not None:
            if value is None:
                return math.log1p(-self.present) if self.present < 1.0 else -math.inf
            lp = math.log(self.present)
        elif value is None:
            return -math.inf
        if self.dist is Dist.UNIFORM:
            # rounding keeps the value within a half-step of [low, high)
            half = 0.5 * 10.0 ** -self.decimals
            inside = self.low - half <= float(value) <= self.high + half
            return lp - math.log(self.high - self.low) if inside else -math.inf
        if self.dist is Dist.INTEGER:
            ok = float(value).is_integer() and self.low <= value < self.high
            return lp - math.log(self.high - self.low) if ok else -math.inf
        if self.dist is Dist.CHOICE:
            return lp - math.log(len(self.values)) if value in self.values else -math.inf
        if value not in (True, False):
            return -math.inf
        q = self.p if value else 1.0 - self.p
        return lp + math.log(q) if q > 0 else -math.inf

    def describe(self) -> dict[str, Any]:
        """The declaration as plain data (for ``corevla scenarios show``)."""
        if self.dist is Dist.UNIFORM:
            support = f"[{self.low:g}, {self.high:g})"
        elif self.dist is Dist.INTEGER:
            support = f"{{{int(self.low)}, …, {int(self.high) - 1}}}"
        elif self.dist is Dist.CHOICE:
            support = "{" + ", ".join(str(v) for v in self.values) + "}"
        else:
            support = f"P(true) = {self.p:g}"
        if self.present is not None:
            support += f", drawn with probability {self.present:g} (else none)"
        return {"name": self.name, "distribution": self.dist.value, "support": support, "units": self.units,
                "doc": self.doc}


def draw(params: Sequence[Param], rng: np.random.Generator) -> dict[str, Any]:
    """Every parameter, in declaration order, from ``rng``: name → value."""
    return {p.name: p.draw(rng) for p in params}


def log_density(params: Sequence[Param], values: dict[str, Any]) -> float:
    """log of the nominal joint density of ``values`` (the parameters are independent)."""
    missing = [p.name for p in params if p.name not in values]
    if missing:
        raise ValueError(f"values lack the parameter(s) {', '.join(missing)}")
    return float(sum(p.log_density(values[p.name]) for p in params))

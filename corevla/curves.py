"""Training curves: every optimiser step's losses and metrics, through torchrl's loggers.

The pre-stage writes ``<workdir>/learner/pretrain/curves/``, a round its round folder's
``curves/`` (``<workdir>/learner/rounds/<round id>/curves/``). ``learner.curves`` says how:

- ``auto`` (the default): CSV, and TensorBoard event files beside them when ``tensorboard`` is
  installed (``pip install tensorboard``; then ``tensorboard --logdir <folder>``);
- ``csv``: torchrl's :class:`~torchrl.record.loggers.csv.CSVLogger` alone, one file per curve,
  ``<folder>/<fit>/scalars/<name>.csv``, a ``step,value`` line per step;
- ``tensorboard``: TensorBoard alone (an error names the missing package);
- ``off``: nothing.

A fit is one call of :func:`learner.train.fit_bc` or :func:`learner.train.dpo_round` (the
pre-stage's first fit is ``bc``, its DAgger rounds ``dagger-1``, …; a round's fit is
``round``). :func:`read_curves` reads the CSV files back; ``corevla view --round N`` plots
them beside the round's gate.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import Any

from corevla.errors import ConfigError

KINDS = ("auto", "csv", "tensorboard", "off")
CURVES_DIR = "curves"  # under a round's folder and under <workdir>/learner/pretrain/


class Curves:
    """The loggers of one fit under ``folder``. Call it with a step's metrics."""

    def __init__(self, folder: Path, fit: str, kind: str = "auto") -> None:
        if kind not in KINDS:
            raise ConfigError([f"learner.curves: {kind!r}: expected one of {', '.join(KINDS)}"])
        self.loggers: list[Any] = []
        self.step = 0
        if kind == "off":
            return
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        have_tb = importlib.util.find_spec("tensorboard") is not None
        if kind == "tensorboard" and not have_tb:
            raise ConfigError(["learner.curves: tensorboard: the tensorboard package is not installed "
                               "(pip install tensorboard), or use csv"])
        if kind in ("auto", "csv"):
            from torchrl.record.loggers.csv import CSVLogger

            self.loggers.append(CSVLogger(fit, log_dir=str(folder)))
        if kind == "tensorboard" or (kind == "auto" and have_tb):
            from torchrl.record.loggers.tensorboard import TensorboardLogger

            self.loggers.append(TensorboardLogger(fit, log_dir=str(folder / "tensorboard")))

    def __call__(self, metrics: dict[str, float]) -> None:
        """Log one optimiser step's metrics (finite numbers only) at the next step."""
        self.step += 1
        for name, value in metrics.items():
            v = float(value)
            if math.isfinite(v):
                for lg in self.loggers:
                    lg.log_scalar(name, v, step=self.step)

    def close(self) -> None:
        for lg in self.loggers:
            flush = getattr(lg, "flush", None) or getattr(getattr(lg, "experiment", None), "flush", None)
            if flush is not None:
                flush()


def read_curves(folder: Path) -> dict[str, dict[str, list[tuple[int, float]]]]:
    """The CSV curves under ``folder``: fit → curve name → [(step, value)], in step order. A line
    that does not parse is left out (a run killed mid-write)."""
    out: dict[str, dict[str, list[tuple[int, float]]]] = {}
    folder = Path(folder)
    if not folder.is_dir():
        return out
    for path in sorted(folder.glob("*/scalars/**/*.csv")):
        fit = path.relative_to(folder).parts[0]
        name = path.relative_to(folder / fit / "scalars").with_suffix("").as_posix()
        rows = []
        for line in path.read_text().splitlines():
            try:
                step, value = line.split(",")
                rows.append((int(step), float(value)))
            except ValueError:
                continue
        out.setdefault(fit, {})[name] = sorted(rows)
    return out

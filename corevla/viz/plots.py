"""The reports' plots (matplotlib, Agg, PNG): the gate's forest plot and the loop's rounds.

- :func:`gate_forest`: every gate cell's effect (candidate − champion) with its interval, the
  non-inferiority margin, coloured by the decision: ``gate.png`` beside ``gate.md``.
- :func:`round_history`: success and driving score per family per round, candidate and
  champion, and the takeover rate per round: ``rounds.png`` beside each ``round.md``.
- :func:`load_rounds`: the rounds of a loop folder as these plots (and ``corevla view
  --round``) read them.

Each function writes its PNG atomically and returns its path; a plot with nothing to draw is
not written (None).
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import Any

__all__ = ["gate_forest", "load_rounds", "round_history"]

_DECISION_COLORS = {"non-inferior": "#2a9d55", "inferior": "#d1362f", "open": "#8a8a8a"}


def _figure(*args, **kw):
    import matplotlib

    matplotlib.use("Agg")  # headless, and the same PNG everywhere
    import matplotlib.pyplot as plt

    return plt, *plt.subplots(*args, **kw)


def _save(plt, fig, path: Path) -> Path:
    from corevla.durable import write_file_atomic

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    write_file_atomic(Path(path), buf.getvalue())
    return Path(path)


def gate_forest(gate: dict[str, Any], path: Path) -> Path | None:
    """The forest plot of a gate report (``gate.json``'s document, or ``GateResult.to_json()``)."""
    cells = [c for c in gate.get("cells", []) + gate.get("pooled", []) if c.get("n")]
    if not cells:
        return None
    plt, fig, ax = _figure(figsize=(7.5, 0.38 * len(cells) + 1.6))
    for i, c in enumerate(reversed(cells)):
        delta, low, high = (float(c.get(k, math.nan)) for k in ("delta", "low", "high"))
        color = _DECISION_COLORS.get(c.get("decision"), "#8a8a8a")
        ax.plot([low, high], [i, i], color=color, lw=2.2, solid_capstyle="butt")
        ax.plot([delta], [i], "o", color=color, ms=6)
        ax.plot([-float(c["margin"])] * 2, [i - 0.35, i + 0.35], color="#444444", lw=1.0, ls=":")
    labels = [f"{c['family']} / {c['metric']}" + (f" (via {c['via']})" if c.get("via") else "") + f"  n={c['n']}"
              for c in reversed(cells)]
    ax.set_yticks(range(len(cells)), labels, fontsize=8)
    ax.axvline(0.0, color="#222222", lw=0.8)
    ax.set_xlabel("candidate − champion (dotted: −margin; interval two-sided 1 − 2α)")
    sup = gate.get("superiority") or {}
    ax.set_title(f"gate: {gate.get('verdict', '?')} — {gate.get('candidate', '?')} against {gate.get('baseline', '?')}"
                 + (f"\nlong tail success Δ {sup['delta']:+.3f} [{sup['low']:+.3f}, {sup['high']:+.3f}]"
                    if sup.get("n") else ""), fontsize=9)
    handles = [plt.Line2D([], [], color=col, marker="o", lw=2, label=d) for d, col in _DECISION_COLORS.items()]
    ax.legend(handles=handles, fontsize=7, loc="lower right")
    ax.grid(axis="x", alpha=0.3)
    return _save(plt, fig, path)


def load_rounds(loop_dir: Path, upto: int | None = None) -> list[dict[str, Any]]:
    """The done rounds of a loop folder (``round-N/round.json`` and ``gate.json``), oldest first:
    ``{"number", "state" (round.json), "gate" (gate.json or None), "families": {family: {"candidate":
    {metric: mean}, "champion": {...}}}}``."""
    out = []
    for folder in sorted(Path(loop_dir).glob("round-*"), key=lambda p: int(p.name.split("-")[-1])
                         if p.name.split("-")[-1].isdigit() else -1):
        if not folder.name.split("-")[-1].isdigit() or not (folder / "round.json").is_file():
            continue
        n = int(folder.name.split("-")[-1])
        if upto is not None and n > upto:
            continue
        state = json.loads((folder / "round.json").read_text())
        gate = json.loads((folder / "gate.json").read_text()) if (folder / "gate.json").is_file() else None
        fams: dict[str, dict] = {}
        for c in (gate or {}).get("cells", []):
            f = fams.setdefault(c["family"], {"candidate": {}, "champion": {}})
            if c.get("n"):
                f["candidate"][c["metric"]] = c["candidate"]
                f["champion"][c["metric"]] = c["baseline"]
        out.append({"number": n, "state": state, "gate": gate, "families": fams, "folder": str(folder)})
    return out


def round_history(rounds: list[dict[str, Any]], path: Path) -> Path | None:
    """Success and driving score per family per round (candidate solid, champion dashed) and the
    takeover rate of each round's collection (flagged / episodes)."""
    if not rounds:
        return None
    import matplotlib

    plt, fig, axes = _figure(1, 3, figsize=(13, 3.8))
    families = sorted({f for r in rounds for f in r["families"]})
    cmap = matplotlib.colormaps["tab10"]
    for ax, metric, title in ((axes[0], "success", "success on the gate seeds"),
                              (axes[1], "driving_score", "driving score on the gate seeds")):
        drawn = False
        for i, fam in enumerate(families):
            for who, ls in (("candidate", "-"), ("champion", "--")):
                pts = [(r["number"], r["families"][fam][who][metric]) for r in rounds
                       if fam in r["families"] and metric in r["families"][fam][who]]
                if pts:
                    drawn = True
                    ax.plot(*zip(*pts), ls, marker="o" if who == "candidate" else None, color=cmap(i % 10),
                            label=fam if who == "candidate" else None, lw=1.6)
        ax.set_title(title + ("" if drawn else " (not gated)"), fontsize=9)
        ax.set_xlabel("round")
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower left", title="candidate —, champion --", title_fontsize=7)
    rates = [(r["number"], r["state"].get("flagged", 0) / r["state"]["episodes"]) for r in rounds
             if r["state"].get("episodes")]
    if rates:
        axes[2].bar(*zip(*rates), color="#d1762f")
    axes[2].set_title("takeover rate in collection (flagged / episodes)" + ("" if rates else ": not counted"),
                      fontsize=9)
    axes[2].set_xlabel("round")
    axes[2].set_ylim(0, 1)
    axes[2].grid(axis="y", alpha=0.3)
    for ax in axes:
        ax.set_xticks([r["number"] for r in rounds])
    verdicts = ", ".join(f"{r['number']}: {r['state'].get('verdict') or '-'}" for r in rounds)
    fig.suptitle(f"rounds ({verdicts})", fontsize=9)
    return _save(plt, fig, path)


def grouped_bars(groups: list[str], series: dict[str, list[float]], path: Path, *, title: str, ylabel: str,
                 ylim: tuple[float, float] | None = None, labels: dict[str, list[str]] | None = None) -> Path:
    """A grouped bar chart: one group per entry of ``groups``, one bar per series (same order),
    with an optional text label over each bar (the benchmarks' comparisons)."""
    import numpy as np

    plt, fig, ax = _figure(figsize=(max(6.0, 0.9 * len(groups) * max(1, len(series)) ** 0.5 + 2), 3.8))
    width = 0.8 / max(1, len(series))
    x = np.arange(len(groups))
    for i, (name, values) in enumerate(series.items()):
        bars = ax.bar(x + (i - (len(series) - 1) / 2) * width, values, width, label=name)
        for bar, text in zip(bars, (labels or {}).get(name, [])):
            ax.annotate(text, (bar.get_x() + bar.get_width() / 2, bar.get_height()), ha="center", va="bottom",
                        fontsize=6, xytext=(0, 1), textcoords="offset points")
    ax.set_xticks(x, groups, fontsize=8, rotation=20 if len(groups) > 4 else 0, ha="right" if len(groups) > 4 else "center")
    ax.set_ylabel(ylabel)
    if ylim:
        ax.set_ylim(*ylim)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    return _save(plt, fig, path)

"""A round of the loop as a Rerun recording: its families' results across the rounds so far.

On the ``round`` timeline (sequence: the round number), ``rounds/success/FAMILY/{candidate,
champion}`` and ``rounds/driving_score/...`` (the gate's means on its seeds), the takeovers
per round and the takeover rate of the collection; a Markdown document with round N's table,
its verdict and, per takeover used, the command that views it; and the round's training curves
(``learner/<group>/round/…`` on the ``step`` timeline, :mod:`corevla.curves`) where the learner's
round folder is on this machine.
"""

from __future__ import annotations

from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from corevla.viz.episode import APP_ID, ViewError
from corevla.viz.plots import load_rounds

__all__ = ["round_markdown", "view_round"]


def round_markdown(r: dict) -> str:
    st = r["state"]
    lines = [f"# Round {r['number']}: {st.get('verdict') or '-'}", "",
             f"champion {st.get('champion') or '-'}, candidate {st.get('candidate') or '-'}"
             + (f", promoted {st['promoted']}" if st.get("promoted") else ""), "",
             "| family | metric | candidate | champion | Δ [interval] | p non-inferior (level) | decision |",
             "|---|---|---|---|---|---|---|"]
    for c in (r.get("gate") or {}).get("cells", []):
        if c.get("n"):
            level = f" ({c['level']:.4f})" if isinstance(c.get("level"), float) else ""  # reports before it had one
            lines.append(f"| {c['family']} | {c['metric']} | {c['candidate']:.3f} | {c['baseline']:.3f} | "
                         f"{c['delta']:+.3f} [{c['low']:+.3f}, {c['high']:+.3f}] | {c['p_noninferior']:.4f}{level} | "
                         f"{c['decision']} |")
    tks = st.get("takeovers") or []
    lines += ["", f"## Takeovers used ({len(tks)})", "",
              *(f"- `{t}`: `corevla view --takeover {t}`" for t in tks)]
    if st.get("episodes"):
        lines += ["", f"Collection: {st.get('flagged', 0)} flagged in {st['episodes']} episodes."]
    return "\n".join(lines) + "\n"


def view_round(loop_dir: Path, number: int) -> tuple[rr.RecordingStream, rrb.Blueprint, list[dict]]:
    """Rounds 1..``number`` of a loop folder (``<workdir>/loop``) as a recording."""
    rounds = load_rounds(loop_dir, upto=number)
    if not any(r["number"] == number for r in rounds):
        have = [r["number"] for r in load_rounds(loop_dir)]
        raise ViewError(f"round {number}: no report in {loop_dir} (done rounds: {have or 'none'}; a round's report "
                        f"is round-N/round.json, written when the round is done)")
    rec = rr.RecordingStream(APP_ID, recording_id=f"round-{number}-{Path(loop_dir).resolve().parent.name}")
    for r in rounds:
        rec.set_time("round", sequence=r["number"])
        for fam, who in r["families"].items():
            for side in ("candidate", "champion"):
                for metric, value in who[side].items():
                    if metric in ("success", "driving_score"):
                        rec.log(f"rounds/{metric}/{fam}/{side}", rr.Scalars(float(value)))
        st = r["state"]
        rec.log("rounds/takeovers", rr.Scalars(float(len(st.get("takeovers") or []))))
        if st.get("episodes"):
            rec.log("rounds/takeover_rate", rr.Scalars(st.get("flagged", 0) / st["episodes"]))
    last = next(r for r in rounds if r["number"] == number)
    rec.log("round/report", rr.TextDocument(round_markdown(last), media_type=rr.MediaType.MARKDOWN), static=True)
    curves = log_curves(rec, round_curves(last))
    views = [rrb.TimeSeriesView(origin="rounds/success", name="success per family (gate seeds)"),
             rrb.TimeSeriesView(origin="rounds/driving_score", name="driving score per family")]
    if curves:  # the round's training curves, one view per kind of value
        views.append(rrb.Vertical(*[rrb.TimeSeriesView(origin=f"learner/{group}", name=f"round {number}: {group}")
                                    for group in curves]))
    bp = rrb.Blueprint(rrb.Horizontal(
        rrb.Vertical(*views),
        rrb.Vertical(rrb.TextDocumentView(origin="round/report", name=f"round {number}"),
                     rrb.TimeSeriesView(origin="rounds", contents=["rounds/takeovers", "rounds/takeover_rate"],
                                        name="takeovers and takeover rate"))), collapse_panels=True)
    return rec, bp, rounds


def round_curves(r: dict) -> dict:
    """The training curves of a loop round's candidate (:func:`corevla.curves.read_curves` of its
    learner round folder, where this machine has it; {} otherwise)."""
    from corevla.curves import CURVES_DIR, read_curves

    folder = ((r.get("state") or {}).get("learner") or {}).get("round_dir")
    return read_curves(Path(folder) / CURVES_DIR) if folder else {}


def log_curves(rec: rr.RecordingStream, curves: dict) -> list[str]:
    """Log curves (fit → name → [(step, value)]) on the ``step`` timeline as ``learner/<group>/<fit>/<rest>``,
    grouped by the name's first part (``loss``, ``rewards``, ``kl`` …); returns the groups."""
    groups: list[str] = []
    for fit, named in curves.items():
        for name, points in named.items():
            group, _, rest = name.partition("/")
            path = f"learner/{group}/{fit}" + (f"/{rest}" if rest else "")
            if group not in groups:
                groups.append(group)
            for step, value in points:
                rec.set_time("step", sequence=step)
                rec.log(path, rr.Scalars(value))
    return groups

"""The gate's reports: Markdown (with the forest plot), JSON and JUnit, and the step summary of a
CI job. Pure functions of a :class:`orchestrator.gate.GateResult`."""

from __future__ import annotations

import json
import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from corevla.errors import BadInputError
from corevla.registry_api import GateVerdict
from orchestrator.gate import Cell, GateResult


def render_markdown(res: GateResult) -> str:
    g = res.suite.gate
    head = {GateVerdict.PROMOTE: "✅ PROMOTE", GateVerdict.REJECT: "❌ REJECT",
            GateVerdict.INCONCLUSIVE: "⚠️ INCONCLUSIVE"}[res.verdict]
    lines = [f"# Gate: {res.candidate} against {res.baseline} — {head}", "",
             *[f"- {r}" for r in res.reasons], "",
             f"{res.episodes} episodes in {len(res.looks)} look(s), {res.wall_s:.0f} s; suite `{res.suite.name}` "
             f"({res.suite.seed_set} seeds, at most {g.max_seeds} per family, {g.look_seeds} per look), "
             f"alpha {g.alpha:g} per side, margins success {g.margins.success:g}, driving score "
             f"{g.margins.driving_score:g}" + _nominal_margins(g) + ". Intervals: paired bootstrap, {1 - 2 * g.alpha:.0%} two-sided, at the full "
             f"alpha: they describe the effect. The decisions are the tests': a cell is decided at a look when "
             f"its p-value is at most that look's share of alpha (level; the rejection side's Holm procedure "
             f"divides it further among the open cells), so a cell whose interval clears the margin may stay "
             f"open. Looks: " + ", ".join(f"{x['look']} (seeds < {x['seeds']}, level {x['alpha_increment']:.4f})"
                                         for x in res.looks if x["look"] >= 1) + ". "
             "Detects (80%): the smallest loss the cell's rejection test would have seen with 80% power on "
             "the pairs it had, at the last look's first Holm step (its level in brackets): what "
             "\"non-inferior\" could not rule out.", "",
             *([_seeds_line(res.seeds), ""] if res.seeds else []),
             *([_census_line(res), ""] if res.census else []),
             "| family | metric | pairs | candidate | baseline | Δ [interval] | p non-inferior | p inferior | level "
             "| decision | look | detects (80%) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in res.cells + res.pooled + res.drift:
        family = f"{c.family} ({' + '.join(c.members)}, pooled)" if c.members else c.family
        if c in res.drift:
            family = f"against the root {res.root} ({' + '.join(c.members)}, {'census' if c.census else 'pooled'})"
        elif c.census is not None:
            family = f"{c.family} (census)"
        decision = f"{c.decision} via {c.via}" if c.via else c.decision
        lines.append(f"| {family} | {c.metric} | {c.n} | {c.candidate:.3f} | {c.baseline:.3f} | "
                     f"{c.delta:+.3f} [{c.low:+.3f}, {c.high:+.3f}] | {c.p_noninferior:.4f} | {c.p_inferior:.4f} | "
                     f"{c.level:.4f} | {decision} | {c.look or '-'} | {_mde_cell(c)} |")
    s = res.superiority
    lines += ["", f"Better on {', '.join(s.families)} (success, pooled): Δ {s.delta:+.3f} [{s.low:+.3f}, "
                  f"{s.high:+.3f}] over {s.n} pairs, p {s.p:.4f} (level {s.level:.4f}): "
                  f"{'shown' if s.decided else 'not shown'}"
                  + (f" at look {s.look}" if s.look else "") + "."]
    if res.bank:
        lines += ["", f"Regression bank (once, before the random seeds, at alpha × bank_alpha_share = "
                      f"{g.alpha * g.bank_alpha_share:.4f}; H0: the candidate fails at most {g.bank_margin:g} of the cases "
                      f"the baseline passes):", "",
                  "| family | cases the baseline passes | forgotten | p | decision | cases the baseline fails | fixed |",
                  "|---|---|---|---|---|---|---|"]
        for b in res.bank:
            forgot = ", ".join(str(x) for x in b.forgot[:8]) + (" …" if len(b.forgot) > 8 else "")
            lines.append(f"| {b.family} | {b.kept} | {len(b.forgot)}{f' ({forgot})' if forgot else ''} | {b.p:.4f} | "
                         f"{b.decision} | {b.fixes} | {len(b.fixed)} |")
    if res.drift:
        lines += ["", f"Drift: the candidate against the first champion of the baseline's lineage ({res.root}), on the "
                      f"nominal families pooled, within gate.root_margin {g.root_margin:g}: "
                      + ("shown." if all(c.decision == "non-inferior" for c in res.drift) else "not shown.")
                      + " A promotion-side claim only: it bounds what the promotions of a lineage can lose in all."]
    if res.floor is not None:
        f = res.floor
        lines += ["", f"Nominal floor: {f.describe()}." if not f.tested else
                  f"Nominal floor: {'shown' if f.shown else 'not shown'}: {f.describe()} (the exact binomial "
                  f"test, once, at alpha {g.alpha:g}; {f.episodes} episodes driven for it alone)."
                  + (f" Failed: {', '.join(f.failed)}." if f.failed else "")]
    return "\n".join(lines) + "\n"


def _nominal_margins(g) -> str:
    """The nominal families' own margins, where they have them."""
    m, r = g.margins_of(True)
    if (m, r) == g.margins_of(False):
        return ""
    rejected = f"; rejected when shown worse than success {r.success:g}, driving score {r.driving_score:g}" if r else ""
    return f" (nominal families: success {m.success:g}, driving score {m.driving_score:g}{rejected})"


def _census_line(res: GateResult) -> str:
    g = res.suite.gate.census
    def importance(d: dict) -> str:
        imp = d.get("importance")
        if not imp:
            return ""
        return (f", importance-sampled ({imp['why']})" if imp["used"] else
                f", drawn uniformly (importance sampling off: {imp['why']})")

    fams = "; ".join(f"{f}: {d['seeds']} seeds, {d['enumerated']} enumerated, {d['draws']} draws "
                     f"({d['distinct_draws']} distinct) of the {d['sampled']} sampled{importance(d)}"
                     for f, d in res.census.items())
    return (f"Census (orchestrator.gate_census): the baseline's episodes on the first {g.seeds} seeds of each nominal "
            f"family are known (cached by content hash); the candidate drives every seed a reference failed, was "
            f"flagged on or scored below {g.score_below:g} on, and draws from the rest ({fams}). The census cells "
            f"judge that population; their count is the candidate's episodes.")


def _seeds_line(seeds: dict[str, Any]) -> str:
    fams = ", ".join(f"{f} {n}" for f, n in seeds["families"].items())
    line = (f"Seeds: the pairs drove the {seeds['set']} set's seeds from index {seeds['offset']} on (pairs per family: "
            f"{fams}).")
    if seeds["wrapped"]:
        line += (f" **The budget ran past the end of the seed set of {', '.join(seeds['wrapped'])}: seeds were reused "
                 f"from its start.**")
    return line


def _mde_cell(c: Cell) -> str:
    if math.isnan(c.mde):
        return "-"
    return "nothing" if math.isinf(c.mde) else f"−{c.mde:.3f} (at {c.mde_level:.4f})"


def render_junit(res: GateResult) -> bytes:
    """JUnit XML: one test case per family × metric (a failure carries the effect and its
    interval), and the promotion's superiority case in a suite of its own."""
    root = ET.Element("testsuites", name="corevla-gate")
    cells = ET.SubElement(root, "testsuite", name="corevla-gate", tests=str(len(res.cells)),
                          failures=str(sum(c.decision == "inferior" for c in res.cells)),
                          skipped=str(sum(c.decision == "open" for c in res.cells)), time=f"{res.wall_s:.1f}")
    for c in res.cells:
        case = ET.SubElement(cells, "testcase", classname=f"gate.{c.family}", name=c.metric)
        if c.decision == "inferior":
            ET.SubElement(case, "failure", message=f"worse than the margin: {c.describe()}", type="regression")
        elif c.decision == "open":
            ET.SubElement(case, "skipped", message=f"not decided when the gate stopped (look {len(res.looks)}): "
                                                   f"{c.describe()}")
    if res.bank:
        suite = ET.SubElement(root, "testsuite", name="corevla-gate-bank", tests=str(len(res.bank)),
                              failures=str(sum(b.decision == "forgets" for b in res.bank)))
        for b in res.bank:
            case = ET.SubElement(suite, "testcase", classname=f"gate.{b.family}", name="bank")
            if b.decision == "forgets":
                ET.SubElement(case, "failure", type="forgetting", message=f"forgets fixes: {b.describe()}")
    floor_failed = res.floor is not None and res.floor.tested and not res.floor.shown
    drifted = [c for c in res.drift if c.decision != "non-inferior"]
    promo = ET.SubElement(root, "testsuite", name="corevla-gate-promotion",
                          tests=str(1 + int(res.floor is not None) + int(bool(res.drift))),
                          failures=str(int(not res.superiority.decided) + int(floor_failed) + int(bool(drifted))),
                          skipped=str(int(res.floor is not None and not res.floor.tested)))
    case = ET.SubElement(promo, "testcase", classname="gate.promotion", name="better-on-targets")
    if not res.superiority.decided:
        s = res.superiority
        ET.SubElement(case, "failure", type="no-improvement",
                      message=f"not shown better on {', '.join(s.families)}: success Δ {s.delta:+.3f} "
                              f"[{s.low:+.3f}, {s.high:+.3f}] over {s.n} pairs")
    if res.drift:
        case = ET.SubElement(promo, "testcase", classname="gate.promotion", name="within-root-margin")
        if drifted:
            ET.SubElement(case, "failure", type="drift", message=f"not shown within the margin of the root {res.root}: "
                                                              + "; ".join(c.describe() for c in drifted))
    if res.floor is not None:
        case = ET.SubElement(promo, "testcase", classname="gate.promotion", name="nominal-floor")
        if floor_failed:
            ET.SubElement(case, "failure", type="below-floor", message=f"not shown: {res.floor.describe()}")
        elif not res.floor.tested:
            ET.SubElement(case, "skipped", message=res.floor.describe())
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


def writable_folder(path: Path, what: str) -> Path:
    """``path`` created and writable, or a clear error (checked before any episode runs)."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".corevla-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise BadInputError(f"{what} {path}: cannot be written ({exc.strerror or exc})") from None
    return path


def write_reports(res: GateResult, report_dir: Path | None, junit: Path | None) -> None:
    """The Markdown and JSON report, the JUnit file, and the step summary of a CI job
    (``$GITHUB_STEP_SUMMARY``, appended to, when set)."""
    from corevla.durable import write_file_atomic
    from corevla.viz.plots import gate_forest

    md = render_markdown(res)
    if report_dir is not None:
        res.report = str(Path(report_dir) / "gate.md")
        doc = res.to_json()
        plot = gate_forest(doc, Path(report_dir) / "gate.png")
        figure = "\n![each cell's effect with its interval, against the margin](gate.png)\n" if plot else ""
        write_file_atomic(Path(report_dir) / "gate.md", (md + figure).encode())
        write_file_atomic(Path(report_dir) / "gate.json", json.dumps(doc, indent=1, default=str).encode())
    if junit is not None:
        write_file_atomic(junit, render_junit(res))
    summary = os.environ.get("GITHUB_STEP_SUMMARY")
    if summary:
        with open(summary, "a", encoding="utf-8") as fh:
            fh.write(md + "\n")

"""``corevla bench`` (the closed-loop benchmark) and ``corevla gate`` (the regression gate)."""

from __future__ import annotations

import contextlib
import math
from pathlib import Path
from typing import Annotated, Iterator, Optional

import typer
from rich.table import Table

from cli.common import (ConfigOpt, ConnectOpt, JsonOpt, SetOpt, WorkdirOpt, emit_json, err, handle_errors, load_cfg,
                        out, progress_bars, say_to)

SuiteOpt = Annotated[Optional[Path], typer.Option("--suite", help="Suite YAML: families, seed set, seeds, the gate's margins and budget (default: configs/suite.yaml).")]
FamilyOpt = Annotated[Optional[list[str]], typer.Option("--family", help="Only this family (repeatable; overrides the suite's families).")]


def _suite(cfg, path: Path | None, families: list[str] | None, *sets: str):
    from orchestrator.bench import load_suite
    from orchestrator.wiring import suite_of

    extra = [f"families={list(families)}"] if families else []
    return load_suite(path, suite_of(cfg), [*extra, *sets])


@contextlib.contextmanager
def _registry_if_needed(cfg, connect, refs: list[str], needed: bool = False) -> Iterator:
    """The registry, opened only when a reference is neither a built-in nor a checkpoint folder."""
    from orchestrator.wiring import open_registry

    from corevla.errors import BadInputError, NotFoundError
    from corevla.policy import BUILTIN_POLICIES

    others = [r for r in refs if r not in BUILTIN_POLICIES and not Path(r).exists()]
    if not (needed or others):
        yield None
        return
    try:
        ctx = open_registry(cfg, connect, create=False)
        reg = ctx.__enter__()
    except NotFoundError as exc:
        raise BadInputError(f"{', '.join(others) or 'the candidate'}: not a built-in policy ({', '.join(BUILTIN_POLICIES)}) "
                            f"nor a checkpoint folder, so a registry reference; but {exc}") from None
    try:
        yield reg
    finally:
        ctx.__exit__(None, None, None)


def _ci(d: dict, fmt: str = "{:.2f}") -> str:
    if d is None or d.get("mean", d.get("rate")) is None or math.isnan(d.get("mean", d.get("rate", math.nan))):
        return "-"
    v = d.get("mean", d.get("rate"))
    return f"{fmt.format(v)} ({fmt.format(d['low'])}–{fmt.format(d['high'])})"


@handle_errors
def bench(ref: Annotated[str, typer.Argument(metavar="REF", help="idm, constant, random, a checkpoint folder, or a registry reference (@champion, v3).")],
          suite_path: SuiteOpt = None, families: FamilyOpt = None,
          seeds: Annotated[Optional[int], typer.Option(help="Seeds per family (default: the suite's).")] = None,
          bank: Annotated[bool, typer.Option("--bank/--no-bank", help="Record the episodes it fails in the regression bank (the workdir's queue, or the queue service with --connect), when there is one.")] = True,
          connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
          as_json: JsonOpt = False) -> None:
    """Drive a policy on the suite's episodes and score them as Bench2Drive does: success, route completion,
    infractions, driving score, efficiency, comfort, minimum time to collision, per family and overall, with
    Wilson intervals for rates and bootstrap intervals for means."""
    from orchestrator.bench import resolve_policy, run_bench

    cfg = load_cfg(config, set_, workdir)
    suite = _suite(cfg, suite_path, families, *([f"seeds={seeds}"] if seeds is not None else []))
    with _registry_if_needed(cfg, connect, [ref]) as reg:
        policy = resolve_policy(ref, reg)
    say_to(as_json)(f"bench {policy.label}: {len(suite.families) or 'every'} family(ies) × {suite.seeds} "
                    f"{suite.seed_set} seeds, {cfg.learner.processes} processes")
    with progress_bars(as_json, err) as progress:
        res = run_bench(cfg, policy, suite, progress=(lambda d, t: progress("episodes", d, t)) if progress else None)
    with _bank_if_any(cfg, connect, bank, lambda m: None) as queue:  # what it failed becomes a bank case
        if queue is not None:
            from corevla.bank import BankSource
            from orchestrator.gate import bank_outcomes

            queue.bank_record(bank_outcomes([(policy.label, r) for r in res.rows], BankSource.BENCH))
    if as_json:
        emit_json(res.to_json())
        return
    table = Table(title=f"{res.policy} on {res.episodes} {suite.seed_set} episodes ({res.wall_s:.0f} s), 95% intervals",
                  caption="DS driving score, RC route completion, eff. efficiency (ego speed / traffic speed)")
    for col in ("family", "n", "success", "DS", "RC", "eff.", "comfort", "min TTC [s]", "coll./km"):
        table.add_column(col, no_wrap=True)
    for fam, row in res.table.items():
        cpk = row["collisions_per_km"]
        table.add_row(fam, str(row["episodes"]), f"{row['successes']} " + _ci(row["success"], "{:.0%}"),
                      _ci(row["driving_score"]), _ci(row["route_completion"]), _ci(row["efficiency"]),
                      _ci(row["comfort"]), _ci(row["min_ttc"], "{:.1f}"), "-" if cpk is None else f"{cpk:.2f}")
    out.print(table)


@contextlib.contextmanager
def _bank_if_any(cfg, connect, wanted: bool, say) -> Iterator:
    """The queue that holds the regression bank: the workdir's, or the service's with --connect;
    None when not ``wanted`` or when the workdir has no queue (said once)."""
    from corevla.errors import NotFoundError
    from orchestrator.wiring import open_queue

    if not wanted:
        yield None
        return
    try:
        ctx = open_queue(cfg, connect, create=False)
        queue = ctx.__enter__()
    except NotFoundError:
        say("no regression bank: the workdir has no takeover queue (--no-bank says so quietly)")
        yield None
        return
    try:
        yield queue
    finally:
        ctx.__exit__(None, None, None)


@handle_errors
def gate(candidate: Annotated[str, typer.Option(help="The candidate: a registry reference (v7), a checkpoint folder or a built-in.")],
         baseline: Annotated[str, typer.Option(help="What it must be no worse than.")] = "@champion",
         suite_path: SuiteOpt = None, families: FamilyOpt = None,
         report: Annotated[Optional[Path], typer.Option(help="Write gate.md and gate.json into this folder.")] = None,
         junit: Annotated[Optional[Path], typer.Option(help="Write JUnit XML here: one test case per family × metric.")] = None,
         promote: Annotated[bool, typer.Option("--promote", help="On PROMOTE, move champion to the candidate (through the promotion path).")] = False,
         root: Annotated[str, typer.Option(help="What the candidate must also be within gate.root_margin of, on the nominal families: 'lineage' (the first champion of the baseline's lineage, when the baseline is a registry version), 'none', or a reference.")] = "lineage",
         bank: Annotated[bool, typer.Option("--bank/--no-bank", help="Drive the candidate on the regression bank's cases first (the workdir's queue, or the queue service with --connect), and record what both policies did there; without a queue there is no bank.")] = True,
         seed_offset: Annotated[int, typer.Option(min=0, help="Start this far into each family's seed set (0: its first seeds). Gates that decide one after another should not reuse seeds: the loop moves on by the budget every round.")] = 0,
         connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
         as_json: JsonOpt = False) -> None:
    """The regression gate: candidate and baseline drive the same episodes, a batch per look, until every
    family and metric is decided or the budget is spent. Exit 0: promote; 1: reject (a regression); 12:
    inconclusive (never promoted); 2: bad input, before any episode."""
    from corevla.registry_api import CHAMPION
    from orchestrator.bench import resolve_policy
    from orchestrator.gate import lineage_root, record_verdict, run_gate
    from orchestrator.gate_report import writable_folder, write_reports

    cfg = load_cfg(config, set_, workdir)
    suite = _suite(cfg, suite_path, families)
    if report is not None:
        writable_folder(report, "--report")
    if junit is not None:
        writable_folder(junit.parent, "--junit folder")
    say = say_to(as_json)
    refs = [candidate, baseline] + ([root] if root not in ("lineage", "none") else [])
    with _registry_if_needed(cfg, connect, refs, needed=promote) as reg:
        cand, base = resolve_policy(candidate, reg), resolve_policy(baseline, reg)
        if root == "lineage":
            first = lineage_root(base, reg)
        else:
            first = None if root == "none" else resolve_policy(root, reg)
        expect = reg.aliases(cand.record.name).get(f"{cand.record.name}@{CHAMPION}") if (reg and cand.record) else None
        if promote and cand.record is None:
            from corevla.errors import BadInputError

            raise BadInputError(f"--promote: the candidate {cand.label} is not a registry version")
        say(f"gate {cand.label} against {base.label}: {len(suite.families) or 'every'} family(ies), "
            f"{suite.gate.look_seeds} seeds per look up to {suite.gate.max_seeds}, alpha {suite.gate.alpha:g}")
        with _bank_if_any(cfg, connect, bank, say) as queue, progress_bars(as_json, err) as progress:
            res = run_gate(cfg, cand, base, suite, say=say, progress=progress, seed_offset=seed_offset, root=first,
                           bank=queue)
            if queue is not None:
                queue.bank_record(res.outcomes)
        write_reports(res, report, junit)
        if reg is not None:
            record_verdict(res, reg, cand, base, promote=promote, expect=expect)
    if as_json:
        emit_json(res.to_json())
    else:
        style = {"promote": "green", "reject": "red", "inconclusive": "yellow"}[res.verdict.value]
        out.print(f"[bold {style}]{res.verdict.value.upper()}[/]: {res.candidate} against {res.baseline}, "
                  f"{res.episodes} episodes in {len(res.looks)} look(s), {res.wall_s:.0f} s", highlight=False)
        for r in res.reasons:
            out.print(f"  {r}", highlight=False)
        if res.report:
            out.print(f"  report: {res.report}", highlight=False)
        if res.promoted:
            out.print(f"  promoted: {res.promoted}", highlight=False)
    raise typer.Exit(res.exit_code)

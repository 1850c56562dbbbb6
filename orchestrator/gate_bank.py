"""The gate's bank cells: does the candidate keep the fixes its lineage made?

The regression bank (:mod:`corevla.bank`) holds every (family, seed) a policy was seen to fail,
and what each version did on it. Per family of the suite, the gate drives the candidate on the
bank's cases (at most ``gate.bank_cases``, the most recent first) and splits them by the
baseline's outcome, driving the baseline too where the bank does not know it:

- **kept**: cases the baseline passes. The candidate fails one: it has forgotten a fix. The
  cell tests H0: the candidate fails at most ``gate.bank_margin`` of such cases, with the exact
  binomial test, once, at ``alpha · gate.bank_alpha_share``. Rejected: the gate rejects,
  naming the family and the cases.
- **fixed**: cases the baseline fails, and how many of them the candidate passes. Reported,
  never a claim: the cases were chosen by the baseline's failures, so a chance pass on one of them
  is not evidence (regression to the mean).

Error control: the bank's share of alpha is taken off the top of the rejection side before the
random seeds spend theirs (the random seeds' looks spend ``alpha · (1 − bank_alpha_share)``), so
the rejection side's family-wise error stays at ``alpha``. The cases are not a random sample of
the family's distribution but of its hard part, where policies failed; the bank cell's claim is
about that part. It adds no promotion-side claim, so it cannot make a worse candidate more
likely to be promoted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from scipy import stats

from corevla.bank import Bank, BankCase


@dataclass
class BankCell:
    """One family's bank cases, as the gate drove them."""

    family: str
    margin: float
    kept: int = 0  # cases the baseline passes
    forgot: list[int] = field(default_factory=list)  # seeds of kept cases the candidate fails
    fixes: int = 0  # cases the baseline fails
    fixed: list[int] = field(default_factory=list)  # seeds of those the candidate passes
    p: float = 1.0  # H0: the candidate fails at most ``margin`` of the kept cases
    level: float = math.nan
    decision: str = "open"  # forgets | holds (not shown to forget) | open (no kept case)

    @property
    def name(self) -> str:
        return f"{self.family}/bank"

    def describe(self) -> str:
        head = (f"{self.family} bank: forgot {len(self.forgot)} of {self.kept} fix(es) the baseline keeps "
                f"(margin {self.margin:g}, p {self.p:.4f}, level {self.level:.4f})")
        if self.forgot:
            head += ": seeds " + ", ".join(str(s) for s in self.forgot[:12]) + (" …" if len(self.forgot) > 12 else "")
        return head + f"; passes {len(self.fixed)} of the {self.fixes} case(s) the baseline fails"


def bank_plan(bank: Bank, families: list[str], baseline: str, limit: int) -> dict[str, tuple[list[BankCase], list[int]]]:
    """Per family: the cases to drive the candidate on (the most recent ``limit``), and the seeds
    of those whose baseline outcome the bank lacks (the baseline drives them too)."""
    plan = {}
    for f in families:
        cases = sorted(bank.bank_cases(f, limit=100_000), key=lambda c: -c.first_seen)[:limit]
        unknown = [c.seed for c in cases if baseline not in c.failed_by and baseline not in c.passed_by]
        if cases:
            plan[f] = (sorted(cases, key=lambda c: c.seed), unknown)
    return plan


def bank_cells(plan: dict[str, tuple[list[BankCase], list[int]]], rows: dict[tuple[str, str, int], dict[str, Any]],
               baseline: str, margin: float, level: float) -> list[BankCell]:
    """The bank cells from the driven ``rows`` ((who, family, seed) → row; who is candidate or
    baseline), each decided at ``level``."""
    out = []
    for f, (cases, _) in plan.items():
        cell = BankCell(f, margin, level=level)
        for c in cases:
            base = rows.get(("baseline", f, c.seed))
            passed = bool(base["success"]) if base is not None else baseline in c.passed_by
            cand = bool(rows[("candidate", f, c.seed)]["success"])
            if passed:
                cell.kept += 1
                if not cand:
                    cell.forgot.append(c.seed)
            else:
                cell.fixes += 1
                if cand:
                    cell.fixed.append(c.seed)
        if cell.kept:
            cell.p = float(stats.binom.sf(len(cell.forgot) - 1, cell.kept, margin))
            cell.decision = "forgets" if cell.p <= level else "holds"
        out.append(cell)
    return out

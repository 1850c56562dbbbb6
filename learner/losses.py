"""The refinement losses: preference (DPO and its IPO / hinge variants), the behaviour-cloning
anchor and the KL term against the frozen reference.

For a pair (s, a+, a-) with log-probabilities under the policy (pi) and the reference (ref),
the implicit reward margin is h = (log pi(a+) - log pi(a-)) - (log ref(a+) - log ref(a-)).

- ``sigmoid`` (DPO, Rafailov et al. 2023), with label smoothing eps (conservative DPO):
  ``-(1 - eps) log sigma(beta h) - eps log sigma(-beta h)``
- ``ipo`` (Azar et al. 2023): ``(h - 1 / (2 beta))^2``
- ``hinge`` (SLiC): ``max(0, 1 - beta h)``

For trajectory pairs the log-probabilities are sums over each side's own states (the
environment's transition terms are the same under pi and ref and cancel in the ratio).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

LOSSES = ("sigmoid", "ipo", "hinge")


@dataclass
class PreferenceTerms:
    losses: torch.Tensor  # (B,)
    chosen_rewards: torch.Tensor  # (B,) beta * (log pi(a+) - log ref(a+)), detached
    rejected_rewards: torch.Tensor  # (B,)


def preference_loss(pi_chosen: torch.Tensor, pi_rejected: torch.Tensor, ref_chosen: torch.Tensor,
                    ref_rejected: torch.Tensor, *, beta: float, kind: str = "sigmoid",
                    label_smoothing: float = 0.0) -> PreferenceTerms:
    """Per-pair preference losses from the four log-probabilities (each (B,))."""
    h = (pi_chosen - pi_rejected) - (ref_chosen - ref_rejected)
    if kind == "sigmoid":
        losses = -(1.0 - label_smoothing) * F.logsigmoid(beta * h) - label_smoothing * F.logsigmoid(-beta * h)
    elif kind == "ipo":
        losses = (h - 1.0 / (2.0 * beta)) ** 2
    elif kind == "hinge":
        losses = torch.relu(1.0 - beta * h)
    else:
        raise ValueError(f"unknown preference loss {kind!r}; expected one of {', '.join(LOSSES)}")
    return PreferenceTerms(losses, (beta * (pi_chosen - ref_chosen)).detach(),
                           (beta * (pi_rejected - ref_rejected)).detach())


def gather_logp(logp: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """log pi(a | s) from log-probabilities (..., A) and actions (...)."""
    return logp.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)


def kl_to_reference(logp: torch.Tensor, ref_logp: torch.Tensor) -> torch.Tensor:
    """KL(pi || ref) per state from log-probabilities (B, A) of both."""
    return (logp.exp() * (logp - ref_logp)).sum(-1)


def weighted_mean(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Sum(w x) / sum(w); zero when every weight is zero (no host sync: it stays on the device)."""
    return (x * w).sum() / w.sum().clamp_min(1e-12)

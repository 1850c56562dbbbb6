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

:func:`refinement_loss` puts the parts of one refinement step together (TorchRL style: a pure
function of the policy and the batches, returning the named parts in a
:class:`RefinementLoss`); :func:`learner.train.dpo_round` samples the batches, steps the
optimiser and logs :meth:`RefinementLoss.metrics`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import torch
import torch.nn.functional as F

from corevla.config import PreferenceLoss

LOSSES = tuple(k.value for k in PreferenceLoss)

Batch = Mapping[str, torch.Tensor]  # a TensorDict (or a dict) of tensors


@dataclass(frozen=True)
class PreferenceTerms:
    losses: torch.Tensor  # (B,)
    chosen_rewards: torch.Tensor  # (B,) beta * (log pi(a+) - log ref(a+)), detached
    rejected_rewards: torch.Tensor  # (B,)


def preference_kind(kind: PreferenceLoss | str) -> PreferenceLoss:
    """``kind`` as a :class:`~corevla.config.PreferenceLoss`; a ValueError naming the allowed ones."""
    try:
        return PreferenceLoss(kind)
    except ValueError:
        raise ValueError(f"unknown preference loss {kind!r}; expected one of {', '.join(LOSSES)}") from None


def preference_loss(pi_chosen: torch.Tensor, pi_rejected: torch.Tensor, ref_chosen: torch.Tensor,
                    ref_rejected: torch.Tensor, *, beta: float, kind: PreferenceLoss | str = PreferenceLoss.SIGMOID,
                    label_smoothing: float = 0.0) -> PreferenceTerms:
    """Per-pair preference losses from the four log-probabilities [nats], each (B,).

    Args:
        pi_chosen, pi_rejected: log pi(a+ | s), log pi(a- | s) under the trained policy.
        ref_chosen, ref_rejected: the same under the frozen reference.
        beta: the temperature on the log-ratio (DPO's beta).
        kind: ``sigmoid`` (DPO), ``ipo`` or ``hinge`` (SLiC), as a
            :class:`~corevla.config.PreferenceLoss` or its value.
        label_smoothing: conservative DPO's assumed share of flipped preferences (``sigmoid`` only).

    Raises:
        ValueError: an unknown ``kind``, or log-probabilities that are not four (B,) tensors.

    Example:
        >>> t = preference_loss(torch.tensor([-1.0]), torch.tensor([-2.0]), torch.tensor([-1.5]),
        ...                     torch.tensor([-1.0]), beta=0.5, kind="hinge")
        >>> t.losses.tolist()  # h = 1.5, 1 - beta h = 0.25
        [0.25]
    """
    kind = preference_kind(kind)
    shapes = [tuple(x.shape) for x in (pi_chosen, pi_rejected, ref_chosen, ref_rejected)]
    if len(shapes[0]) != 1 or len(set(shapes)) != 1:
        raise ValueError("preference loss: expected four (B,) log-probabilities (pi_chosen, pi_rejected, "
                         f"ref_chosen, ref_rejected), got shapes {', '.join(map(str, shapes))}")
    h = (pi_chosen - pi_rejected) - (ref_chosen - ref_rejected)
    if kind is PreferenceLoss.SIGMOID:
        losses = -(1.0 - label_smoothing) * F.logsigmoid(beta * h) - label_smoothing * F.logsigmoid(-beta * h)
    elif kind is PreferenceLoss.IPO:
        losses = (h - 1.0 / (2.0 * beta)) ** 2
    else:  # PreferenceLoss.HINGE
        losses = torch.relu(1.0 - beta * h)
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


def trajectory_logp(policy, batch: Batch, side: str) -> torch.Tensor:
    """log pi(a_t | s_t) per step, (Q, T), of the ``side`` (``chosen`` / ``rejected``) of trajectory pairs."""
    obs = batch[f"{side}_observation"]
    q, t = obs.shape[:2]
    return gather_logp(torch.log_softmax(policy(obs.reshape(q * t, *obs.shape[2:])), -1),
                       batch[f"{side}_action"].reshape(-1)).reshape(q, t)


@dataclass(frozen=True)
class RefinementLoss:
    """The loss of one refinement step and its named parts (scalars, 0-dim tensors).

    ``loss = preference + trajectory + anchor_weight * anchor_nll + kl_weight * kl``, added in
    that order; a part whose batch was not given is None (and not in the sum). ``loss`` and the
    four terms carry gradients; the reward and log-probability statistics are detached.
    """

    loss: torch.Tensor  # the total that is back-propagated
    preference: torch.Tensor  # weighted mean preference loss on the per-state pairs
    rewards_chosen: torch.Tensor  # weighted mean beta (log pi(a+) - log ref(a+)) [nats]
    rewards_rejected: torch.Tensor  # the same for a-
    rewards_accuracies: torch.Tensor  # weighted share of pairs with reward(a+) > reward(a-)
    rewards_margins: torch.Tensor  # weighted mean reward(a+) - reward(a-)
    logps_chosen: torch.Tensor  # weighted mean log pi(a+ | s) [nats]
    logps_rejected: torch.Tensor  # weighted mean log pi(a- | s)
    trajectory: torch.Tensor | None = None  # mean preference loss on the trajectory pairs
    trajectory_accuracies: torch.Tensor | None = None  # share with summed reward(chosen) > reward(rejected)
    trajectory_margins: torch.Tensor | None = None  # mean summed reward(chosen) - reward(rejected)
    anchor_nll: torch.Tensor | None = None  # weighted mean -log pi(takeover action | s) [nats]
    kl: torch.Tensor | None = None  # mean KL(pi || ref) on the retention states [nats]
    agreement: torch.Tensor | None = None  # share of the retention states where pi's and ref's best action agree
    anchor_weight: float = 0.0  # alpha
    kl_weight: float = 0.0  # lambda

    def metrics(self) -> dict[str, torch.Tensor]:
        """The logged values, detached and still on the device (no host sync): ``loss``,
        ``loss/preference``, ``rewards/*``, ``logps/*`` and, when present, ``loss/trajectory``,
        ``trajectory/*``, ``nll``, ``kl`` and ``agreement``."""
        row = {"loss/preference": self.preference, "rewards/chosen": self.rewards_chosen,
               "rewards/rejected": self.rewards_rejected, "rewards/accuracies": self.rewards_accuracies,
               "rewards/margins": self.rewards_margins, "logps/chosen": self.logps_chosen,
               "logps/rejected": self.logps_rejected}
        if self.trajectory is not None:
            row["loss/trajectory"] = self.trajectory
            row["trajectory/accuracies"] = self.trajectory_accuracies
            row["trajectory/margins"] = self.trajectory_margins
        if self.anchor_nll is not None:
            row["nll"] = self.anchor_nll
        if self.kl is not None:
            row["kl"] = self.kl
        if self.agreement is not None:
            row["agreement"] = self.agreement
        row["loss"] = self.loss
        return {k: v.detach() for k, v in row.items()}


def _expect(what: str, name: str, x: torch.Tensor, shape: tuple, why: str) -> None:
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"{what}: {name!r} has shape {tuple(x.shape)}, expected {tuple(shape)} ({why})")


def _check_rows(what: str, batch: Batch, keys: tuple[str, ...]) -> torch.Tensor:
    """The batch's observation (B, ...) after checking that each of ``keys`` is a (B,) tensor."""
    obs = batch["observation"]
    if obs.ndim < 1:
        raise ValueError(f"{what}: 'observation' has shape {tuple(obs.shape)}, expected (B, ...)")
    for k in keys:
        _expect(what, k, batch[k], obs.shape[:1], f"one per row of the observation batch {tuple(obs.shape)}")
    return obs


def _check_trajectory(batch: Batch) -> None:
    co, ro = batch["chosen_observation"], batch["rejected_observation"]
    if co.ndim < 2:
        raise ValueError(f"trajectory batch: 'chosen_observation' has shape {tuple(co.shape)}, expected (Q, T, ...)")
    qt = tuple(co.shape[:2])
    why = f"(Q, T) of the chosen observations {tuple(co.shape)}"
    _expect("trajectory batch", "rejected_observation", ro, qt + tuple(co.shape[2:]), why)
    for k in ("chosen_action", "rejected_action", "chosen_weight", "rejected_weight", "ref_chosen", "ref_rejected"):
        _expect("trajectory batch", k, batch[k], qt, why)


def refinement_loss(policy, state_batch: Batch, trajectory_batch: Batch | None, anchor_batch: Batch | None,
                    retention_batch: Batch | None, *, beta: float, kind: PreferenceLoss | str = PreferenceLoss.SIGMOID,
                    label_smoothing: float = 0.0, anchor: float, kl: float) -> RefinementLoss:
    """The loss of one refinement step of ``policy`` (a network: observations (B, ...) -> logits (B, A)).

    Args:
        state_batch: per-state pairs: ``observation`` (B, ...), ``chosen``, ``rejected`` (actions),
            ``ref_chosen``, ``ref_rejected`` (the reference's log-probabilities of them [nats]),
            ``weight``, each (B,).
        trajectory_batch: trajectory pairs, or None: ``{chosen,rejected}_observation`` (Q, T, ...),
            ``{chosen,rejected}_action``, ``{chosen,rejected}_weight`` (0 past a side's end) and
            ``ref_{chosen,rejected}``, each (Q, T).
        anchor_batch: takeover states, or None: ``observation`` (B, ...), ``action``, ``weight`` (B,).
        retention_batch: nominal states, or None: ``observation`` (B, ...) and the reference's
            ``ref_logp`` (B, A).
        beta, kind, label_smoothing: the preference loss (see :func:`preference_loss`).
        anchor: alpha, the weight of the anchor NLL.
        kl: lambda, the weight of KL(pi || ref).

    The policy is called on the batches in this order: state, trajectory (chosen, then rejected),
    anchor, retention.

    Raises:
        ValueError: a batch whose tensors do not fit together (the message names the shapes), or an
            unknown ``kind``.

    Example:
        >>> policy = torch.nn.Linear(4, 3)  # observations (B, 4) -> logits over 3 actions
        >>> uniform = torch.log(torch.full((2,), 1 / 3))
        >>> state = {"observation": torch.randn(2, 4), "chosen": torch.tensor([0, 1]),
        ...          "rejected": torch.tensor([2, 2]), "ref_chosen": uniform, "ref_rejected": uniform,
        ...          "weight": torch.ones(2)}
        >>> parts = refinement_loss(policy, state, None, None, None, beta=0.5, anchor=1.0, kl=1.0)
        >>> parts.anchor_nll is None and bool(parts.loss == parts.preference)
        True
        >>> parts.loss.backward()
        >>> list(parts.metrics())[-1]
        'loss'
    """
    kind = preference_kind(kind)
    obs = _check_rows("state batch", state_batch, ("chosen", "rejected", "ref_chosen", "ref_rejected", "weight"))
    if trajectory_batch is not None:
        _check_trajectory(trajectory_batch)
    if anchor_batch is not None:
        _check_rows("anchor batch", anchor_batch, ("action", "weight"))
    if retention_batch is not None:
        ret_obs, ref_logp = retention_batch["observation"], retention_batch["ref_logp"]
        if ref_logp.ndim != 2 or ref_logp.shape[0] != (ret_obs.shape[0] if ret_obs.ndim else -1):
            raise ValueError(f"retention batch: 'ref_logp' has shape {tuple(ref_logp.shape)}, expected (B, A) with "
                             f"B = {ret_obs.shape[0] if ret_obs.ndim else '?'} rows of the observation batch "
                             f"{tuple(ret_obs.shape)}")
    # the order of the forward passes and of the additions is part of the determinism contract
    logp = torch.log_softmax(policy(obs), -1)
    pi_c, pi_r = gather_logp(logp, state_batch["chosen"]), gather_logp(logp, state_batch["rejected"])
    terms = preference_loss(pi_c, pi_r, state_batch["ref_chosen"], state_batch["ref_rejected"], beta=beta, kind=kind,
                            label_smoothing=label_smoothing)
    w = state_batch["weight"]
    pref = weighted_mean(terms.losses, w)
    loss = pref
    parts: dict = {
        "preference": pref,
        "rewards_chosen": weighted_mean(terms.chosen_rewards, w),
        "rewards_rejected": weighted_mean(terms.rejected_rewards, w),
        "rewards_accuracies": weighted_mean((terms.chosen_rewards > terms.rejected_rewards).float(), w),
        "rewards_margins": weighted_mean(terms.chosen_rewards - terms.rejected_rewards, w),
        "logps_chosen": weighted_mean(pi_c.detach(), w), "logps_rejected": weighted_mean(pi_r.detach(), w)}
    if trajectory_batch is not None:
        tb = trajectory_batch
        sc = (trajectory_logp(policy, tb, "chosen") * tb["chosen_weight"]).sum(1)
        sr = (trajectory_logp(policy, tb, "rejected") * tb["rejected_weight"]).sum(1)
        rc = (tb["ref_chosen"] * tb["chosen_weight"]).sum(1)
        rr = (tb["ref_rejected"] * tb["rejected_weight"]).sum(1)
        tt = preference_loss(sc, sr, rc, rr, beta=beta, kind=kind, label_smoothing=label_smoothing)
        traj = tt.losses.mean()
        loss = loss + traj
        parts.update(trajectory=traj, trajectory_accuracies=(tt.chosen_rewards > tt.rejected_rewards).float().mean(),
                     trajectory_margins=(tt.chosen_rewards - tt.rejected_rewards).mean())
    if anchor_batch is not None:
        ab = anchor_batch
        nll = weighted_mean(-gather_logp(torch.log_softmax(policy(ab["observation"]), -1), ab["action"]), ab["weight"])
        loss = loss + anchor * nll
        parts["anchor_nll"] = nll
    if retention_batch is not None:
        lp = torch.log_softmax(policy(retention_batch["observation"]), -1)
        _expect("retention batch", "ref_logp", retention_batch["ref_logp"], lp.shape,
                f"the policy's log-probabilities {tuple(lp.shape)}")
        kl_term = kl_to_reference(lp, retention_batch["ref_logp"]).mean()
        loss = loss + kl * kl_term
        parts["kl"] = kl_term
        parts["agreement"] = (lp.detach().argmax(-1) == retention_batch["ref_logp"].argmax(-1)).float().mean()
    return RefinementLoss(loss=loss, anchor_weight=float(anchor) if anchor_batch is not None else 0.0,
                          kl_weight=float(kl) if retention_batch is not None else 0.0, **parts)

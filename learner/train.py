"""Training loops: behaviour cloning (the pre-stage and the ``bc`` baseline) and a refinement
round (DPO with the behaviour-cloning anchor and the KL term).

Both are deterministic for a given seed and data on one device: every random draw (the
initial weights, the minibatch order) comes from generators seeded here. A non-finite loss
stops training with :class:`TrainingDiverged`, naming the batch that produced it.
"""

from __future__ import annotations

import copy
import enum
import logging
import math
import time
from dataclasses import dataclass, fields
from typing import Any, Callable

import torch
import torch.nn.functional as F
from tensordict import TensorDict

from corevla.config import CorevlaConfig, LearnerSection, Method, PreferenceLoss
from corevla.errors import BadInputError, CorevlaError, ExitCode
from learner.data import replay_buffer, seeded
from learner.losses import gather_logp, kl_to_reference, refinement_loss, weighted_mean

log = logging.getLogger(__name__)

EpochLog = Callable[[dict], None]


class TrainingDiverged(CorevlaError):
    """A loss became NaN or infinite; the round stops and publishes nothing."""

    exit_code = ExitCode.TRAINING_DIVERGED
    kind = "training_diverged"


def _member(enum_cls: type[enum.Enum], value: Any, field: str) -> Any:
    """``value`` as a member of ``enum_cls`` (round manifests on disk hold the plain strings)."""
    try:
        return enum_cls(value)
    except ValueError:
        allowed = ", ".join(m.value for m in enum_cls)
        raise ValueError(f"{field} {value!r}: expected one of {allowed}") from None


_DEFAULTS = LearnerSection()  # the config's defaults are the round's: one home for them


@dataclass(frozen=True)
class RoundParams:
    """The hyper-parameters of one refinement round (recorded in the candidate's lineage).

    ``method`` and ``loss`` may be given as the enums or their string values (a round manifest
    read back from disk holds strings); they are stored as the enums. :meth:`as_dict` gives the
    plain JSON values (the round id is a hash of it).

    Example:
        >>> RoundParams(method="dpo-no-anchor", anchor=0.0, kl=0.0).method
        <Method.DPO_NO_ANCHOR: 'dpo-no-anchor'>
        >>> RoundParams().as_dict()["loss"]
        'sigmoid'
    """

    method: Method = Method.DPO  # dpo | dpo-no-anchor | bc
    loss: PreferenceLoss = _DEFAULTS.loss
    beta: float = _DEFAULTS.beta
    label_smoothing: float = _DEFAULTS.label_smoothing
    anchor: float = _DEFAULTS.anchor  # alpha
    kl: float = _DEFAULTS.kl  # lambda
    epochs: int = _DEFAULTS.epochs
    lr: float = _DEFAULTS.lr
    batch_size: int = _DEFAULTS.batch_size
    trajectory_batch: int = 4
    min_steps_per_epoch: int = 10  # a few dozen takeovers give fewer pairs than one batch: still take steps
    steps_per_takeover: float = _DEFAULTS.steps_per_takeover  # and at least this many batches per takeover learned from
    max_grad_norm: float = _DEFAULTS.max_grad_norm
    seed: int = _DEFAULTS.seed

    def __post_init__(self) -> None:
        object.__setattr__(self, "method", _member(Method, self.method, "method"))
        object.__setattr__(self, "loss", _member(PreferenceLoss, self.loss, "loss"))

    @classmethod
    def from_config(cls, cfg: CorevlaConfig, method: Method | str) -> RoundParams:
        """The hyper-parameters of ``method`` from ``cfg.learner``; ``dpo-no-anchor`` is the
        ablation, so its anchor and KL weights are 0 whatever the config says.

        Raises:
            ValueError: an unknown ``method`` (the message names the allowed ones).
        """
        method = _member(Method, method, "method")
        lc = cfg.learner
        anchor, kl = (0.0, 0.0) if method is Method.DPO_NO_ANCHOR else (lc.anchor, lc.kl)
        return cls(method=method, loss=lc.loss, beta=lc.beta, label_smoothing=lc.label_smoothing, anchor=anchor,
                   kl=kl, epochs=lc.epochs, lr=lc.lr, batch_size=lc.batch_size, max_grad_norm=lc.max_grad_norm,
                   steps_per_takeover=lc.steps_per_takeover, seed=lc.seed)

    def as_dict(self) -> dict[str, Any]:
        """The fields as plain JSON values (the enums as their strings), in field order.

        ``steps_per_takeover`` at 0 (off) is left out: a round from before the field existed keeps
        its round id, and :meth:`from_manifest` reads a missing value as 0.
        """
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "steps_per_takeover" and v == 0:
                continue
            out[f.name] = v.value if isinstance(v, enum.Enum) else v
        return out

    @classmethod
    def from_manifest(cls, hyperparams: dict[str, Any]) -> RoundParams:
        """The parameters a round's manifest recorded (:meth:`as_dict`; a missing
        ``steps_per_takeover`` is 0: the round ran without it)."""
        return cls(**{"steps_per_takeover": 0.0, **hyperparams})


def check_device(name: str) -> torch.device:
    """The torch device ``name``, or a clear error when this machine has no such device."""
    try:
        dev = torch.device(name)
    except RuntimeError as exc:
        raise BadInputError(f"device {name!r}: not a torch device ({exc}); expected cpu, cuda or cuda:N") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise BadInputError(f"device {name!r}: CUDA is not available on this machine; use --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise BadInputError(f"device {name!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return dev




def _check_finite(loss: torch.Tensor, what: str, epoch: int, batch: int, ids: torch.Tensor | None) -> None:
    if not torch.isfinite(loss):
        where = f" (takeover rows {sorted(set(ids.tolist()))[:10]})" if ids is not None else ""
        raise TrainingDiverged(f"{what} loss is {loss.item()} at epoch {epoch}, batch {batch}{where}; stopped, "
                               "nothing published")


def _batch(rb, device) -> TensorDict:
    return rb.sample().to(device)


def _log_steps(steps: list[dict[str, torch.Tensor]], on_step: EpochLog | None) -> None:
    """Hand an epoch's per-step values to ``on_step``, step by step, after one transfer per name
    (the values stay on the device during the epoch: no host sync per step)."""
    if not on_step or not steps:
        return
    names = [k for k in steps[0] if all(k in s for s in steps)]
    values = {k: torch.stack([s[k].float() for s in steps]).tolist() for k in names}
    for i in range(len(steps)):
        on_step({k: values[k][i] for k in names})


def fit_bc(net, data: TensorDict, *, epochs: int, lr: float, batch_size: int, seed: int, device: str = "cpu",
           holdout: TensorDict | None = None, on_epoch: EpochLog | None = None,
           on_step: EpochLog | None = None) -> list[dict]:
    """Cross-entropy on ``data`` (``observation``, ``action``, optional ``weight``); trains ``net``
    in place. Returns one log row per epoch (train loss and accuracy; held-out ones with ``holdout``).
    ``on_step`` gets each optimiser step's ``loss/bc`` and ``accuracy/bc`` (a :class:`corevla.curves.Curves`)."""
    dev = check_device(device)
    seeded(seed)
    net.to(dev).train()
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    rb = replay_buffer(data, batch_size)
    history = []
    for epoch in range(1, epochs + 1):
        t0, total, correct, n = time.perf_counter(), torch.zeros((), device=dev), torch.zeros((), device=dev), 0
        per_step: list[dict[str, torch.Tensor]] = []
        for b, batch in enumerate(rb):
            batch = batch.to(dev)
            logits = net(batch["observation"])
            ce = F.cross_entropy(logits, batch["action"], reduction="none")
            w = batch.get("weight", None)
            loss = weighted_mean(ce, w) if w is not None else ce.mean()
            _check_finite(loss, "behaviour-cloning", epoch, b, batch.get("takeover", None))
            opt.zero_grad()
            loss.backward()
            opt.step()
            hits = (logits.detach().argmax(-1) == batch["action"]).sum()
            total += loss.detach() * len(ce)
            correct += hits
            n += len(ce)
            if on_step:
                per_step.append({"loss/bc": loss.detach(), "accuracy/bc": hits / len(ce)})
        _log_steps(per_step, on_step)
        row = {"epoch": epoch, "loss": total.item() / n, "accuracy": correct.item() / n, "steps": b + 1,
               "wall_s": time.perf_counter() - t0}
        if holdout is not None and holdout.batch_size[0] > 0:
            row.update({f"holdout_{k}": v for k, v in bc_eval(net, holdout, device).items()})
        history.append(row)
        if on_epoch:
            on_epoch(row)
    net.eval()
    return history


@torch.no_grad()
def bc_eval(net, data: TensorDict, device: str = "cpu") -> dict:
    """Mean cross-entropy and accuracy of ``net`` on ``data``."""
    was = net.training
    net.eval()
    total, correct, n = 0.0, 0, 0
    dev = check_device(device)
    for i in range(0, int(data.batch_size[0]), 1024):
        b = data[i:i + 1024].to(dev)
        logits = net(b["observation"])
        total += F.cross_entropy(logits, b["action"], reduction="sum").item()
        correct += int((logits.argmax(-1) == b["action"]).sum())
        n += int(b.batch_size[0])
    net.train(was)
    return {"loss": total / max(n, 1), "accuracy": correct / max(n, 1)}


@torch.no_grad()
def _with_reference(reference, pairs, retention: TensorDict | None, device) -> tuple:
    """The reference's log-probabilities on every stored state (it is frozen: computed once)."""
    reference.to(device).eval()

    def logp(obs):
        return torch.cat([torch.log_softmax(reference(obs[i:i + 2048].to(device)), -1).cpu()
                          for i in range(0, len(obs), 2048)]) if len(obs) else torch.zeros(0, reference.spec.num_actions)

    state = pairs.state.clone()
    lp = logp(state["observation"])
    state["ref_chosen"] = gather_logp(lp, state["chosen"])
    state["ref_rejected"] = gather_logp(lp, state["rejected"])
    traj = None
    if pairs.trajectory is not None:
        traj = pairs.trajectory.clone()
        q, t = traj.batch_size
        for side in ("chosen", "rejected"):
            obs = traj[f"{side}_observation"].reshape(q * t, *traj[f"{side}_observation"].shape[2:])
            traj[f"ref_{side}"] = gather_logp(logp(obs), traj[f"{side}_action"].reshape(-1)).reshape(q, t)
    ret = None
    if retention is not None and retention.batch_size[0] > 0:
        ret = TensorDict({"observation": retention["observation"], "ref_logp": logp(retention["observation"])},
                         batch_size=retention.batch_size)
    return state, traj, ret


def steps_per_epoch(hp: RoundParams, state_pairs: int, takeovers: int) -> int:
    """Batches in one epoch of a round: one pass over ``state_pairs``, at least
    ``hp.min_steps_per_epoch``, and at least ``hp.steps_per_takeover`` x ``takeovers`` (rounded up).

    Example:
        >>> off = RoundParams(steps_per_takeover=0)
        >>> steps_per_epoch(off, 600, 20), steps_per_epoch(off, 3000, 60)
        (10, 12)
        >>> steps_per_epoch(RoundParams(steps_per_takeover=0.5), 600, 20), steps_per_epoch(RoundParams(steps_per_takeover=0.5), 3000, 60)
        (10, 30)
    """
    one_pass = math.ceil(state_pairs / min(hp.batch_size, state_pairs))
    per_takeover = math.ceil(hp.steps_per_takeover * takeovers - 1e-9)  # 0.1 x 30 is 3.0000000000000004: 3, not 4
    return max(one_pass, hp.min_steps_per_epoch, per_takeover)


def dpo_round(policy, reference, pairs, retention: TensorDict | None, hp: RoundParams, *, device: str = "cpu",
              on_epoch: EpochLog | None = None, on_step: EpochLog | None = None) -> list[dict]:
    """One refinement round on ``pairs`` (a :class:`learner.pairs.PairSet`); trains ``policy`` in place.

    An epoch is one pass over the per-state pairs, at least ``min_steps_per_epoch`` batches and at
    least ``steps_per_takeover`` batches per takeover the pairs came from (:func:`steps_per_epoch`).

    Loss per step (:func:`learner.losses.refinement_loss`) = preference loss on a batch of
    per-state pairs (weighted), + the same on a few trajectory pairs (summed log-likelihoods), +
    ``anchor`` x NLL of the takeover actions on a batch of anchor states, + ``kl`` x KL(pi || pi_ref)
    on a batch of retention states. The batches are drawn in that order (state, trajectory,
    anchor, retention); each epoch's row holds the means of :meth:`RefinementLoss.metrics`, and
    ``on_step`` gets each step's (with ``loss/total``).
    """
    takeovers = pairs.manifest.get("takeovers")
    if not isinstance(takeovers, list):
        raise BadInputError(f"the pair set's manifest has no 'takeovers' list (keys: {sorted(pairs.manifest)}): a "
                            "round's optimiser steps grow with the takeovers its pairs come from; expected the "
                            "manifest learner.pairs builds, or one that lists the takeovers")
    dev = check_device(device)
    seeded(hp.seed)
    state, traj, ret = _with_reference(reference, pairs, retention, dev)
    policy.to(dev).train()
    opt = torch.optim.Adam(policy.parameters(), lr=hp.lr)
    rb_state = replay_buffer(state, hp.batch_size)
    rb_anchor = replay_buffer(pairs.anchor, hp.batch_size) if hp.anchor > 0 else None
    rb_ret = replay_buffer(ret, hp.batch_size) if (hp.kl > 0 and ret is not None) else None
    rb_traj = replay_buffer(traj, hp.trajectory_batch) if traj is not None else None
    history = []
    n_state = int(state.batch_size[0])
    steps = steps_per_epoch(hp, n_state, len(takeovers))
    for epoch in range(1, hp.epochs + 1):
        t0 = time.perf_counter()
        sums: dict[str, torch.Tensor] = {}
        per_step: list[dict[str, torch.Tensor]] = []
        n_batches = 0
        for b in range(steps):
            # sampled in this order (each draw advances the global RNG): state, trajectory, anchor, retention
            batch = _batch(rb_state, dev)
            tb = _batch(rb_traj, dev) if rb_traj is not None else None
            ab = _batch(rb_anchor, dev) if rb_anchor is not None else None
            rtb = _batch(rb_ret, dev) if rb_ret is not None else None
            parts = refinement_loss(policy, batch, tb, ab, rtb, beta=hp.beta, kind=hp.loss,
                                    label_smoothing=hp.label_smoothing, anchor=hp.anchor, kl=hp.kl)
            loss = parts.loss
            _check_finite(loss, "round", epoch, b, batch["takeover"])
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), hp.max_grad_norm)
            opt.step()
            # metrics stay tensors (detached) until the end of the epoch: no host sync per value
            step = parts.metrics()
            for k, v in step.items():
                sums[k] = sums[k] + v if k in sums else v
            n_batches += 1
            if on_step:
                per_step.append({"loss/total": loss.detach(), **step})
        _log_steps(per_step, on_step)
        out = {"epoch": epoch, **{k: (v / n_batches).item() for k, v in sums.items()}, "steps": n_batches,
               "wall_s": time.perf_counter() - t0}
        history.append(out)
        if on_epoch:
            on_epoch(out)
    policy.eval()
    return history


@torch.no_grad()
def drift(policy, reference, states: TensorDict, device: str = "cpu") -> dict:
    """How far ``policy`` moved from ``reference`` on ``states``: mean KL(pi || ref) and the
    share of states where their greedy actions agree."""
    if states is None or states.batch_size[0] == 0:
        return {"kl": float("nan"), "agreement": float("nan")}
    dev = check_device(device)
    policy.to(dev).eval()
    reference.to(dev).eval()
    kls, agree, n = 0.0, 0, 0
    for i in range(0, int(states.batch_size[0]), 2048):
        obs = states["observation"][i:i + 2048].to(dev)
        lp, lr = torch.log_softmax(policy(obs), -1), torch.log_softmax(reference(obs), -1)
        kls += kl_to_reference(lp, lr).sum().item()
        agree += int((lp.argmax(-1) == lr.argmax(-1)).sum())
        n += len(obs)
    return {"kl": kls / n, "agreement": agree / n}


@torch.no_grad()
def pair_accuracy(policy, pairs, device: str = "cpu") -> dict:
    """On the per-state pairs: the share where the policy's greedy action is the chosen one."""
    dev = check_device(device)
    policy.to(dev).eval()
    obs = pairs.state["observation"].to(dev)
    greedy = policy(obs).argmax(-1).cpu()
    return {"chosen_greedy": float((greedy == pairs.state["chosen"]).float().mean()),
            "rejected_greedy": float((greedy == pairs.state["rejected"]).float().mean())}


def clone(net):
    """A deep copy of a network (the trainable candidate next to the frozen reference)."""
    out = copy.deepcopy(net)
    for p in out.parameters():
        p.requires_grad_(True)
    return out


def finite_metrics(d: dict) -> dict:
    """``d`` without NaN/inf values (the registry stores JSON)."""
    return {k: v for k, v in d.items() if not (isinstance(v, float) and not math.isfinite(v))}

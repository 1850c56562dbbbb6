"""Ego-attention driving policy (social attention, Leurent & Mercat 2019).

The network consumes a stacked kinematics observation of shape (B, F, N, D):
F history frames (oldest first), N vehicle slots (slot 0 is the ego, the
others sorted by distance and zero-padded) and D per-vehicle features whose
first entry is ``presence``.  Every vehicle's frame history is flattened and
encoded by a shared MLP; the ego embedding forms a query that attends over all
present vehicles with multi-head attention; an MLP head maps the result to
logits over the discrete meta-actions.  No positional embedding is used over
slots, so the output is invariant to the order of the non-ego vehicles.
"""

from __future__ import annotations

import logging
import math
from typing import Any, Literal

import numpy as np
import pydantic
import torch
from torch import nn

from corevla.errors import BadInputError, ConfigError

log = logging.getLogger(__name__)

__all__ = ["PolicySpec", "EgoAttentionPolicy", "NumpyEgoAttention", "build_policy", "count_parameters", "make_actor"]

DEFAULT_FEATURES: tuple[str, ...] = ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")
DEFAULT_ACTIONS: tuple[str, ...] = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")


class PolicySpec(pydantic.BaseModel, frozen=True, extra="forbid"):
    """Everything needed to rebuild a policy network (stored in checkpoints)."""

    arch: Literal["ego-attention"] = "ego-attention"
    frames: int = pydantic.Field(5, ge=1)
    vehicles: int = pydantic.Field(8, ge=2)
    features: tuple[str, ...] = DEFAULT_FEATURES
    actions: tuple[str, ...] = DEFAULT_ACTIONS
    embed_dim: int = pydantic.Field(64, ge=1)
    heads: int = pydantic.Field(4, ge=1)
    hidden: int = pydantic.Field(128, ge=1)
    observation: dict[str, Any] = pydantic.Field(default_factory=dict)

    @pydantic.field_validator("features")
    @classmethod
    def _check_features(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        if not v or v[0] != "presence":
            first = v[0] if v else None
            raise ValueError(f"features[0] must be 'presence' (got {first!r} in {list(v)})")
        if len(set(v)) != len(v):
            raise ValueError(f"features must be unique, got {list(v)}")
        return v

    @pydantic.field_validator("actions")
    @classmethod
    def _check_actions(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        if not v:
            raise ValueError("actions must be a non-empty sequence of unique names, got []")
        dupes = sorted({a for a in v if v.count(a) > 1})
        if dupes:
            raise ValueError(f"actions must be unique, got duplicates {dupes} in {list(v)}")
        return v

    @pydantic.model_validator(mode="after")
    def _check_heads(self) -> "PolicySpec":
        if self.embed_dim % self.heads != 0:
            raise ValueError(
                f"embed_dim={self.embed_dim} must be divisible by heads={self.heads}; "
                f"allowed heads for this embed_dim: "
                f"{[h for h in range(1, self.embed_dim + 1) if self.embed_dim % h == 0]}"
            )
        return self

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        """Expected unbatched observation shape (F, N, D)."""
        return (self.frames, self.vehicles, len(self.features))

    @property
    def num_actions(self) -> int:
        """Number of discrete actions A."""
        return len(self.actions)


def _mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inp, hidden), nn.ReLU(), nn.Linear(hidden, out))


class EgoAttentionPolicy(nn.Module):
    """Ego-query multi-head attention over vehicle embeddings -> action logits.

    Args:
        spec: the architecture / IO description.
    """

    def __init__(self, spec: PolicySpec) -> None:
        super().__init__()
        self.spec = spec
        f, n, d = spec.obs_shape
        e = spec.embed_dim
        self.head_dim = e // spec.heads
        self.encoder = nn.Sequential(_mlp(f * d, spec.hidden, e), nn.ReLU())
        self.query = nn.Linear(e, e, bias=False)
        self.key = nn.Linear(e, e, bias=False)
        self.value = nn.Linear(e, e, bias=False)
        self.out_proj = nn.Linear(e, e)
        self.head = _mlp(e, spec.hidden, spec.num_actions)

    def _check(self, obs: torch.Tensor) -> tuple[torch.Tensor, bool]:
        expected = self.spec.obs_shape
        if not isinstance(obs, torch.Tensor):
            raise TypeError(f"observation must be a torch.Tensor, got {type(obs).__name__}")
        if obs.dim() == 3 and tuple(obs.shape) == expected:
            return obs.unsqueeze(0), True
        if obs.dim() == 4 and tuple(obs.shape[1:]) == expected:
            return obs, False
        raise ValueError(
            f"observation shape mismatch: expected (F, N, D)={expected} or (B, F, N, D)="
            f"(B, {', '.join(map(str, expected))}), got {tuple(obs.shape)}"
        )

    def forward_with_attention(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Compute logits and ego attention weights.

        Args:
            obs: float tensor (B, F, N, D) or (F, N, D).
        Returns:
            logits (B, A) and attention (B, heads, N) (softmax over vehicle slots, zero on
            padded slots); the batch dim is dropped for unbatched input.
        """
        x, unbatched = self._check(obs)
        x = x.to(self.query.weight.dtype)
        b, f, n, d = x.shape
        h, hd = self.spec.heads, self.head_dim
        # mask: vehicle absent in the newest frame; the ego is always attended to
        present = x[:, -1, :, 0] > 0.5
        present[:, 0] = True
        feats = x.permute(0, 2, 1, 3).reshape(b, n, f * d)  # (B, N, F*D)
        emb = self.encoder(feats)  # (B, N, E)
        ego = emb[:, 0]  # (B, E)
        q = self.query(ego).view(b, h, 1, hd)
        k = self.key(emb).view(b, n, h, hd).transpose(1, 2)  # (B, H, N, hd)
        v = self.value(emb).view(b, n, h, hd).transpose(1, 2)
        scores = (q @ k.transpose(-1, -2)).squeeze(2) / math.sqrt(hd)  # (B, H, N)
        scores = scores.masked_fill(~present[:, None, :], float("-inf"))
        attn = torch.softmax(scores, dim=-1)
        ctx = (attn.unsqueeze(2) @ v).reshape(b, h * hd)  # (B, E)
        z = ego + self.out_proj(ctx)
        logits = self.head(z)
        if unbatched:
            return logits[0], attn[0]
        return logits, attn

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Action logits.

        Args:
            obs: float tensor (B, F, N, D) or (F, N, D).
        Returns:
            logits (B, A) or (A,).
        """
        return self.forward_with_attention(obs)[0]

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Categorical:
        """Categorical action distribution for ``obs`` ((B, F, N, D) or (F, N, D))."""
        return torch.distributions.Categorical(logits=self(obs))

    def log_probs(self, obs: torch.Tensor) -> torch.Tensor:
        """Log-probabilities (B, A) (or (A,)) of every action for ``obs``."""
        return torch.log_softmax(self(obs), dim=-1)


class NumpyEgoAttention:
    """The same forward pass as :class:`EgoAttentionPolicy`, in numpy, for one observation.

    The actor's hot path runs one unbatched observation per decision step between simulator
    steps; there torch's per-operator dispatch costs more than the arithmetic (about 0.6 ms
    against 0.04 ms here). The weights are copied at construction: build a new one after
    the module's weights change. Agrees with the module to float32 rounding
    (``tests/test_policy.py``).
    """

    def __init__(self, net: EgoAttentionPolicy) -> None:
        self.spec = net.spec
        w = {k: v.detach().cpu().to(torch.float32).numpy().copy() for k, v in net.state_dict().items()}
        self._enc = [(w["encoder.0.0.weight"].T.copy(), w["encoder.0.0.bias"]),
                     (w["encoder.0.2.weight"].T.copy(), w["encoder.0.2.bias"])]
        self._q, self._k, self._v = w["query.weight"], w["key.weight"].T.copy(), w["value.weight"].T.copy()
        self._out = (w["out_proj.weight"], w["out_proj.bias"])
        self._head = [(w["head.0.weight"], w["head.0.bias"]), (w["head.2.weight"], w["head.2.bias"])]
        self._scale = np.float32(1.0 / math.sqrt(net.head_dim))

    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Logits (A,) and attention (heads, N) for one observation (F, N, D)."""
        x = np.asarray(obs, dtype=np.float32)
        if x.shape != self.spec.obs_shape:
            raise ValueError(f"observation shape mismatch: expected (F, N, D)={self.spec.obs_shape}, "
                             f"got {x.shape}")
        f, n, d = x.shape
        h, hd = self.spec.heads, self.spec.embed_dim // self.spec.heads
        emb = x.transpose(1, 0, 2).reshape(n, f * d)
        for wt, b in self._enc:
            emb = np.maximum(emb @ wt + b, 0.0)
        ego = emb[0]
        q = (self._q @ ego).reshape(h, hd)
        k = (emb @ self._k).reshape(n, h, hd)
        v = (emb @ self._v).reshape(n, h, hd)
        scores = np.einsum("hd,nhd->hn", q, k) * self._scale
        present = x[-1, :, 0] > 0.5
        present[0] = True
        scores = np.where(present[None, :], scores, -np.inf)
        e = np.exp(scores - scores.max(axis=-1, keepdims=True))
        attn = e / e.sum(axis=-1, keepdims=True)
        z = ego + self._out[0] @ np.einsum("hn,nhd->hd", attn, v).reshape(h * hd) + self._out[1]
        z = np.maximum(self._head[0][0] @ z + self._head[0][1], 0.0)
        return self._head[1][0] @ z + self._head[1][1], attn


def build_policy(spec: PolicySpec, seed: int | None = None) -> EgoAttentionPolicy:
    """Construct a policy; the same ``seed`` gives bit-identical initial weights.

    Args:
        spec: architecture description.
        seed: if given, initialisation runs under a forked, seeded RNG so the global
            torch RNG state is left untouched.
    """
    if spec.arch != "ego-attention":  # pragma: no cover - guarded by the Literal
        raise ValueError(f"unknown arch {spec.arch!r}; allowed: ['ego-attention']")
    if seed is None:
        net = EgoAttentionPolicy(spec)
    else:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = EgoAttentionPolicy(spec)
    log.debug("built %s policy (%d params, seed=%s)", spec.arch, count_parameters(net), seed)
    return net


def count_parameters(net: nn.Module) -> int:
    """Number of trainable parameters of ``net``."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)


def make_actor(net: EgoAttentionPolicy, *, log_prob_key: str = "action_log_prob"):
    """Wrap ``net`` as a torchrl ``ProbabilisticActor``.

    Reads ``"observation"`` (B, F, N, D), writes ``"logits"`` (B, A), ``"action"`` (B,)
    int64 action indices sampled from a Categorical, and ``log_prob_key`` (B,).  Sampling is
    random by default; use ``tensordict.nn.set_interaction_type(InteractionType.DETERMINISTIC)``
    for greedy (mode) actions.
    """
    from tensordict.nn import InteractionType, TensorDictModule
    from torchrl.data import Categorical as CategoricalSpec
    from torchrl.modules import ProbabilisticActor

    module = TensorDictModule(net, in_keys=["observation"], out_keys=["logits"])
    return ProbabilisticActor(
        module,
        in_keys=["logits"],
        out_keys=["action"],
        spec=CategoricalSpec(n=net.spec.num_actions),
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
        log_prob_key=log_prob_key,
        default_interaction_type=InteractionType.RANDOM,
    )


# -- the spec against the scenarios -----------------------------------------------------------
def observation_spec(suite) -> PolicySpec:
    """The policy spec that fits the observation of a scenario suite's families (which must all share it)."""
    configs = {}
    for fam in suite:
        obs = fam.env_type().default_config()["observation"]
        configs[fam.name] = {k: obs[k] for k in sorted(obs)}
    distinct = {tuple(sorted(c.items())) for c in configs.values()}
    if len(distinct) != 1:
        raise ConfigError(["the scenario families observe differently, one policy cannot drive them all: "
                           + "; ".join(f"{k}: {v}" for k, v in configs.items())])
    obs = next(iter(configs.values()))
    return PolicySpec(frames=int(obs["frames"]), vehicles=int(obs["vehicles"]), observation=obs)


def check_spec(spec: PolicySpec, suite) -> None:
    """A clear error when a policy's spec does not fit the suite's observation."""
    want = observation_spec(suite)
    problems = []
    if spec.obs_shape != want.obs_shape:
        problems.append(f"observation shape (frames, vehicles, features) {spec.obs_shape}, the scenarios give "
                        f"{want.obs_shape}")
    if spec.observation and spec.observation != want.observation:
        problems.append(f"observation config {spec.observation}, the scenarios use {want.observation}")
    if problems:
        raise BadInputError("the policy spec does not match the observation config: " + "; ".join(problems))

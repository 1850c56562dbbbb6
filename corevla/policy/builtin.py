"""Policies that drive the ego: the protocol, the built-ins and checkpoint loading.

A policy sees the line-of-sight observation and, for the privileged built-ins, the simulator
(the ``idm`` demonstrator reads the true state of its neighbours, as an IDM/MOBIL driver
model does). Every decision is a meta-action index into :data:`corevla.scenarios.ACTIONS`.

- ``idm``: highway-env's IDM longitudinal model and MOBIL lane changes for the ego, mapped
  to the meta-action whose target speed realises the IDM acceleration best. The demonstrator
  of the pre-stage.
- ``constant``: keeps its lane and speed (always ``IDLE``).
- ``random``: uniform over the meta-actions, seeded per episode.
- a checkpoint path: the policy network of :mod:`corevla.policy.network`, greedy.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from corevla.errors import BadInputError, CorevlaError
from corevla.policy import BUILTIN_POLICIES, REGISTRY_PREFIX
from corevla.scenarios import ACTIONS

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)


@dataclass(frozen=True)
class Decision:
    """One decision: the meta-action, and when the policy has them its probabilities
    over the meta-actions (A,) and its attention over the observation's vehicle slots (N,)."""

    action: int
    probs: np.ndarray | None = None
    attention: np.ndarray | None = None


class Policy(Protocol):
    """What the actor needs of a policy."""

    name: str
    version: str

    def reset(self, seed: int) -> None: ...

    def act(self, obs: np.ndarray, env) -> Decision: ...


class ConstantPolicy:
    """Keeps lane and target speed."""

    name = version = "constant"

    def reset(self, seed: int) -> None:
        pass

    def act(self, obs, env) -> Decision:
        return Decision(IDLE)


class RandomPolicy:
    """Uniformly random meta-actions from a generator seeded per episode."""

    name = version = "random"

    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng([0x5EED, int(seed)])

    def act(self, obs, env) -> Decision:
        p = np.full(len(ACTIONS), 1.0 / len(ACTIONS))
        return Decision(int(self.rng.integers(len(ACTIONS))), probs=p)


class IDMPolicy:
    """IDM + MOBIL for the ego, expressed as meta-actions (the demonstrator).

    Args:
        cruise_speed: desired speed [m/s].
        politeness: MOBIL politeness factor in [0, 1].
    """

    name = version = "idm"
    stateless = True  # its action is a function of the env alone (the oracle's rollouts rely on it)
    # IDM / MOBIL parameters: highway-env's IDMVehicle defaults.
    A_MAX, B_COMF = IDMVehicle.COMFORT_ACC_MAX, -IDMVehicle.COMFORT_ACC_MIN  # [m/s²]
    D0, T_HEAD, DELTA = IDMVehicle.DISTANCE_WANTED, IDMVehicle.TIME_WANTED, IDMVehicle.DELTA
    GAIN, SAFE_BRAKE = IDMVehicle.LANE_CHANGE_MIN_ACC_GAIN, IDMVehicle.LANE_CHANGE_MAX_BRAKING_IMPOSED
    SPEED_HORIZON = 1.5  # [s]

    def __init__(self, cruise_speed: float = 25.0, politeness: float = 0.0) -> None:
        self.cruise, self.politeness = float(cruise_speed), float(politeness)

    def reset(self, seed: int) -> None:
        pass

    def idm(self, v: float, front, direction: np.ndarray, position: np.ndarray, velocity: np.ndarray,
            lane) -> float:
        """IDM acceleration [m/s²] of a vehicle at speed ``v`` behind ``front`` (None: free road)."""
        acc = self.A_MAX * (1.0 - (max(v, 0.0) / self.cruise) ** self.DELTA)
        if front is not None:
            gap = lane.local_coordinates(front.position)[0] - lane.local_coordinates(position)[0]
            dv = float(np.dot(velocity - front.velocity, direction))
            s_star = self.D0 + v * self.T_HEAD + v * dv / (2.0 * np.sqrt(self.A_MAX * self.B_COMF))
            acc -= self.A_MAX * (s_star / max(gap, 1e-2)) ** 2
        return float(acc)

    def _acc(self, vehicle, front, lane) -> float:
        if vehicle is None:
            return 0.0
        return self.idm(vehicle.speed, front, vehicle.direction, vehicle.position, vehicle.velocity, lane)

    def act(self, obs, env) -> Decision:
        ego, road = env.vehicle, env.road
        lane = road.network.get_lane(ego.lane_index)
        front, rear = road.neighbour_vehicles(ego, ego.lane_index)
        acc = self._acc(ego, front, lane)
        changing = ego.lane_index != ego.target_lane_index
        if changing:
            t_lane = road.network.get_lane(ego.target_lane_index)
            t_front, _ = road.neighbour_vehicles(ego, ego.target_lane_index)
            acc = min(acc, self._acc(ego, t_front, t_lane))
        elif ego.speed >= 1.0:
            best, best_gain = None, self.GAIN
            for side in road.network.side_lanes(ego.lane_index):
                side_lane = road.network.get_lane(side)
                if not side_lane.is_reachable_from(ego.position) or side_lane.forbidden:
                    continue
                new_front, new_rear = road.neighbour_vehicles(ego, side)
                # Safety: the new follower must not brake harder than SAFE_BRAKE.
                new_rear_acc = self._acc(new_rear, ego, side_lane) if new_rear is not None else 0.0
                if new_rear is not None and new_rear_acc < -self.SAFE_BRAKE:
                    continue
                gain = self._acc(ego, new_front, side_lane) - acc
                if new_rear is not None:
                    old_rear_acc = self._acc(new_rear, new_front, side_lane)
                    gain += self.politeness * (new_rear_acc - old_rear_acc)
                if gain > best_gain:
                    best, best_gain = side, gain
            if best is not None:
                return Decision(LANE_LEFT if best[2] < ego.lane_index[2] else LANE_RIGHT)
        # Longitudinal: the meta-action whose target speed is nearest the speed IDM wants in
        # SPEED_HORIZON seconds (target speeds are 5 m/s apart: a shorter horizon never
        # accelerates from a low target, a longer one brakes late).
        desired = ego.speed + acc * self.SPEED_HORIZON
        idx = int(ego.speed_to_index(ego.speed))
        speeds = ego.target_speeds
        options = {IDLE: float(ego.target_speed),
                   FASTER: float(speeds[min(idx + 1, len(speeds) - 1)]),
                   SLOWER: float(speeds[max(idx - 1, 0)])}
        action = min(options, key=lambda a: (abs(options[a] - desired), a != IDLE))
        return Decision(action)


class NetworkPolicy:
    """A trained policy network from a checkpoint, acting greedily on the observation."""

    name = "checkpoint"

    def __init__(self, net, version: str, source: str, device: str = "cpu") -> None:
        import torch

        from corevla.policy.network import NumpyEgoAttention

        self._torch = torch
        self.net = net.to(device).eval()
        self.device, self.version, self.source = device, str(version), source
        self.spec = net.spec
        # one observation per step on a CPU: the numpy forward pass (same weights, same maths)
        self._numpy = NumpyEgoAttention(self.net) if str(device) == "cpu" else None

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu") -> "NetworkPolicy":
        """The network of a checkpoint directory (hash-checked)."""
        from corevla.policy.checkpoint import load_checkpoint

        net, metadata = load_checkpoint(path, device=device)
        return cls(net, metadata.get("version") or _weights_digest(Path(path)), str(path), device)

    @classmethod
    def from_registry(cls, registry, ref: str, device: str = "cpu") -> "NetworkPolicy":
        """The network of a registry version (``ref`` as :func:`corevla.registry_api.parse_ref` reads it);
        its policy version is the version's label, e.g. ``policy@v3``."""
        from corevla.registry_api import load_policy

        net, record = load_policy(registry, ref)
        return cls(net, record.label, f"registry:{ref}", device)

    def reset(self, seed: int) -> None:
        pass

    def act(self, obs: np.ndarray, env) -> Decision:
        if tuple(obs.shape) != tuple(self.spec.obs_shape):
            raise CorevlaError(
                f"checkpoint {self.source} expects observations of shape {tuple(self.spec.obs_shape)} "
                f"(frames, vehicles, features) but the scenario gives {tuple(obs.shape)}; set the env's "
                f"observation config to the checkpoint's: {self.spec.observation or 'frames/vehicles of its spec'}")
        if self._numpy is not None:
            logits, att = self._numpy(obs)
            e = np.exp(logits - logits.max())
            probs = e / e.sum()
            return Decision(int(np.argmax(probs)), probs=probs, attention=att.mean(axis=0))
        torch = self._torch
        with torch.inference_mode():
            x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
            logits, att = self.net.forward_with_attention(x)
            probs = torch.softmax(logits, dim=-1).cpu().numpy()
        return Decision(int(np.argmax(probs)), probs=probs, attention=att.mean(dim=0).cpu().numpy())


def _weights_digest(path: Path) -> str:
    import json

    sidecar = path / "policy.json" if path.is_dir() else path
    return "sha256:" + json.loads(sidecar.read_text())["sha256"]["weights.safetensors"][:12]




def make_policy(ref: str, device: str = "cpu", registry=None) -> Policy:
    """A policy from ``idm``, ``constant``, ``random``, a checkpoint path, or
    ``registry:REF`` (a version of ``registry``, e.g. ``registry:@champion``)."""
    if ref.startswith(REGISTRY_PREFIX):
        if registry is None:
            raise BadInputError(f"policy {ref!r} names a registry version, but no registry is at hand")
        return NetworkPolicy.from_registry(registry, ref[len(REGISTRY_PREFIX):], device=device)
    if ref == "idm":
        return IDMPolicy()
    if ref == "constant":
        return ConstantPolicy()
    if ref == "random":
        return RandomPolicy()
    if Path(ref).exists():
        return NetworkPolicy.from_checkpoint(ref, device=device)
    raise BadInputError(f"unknown policy {ref!r}; expected one of {', '.join(BUILTIN_POLICIES)}, the path "
                       "of a checkpoint directory (policy.json + weights.safetensors), or registry:REF "
                       "(e.g. registry:@champion)")

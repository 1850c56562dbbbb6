"""Tests for the ego-attention policy network, torchrl actor and checkpoints."""

from __future__ import annotations

import json

import pydantic
import pytest
import torch
from tensordict import TensorDict

from corevla.errors import BadInputError, IntegrityError
from corevla.policy.checkpoint import (
    file_sha256,
    load_checkpoint,
    save_checkpoint,
)
from corevla.policy.network import EgoAttentionPolicy, NumpyEgoAttention, PolicySpec, build_policy, make_actor

SPEC = PolicySpec()
F, N, D = SPEC.obs_shape
A = SPEC.num_actions


def make_obs(batch: int, present: int, seed: int = 0) -> torch.Tensor:
    """Random observation (B, F, N, D) with ``present`` real slots (incl. ego) per sample."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, F, N, D, generator=g)
    obs[..., 0] = 0.0
    obs[:, :, :present, 0] = 1.0
    obs[:, :, present:, 1:] = 0.0
    return obs


@pytest.fixture()
def net() -> EgoAttentionPolicy:
    return build_policy(SPEC, seed=0).eval()


# ----------------------------------------------------------------------------- spec


def test_spec_validation_messages():
    with pytest.raises(pydantic.ValidationError, match="heads=3"):
        PolicySpec(heads=3)
    with pytest.raises(pydantic.ValidationError, match="presence"):
        PolicySpec(features=("x", "presence"))
    with pytest.raises(pydantic.ValidationError, match="IDLE"):
        PolicySpec(actions=("IDLE", "IDLE"))
    with pytest.raises(pydantic.ValidationError, match="non-empty"):
        PolicySpec(actions=())
    with pytest.raises(pydantic.ValidationError):
        PolicySpec(vehicles=1)
    with pytest.raises(pydantic.ValidationError):
        PolicySpec(bogus=1)
    spec = PolicySpec(observation={"type": "Kinematics", "vehicles_count": 8})
    assert PolicySpec.model_validate(spec.model_dump(mode="json")) == spec


# ----------------------------------------------------------------------------- network


def test_shapes_batched_and_unbatched(net):
    obs = make_obs(3, 4)
    logits, attn = net.forward_with_attention(obs)
    assert logits.shape == (3, A)
    assert attn.shape == (3, SPEC.heads, N)
    l1, a1 = net.forward_with_attention(obs[0])
    assert l1.shape == (A,) and a1.shape == (SPEC.heads, N)
    torch.testing.assert_close(l1, logits[0], atol=1e-6, rtol=1e-6)
    assert net.log_probs(obs).shape == (3, A)
    dist = net.distribution(obs)
    assert dist.sample().shape == (3,)
    torch.testing.assert_close(net.log_probs(obs).exp().sum(-1), torch.ones(3))


def test_attention_normalised_and_masked(net):
    obs = make_obs(5, 3)
    _, attn = net.forward_with_attention(obs)
    torch.testing.assert_close(attn.sum(-1), torch.ones(5, SPEC.heads))
    assert torch.all(attn[..., 3:] == 0)
    assert torch.all(attn[..., :3] > 0)


def test_ego_alone_never_masked(net):
    obs = make_obs(2, 1)
    obs[:, -1, 0, 0] = 0.0  # even if the ego's presence flag is off
    logits, attn = net.forward_with_attention(obs)
    assert torch.isfinite(logits).all()
    torch.testing.assert_close(attn[..., 0], torch.ones(2, SPEC.heads))


def test_padding_content_is_ignored(net):
    obs = make_obs(4, 3)
    junk = obs.clone()
    junk[:, :, 3:, 1:] = torch.randn_like(junk[:, :, 3:, 1:]) * 10
    junk[:, :-1, 3:, 0] = 1.0  # present in old frames only: still masked (newest frame rules)
    torch.testing.assert_close(net(junk), net(obs), atol=1e-6, rtol=0)


def test_permuting_other_vehicles_is_invariant(net):
    obs = make_obs(4, 6)
    perm = torch.tensor([0, 3, 5, 1, 4, 2, 6, 7])
    logits, attn = net.forward_with_attention(obs)
    logits_p, attn_p = net.forward_with_attention(obs[:, :, perm])
    torch.testing.assert_close(logits_p, logits, atol=1e-5, rtol=0)
    torch.testing.assert_close(attn_p, attn[..., perm], atol=1e-6, rtol=0)


def test_ego_slot_matters(net):
    obs = make_obs(2, 4)
    swapped = obs[:, :, [1, 0, 2, 3, 4, 5, 6, 7]]
    assert not torch.allclose(net(swapped), net(obs))


@pytest.mark.parametrize("shape", [(2, F, N, D + 1), (F, N - 1, D), (F * N * D,), (1, 2, F, N, D)])
def test_wrong_shape_raises(net, shape):
    with pytest.raises(ValueError) as info:
        net(torch.zeros(shape))
    msg = str(info.value)
    assert str((F, N, D)) in msg and str(tuple(shape)) in msg


def test_build_policy_seeded():
    state_before = torch.get_rng_state()
    a = build_policy(SPEC, seed=7).state_dict()
    b = build_policy(SPEC, seed=7).state_dict()
    c = build_policy(SPEC, seed=8).state_dict()
    assert torch.equal(torch.get_rng_state(), state_before)  # global RNG untouched
    assert a.keys() == b.keys() == c.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_training_sanity():
    torch.manual_seed(0)
    net = build_policy(SPEC, seed=1).train()
    obs = make_obs(64, 5, seed=3)
    w = torch.randn(D - 1, A, generator=torch.Generator().manual_seed(4))
    labels = (obs[:, -1, 0, 1:] @ w).argmax(-1)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = None
    for _ in range(200):
        loss = torch.nn.functional.cross_entropy(net(obs), labels)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    final = torch.nn.functional.cross_entropy(net(obs), labels).item()
    assert final < 0.25 * first, (first, final)


@pytest.mark.parametrize("present", [1, 3, N])
def test_numpy_inference_matches_module(present):
    """The actor's numpy forward pass agrees with the torch module, trained weights included."""
    net = build_policy(SPEC, seed=5)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    net.eval()
    fast = NumpyEgoAttention(net)
    obs = make_obs(16, present, seed=present)
    with torch.inference_mode():
        logits, attn = net.forward_with_attention(obs)
    for i in range(obs.shape[0]):
        lg, at = fast(obs[i].numpy())
        assert lg.shape == (A,) and at.shape == (SPEC.heads, N)
        assert abs(lg - logits[i].numpy()).max() < 1e-4 * (1 + abs(logits[i]).max().item())
        assert abs(at - attn[i].numpy()).max() < 1e-5
        assert int(lg.argmax()) == int(logits[i].argmax())
    with pytest.raises(ValueError, match="observation shape mismatch"):
        fast(obs[0, :, :-1].numpy())


# ----------------------------------------------------------------------------- torchrl


def test_torchrl_actor(net):
    actor = make_actor(net)
    td = TensorDict(observation=make_obs(6, 4), batch_size=[6])
    out = actor(td)
    assert out["logits"].shape == (6, A)
    assert out["action"].shape == (6,) and out["action"].dtype == torch.int64
    assert ((out["action"] >= 0) & (out["action"] < A)).all()
    lp = out["action_log_prob"]
    assert lp.shape == (6,)
    expected = net.log_probs(td["observation"]).gather(-1, out["action"][:, None])[:, 0]
    torch.testing.assert_close(lp, expected)


# ----------------------------------------------------------------------------- checkpoints


def test_checkpoint_round_trip(tmp_path, net):
    spec = PolicySpec(observation={"type": "Kinematics", "frames": 5})
    net = build_policy(spec, seed=3)
    meta = {"step": 12, "tags": ["a", "b"], "nested": {"x": 1.5}}
    d = save_checkpoint(tmp_path / "ckpt", net, metadata=meta)
    side = json.loads((d / "policy.json").read_text())
    assert side["format"] == "corevla.policy/1"
    assert side["sha256"]["weights.safetensors"] == file_sha256(d / "weights.safetensors")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp leftovers
    for path in (d, d / "policy.json", str(d)):
        loaded, m = load_checkpoint(path)
        assert m == meta and loaded.spec == spec and not loaded.training
        obs = make_obs(3, 5)
        torch.testing.assert_close(loaded(obs), net.eval()(obs), atol=0, rtol=0)


def test_checkpoint_refuses_overwrite(tmp_path, net):
    d = save_checkpoint(tmp_path / "ckpt", net, metadata={"v": 1})
    with pytest.raises(BadInputError, match="not empty"):
        save_checkpoint(d, net, metadata={"v": 2})
    save_checkpoint(d, net, metadata={"v": 2}, overwrite=True)
    assert load_checkpoint(d)[1] == {"v": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
    empty = tmp_path / "empty"
    empty.mkdir()
    save_checkpoint(empty, net)  # an existing empty directory is fine
    with pytest.raises(BadInputError, match="JSON"):
        save_checkpoint(tmp_path / "bad", net, metadata={"x": object()})
    assert not (tmp_path / "bad").exists()


def test_checkpoint_corrupted_weights(tmp_path, net):
    d = save_checkpoint(tmp_path / "ckpt", net)
    w = d / "weights.safetensors"
    expected = file_sha256(w)
    data = bytearray(w.read_bytes())
    data[len(data) // 2] ^= 0x01
    w.write_bytes(bytes(data))
    with pytest.raises(IntegrityError) as info:
        load_checkpoint(d)
    msg = str(info.value)
    assert expected in msg and file_sha256(w) in msg and "weights.safetensors" in msg


@pytest.mark.parametrize("name", ["weights.safetensors", "policy.json"])
def test_checkpoint_missing_file(tmp_path, net, name):
    d = save_checkpoint(tmp_path / "ckpt", net)
    (d / name).unlink()
    with pytest.raises(IntegrityError, match="missing"):
        load_checkpoint(d)


def test_checkpoint_missing_directory(tmp_path):
    with pytest.raises(IntegrityError, match="does not exist"):
        load_checkpoint(tmp_path / "nope" / "policy.json")


def _edit_sidecar(d, fn):
    p = d / "policy.json"
    doc = json.loads(p.read_text())
    fn(doc)
    p.write_text(json.dumps(doc))


def test_checkpoint_bad_spec(tmp_path, net):
    d = save_checkpoint(tmp_path / "ckpt", net)
    _edit_sidecar(d, lambda doc: doc["spec"].update(heads=3))
    with pytest.raises(IntegrityError, match="invalid policy spec") as info:
        load_checkpoint(d)
    assert "heads=3" in str(info.value) and "embed_dim=64" in str(info.value)


def test_checkpoint_bad_json_and_format(tmp_path, net):
    d = save_checkpoint(tmp_path / "ckpt", net)
    _edit_sidecar(d, lambda doc: doc.update(format="corevla.policy/99"))
    with pytest.raises(IntegrityError, match="unknown format"):
        load_checkpoint(d)
    (d / "policy.json").write_text("{not json")
    with pytest.raises(IntegrityError, match="invalid JSON"):
        load_checkpoint(d)


def test_checkpoint_weights_do_not_fit_spec(tmp_path, net):
    d = save_checkpoint(tmp_path / "ckpt", net)
    _edit_sidecar(d, lambda doc: doc["spec"].update(hidden=32))  # hash still matches
    with pytest.raises(IntegrityError, match="shape mismatches") as info:
        load_checkpoint(d)
    assert "encoder.0.0.weight" in str(info.value)

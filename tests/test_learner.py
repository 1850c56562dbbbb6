"""The learner: losses, training loops, pairs from real takeovers, rounds, the CLI, the worker.

Unit tests of the losses and loops use synthetic observations (pure maths on a real network);
everything else runs real highway-env episodes, real oracle takeovers, a real SQLite registry
and, for the CLI and the worker, real zenoh services on loopback.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from corevla.config import Method, PreferenceLoss, load_config
from corevla.episode.rollout import run_episode
from corevla.errors import BadInputError, CorevlaError, NotFoundError
from corevla.policy.builtin import NetworkPolicy
from corevla.policy.checkpoint import weights_bytes
from corevla.policy.network import PolicySpec, build_policy
from corevla.registry_api import SearchQuery, VersionDraft
from corevla.scenarios import ScenarioSuite
from corevla.schemas import FailureReason, FailureReport
from corevla.takeover import AnsweredTakeover, Claim, TakeoverOutcome, TakeoverRecord, WorkerKind, report_sha256
from corevla.transport import free_port
from learner.data import load_dataset
from learner.demos import collect, nominal_tasks
from learner.losses import gather_logp, preference_loss, refinement_loss
from learner.pairs import PairSet
from learner.rounds import pending_rounds, read_takeovers, run_round
from learner.train import (RoundParams, TrainingDiverged, bc_eval, clone, dpo_round, drift, fit_bc, pair_accuracy,
                           steps_per_epoch)
from registry.store import RegistryStore
from takeover.oracle import oracle_answer
from tests.conftest import COREVLA, _cli_env

SPEC = PolicySpec()
F, N, D = SPEC.obs_shape
A = SPEC.num_actions


# -- synthetic data for the maths ------------------------------------------------------------
def synthetic_obs(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, F, N, D, generator=g)
    obs[..., 0] = 0.0
    obs[:, :, :4, 0] = 1.0
    obs[:, :, 4:, 1:] = 0.0
    return obs


def synthetic_pairs(reference, n: int = 96, seed: int = 0) -> PairSet:
    """Per-state pairs where the chosen action is never the reference's greedy one."""
    obs = synthetic_obs(n, seed)
    with torch.no_grad():
        ref_act = reference(obs).argmax(-1)
    chosen = (ref_act + 1) % A
    state = TensorDict({"observation": obs, "chosen": chosen, "rejected": ref_act, "weight": torch.ones(n),
                        "takeover": torch.zeros(n, dtype=torch.long), "step": torch.arange(n)}, batch_size=[n])
    anchor = TensorDict({"observation": obs, "action": chosen, "weight": torch.ones(n),
                         "takeover": torch.zeros(n, dtype=torch.long)}, batch_size=[n])
    return PairSet(state=state, trajectory=None, anchor=anchor, manifest={"takeovers": []})


def retention_states(n: int = 256, seed: int = 99) -> TensorDict:
    return TensorDict({"observation": synthetic_obs(n, seed), "action": torch.zeros(n, dtype=torch.long)},
                      batch_size=[n])


# -- the losses ------------------------------------------------------------------------------
def test_preference_losses_equal_hand_computed_values():
    pi_c, pi_r = torch.tensor([-1.0, -0.5]), torch.tensor([-2.0, -0.3])
    ref_c, ref_r = torch.tensor([-1.5, -0.6]), torch.tensor([-1.0, -0.4])
    # h = (pi_c - pi_r) - (ref_c - ref_r) = [1.5, 0.0]; beta = 0.5 -> beta h = [0.75, 0]
    t = preference_loss(pi_c, pi_r, ref_c, ref_r, beta=0.5)
    assert t.losses.tolist() == pytest.approx([math.log(1 + math.exp(-0.75)), math.log(2.0)], abs=1e-6)
    assert t.chosen_rewards.tolist() == pytest.approx([0.25, 0.05], abs=1e-6)
    assert t.rejected_rewards.tolist() == pytest.approx([-0.5, 0.05], abs=1e-6)
    smooth = preference_loss(pi_c, pi_r, ref_c, ref_r, beta=0.5, label_smoothing=0.1)
    assert smooth.losses[0].item() == pytest.approx(
        0.9 * math.log(1 + math.exp(-0.75)) + 0.1 * math.log(1 + math.exp(0.75)), abs=1e-6)
    ipo = preference_loss(pi_c, pi_r, ref_c, ref_r, beta=0.5, kind="ipo")
    assert ipo.losses.tolist() == pytest.approx([(1.5 - 1.0) ** 2, 1.0], abs=1e-6)
    hinge = preference_loss(pi_c, pi_r, ref_c, ref_r, beta=0.5, kind="hinge")
    assert hinge.losses.tolist() == pytest.approx([0.25, 1.0], abs=1e-6)
    with pytest.raises(ValueError, match="unknown preference loss 'kto'"):
        preference_loss(pi_c, pi_r, ref_c, ref_r, beta=0.5, kind="kto")


def test_one_gradient_step_raises_chosen_and_lowers_rejected():
    reference = build_policy(SPEC, seed=0).eval()
    policy = clone(reference)
    pairs = synthetic_pairs(reference, n=64)
    obs, c, r = pairs.state["observation"], pairs.state["chosen"], pairs.state["rejected"]
    with torch.no_grad():
        ref_lp = torch.log_softmax(reference(obs), -1)
        before = torch.log_softmax(policy(obs), -1)
    lp = torch.log_softmax(policy(obs), -1)
    loss = preference_loss(gather_logp(lp, c), gather_logp(lp, r), gather_logp(ref_lp, c), gather_logp(ref_lp, r),
                           beta=0.5).losses.mean()
    torch.optim.SGD(policy.parameters(), lr=0.05).zero_grad()
    loss.backward()
    with torch.no_grad():
        for p in policy.parameters():
            p -= 0.05 * p.grad
        after = torch.log_softmax(policy(obs), -1)
    assert gather_logp(after, c).mean() > gather_logp(before, c).mean()
    assert gather_logp(after, r).mean() < gather_logp(before, r).mean()


def test_dpo_flips_the_argmax_to_the_chosen_action():
    reference = build_policy(SPEC, seed=0).eval()
    pairs = synthetic_pairs(reference)
    policy = clone(reference)
    assert pair_accuracy(policy, pairs)["chosen_greedy"] == 0.0
    dpo_round(policy, reference, pairs, None, RoundParams(epochs=30, lr=1e-3, kl=0.0))
    assert pair_accuracy(policy, pairs)["chosen_greedy"] > 0.95


def test_anchor_and_kl_reduce_drift_from_the_reference():
    reference = build_policy(SPEC, seed=0).eval()
    pairs, keep = synthetic_pairs(reference), retention_states()
    anchored, bare = clone(reference), clone(reference)
    dpo_round(anchored, reference, pairs, keep, RoundParams(epochs=30, lr=1e-3, anchor=1.0, kl=1.0))
    dpo_round(bare, reference, pairs, keep, RoundParams(epochs=30, lr=1e-3, anchor=0.0, kl=0.0))
    d_anchored, d_bare = drift(anchored, reference, keep), drift(bare, reference, keep)
    assert d_anchored["kl"] < 0.5 * d_bare["kl"], (d_anchored, d_bare)
    assert d_anchored["agreement"] >= d_bare["agreement"]
    # and the anchored policy still learned the preferences
    assert pair_accuracy(anchored, pairs)["chosen_greedy"] > 0.8


def test_rounds_are_deterministic_for_a_seed():
    reference = build_policy(SPEC, seed=0).eval()
    pairs, keep = synthetic_pairs(reference), retention_states()
    a, b, c = clone(reference), clone(reference), clone(reference)
    hp = RoundParams(epochs=3, seed=7)
    ha = dpo_round(a, reference, pairs, keep, hp)
    hb = dpo_round(b, reference, pairs, keep, hp)
    dpo_round(c, reference, pairs, keep, RoundParams(epochs=3, seed=8))
    assert weights_bytes(a) == weights_bytes(b)
    assert [r["loss"] for r in ha] == [r["loss"] for r in hb]
    assert weights_bytes(a) != weights_bytes(c)


def test_steps_per_takeover_gives_a_round_on_more_takeovers_more_steps():
    """An epoch is one pass over the pairs, at least 10 batches; with ``steps_per_takeover`` also at
    least that many batches per takeover the pairs came from (own and aggregated)."""
    reference = build_policy(SPEC, seed=0).eval()
    pairs, keep = synthetic_pairs(reference), retention_states()
    many = PairSet(state=pairs.state, trajectory=None, anchor=pairs.anchor,
                   manifest={"takeovers": [{"id": f"t{i}"} for i in range(60)]})
    off = dpo_round(clone(reference), reference, many, keep, RoundParams(epochs=2, steps_per_takeover=0))
    on = dpo_round(clone(reference), reference, many, keep, RoundParams(epochs=2, steps_per_takeover=0.5))
    assert [r["steps"] for r in off] == [10, 10]  # 96 pairs: one batch a pass, the floor of 10
    assert [r["steps"] for r in on] == [30, 30]  # 0.5 x 60 takeovers
    unnamed = PairSet(state=pairs.state, trajectory=None, anchor=pairs.anchor)  # no takeovers to count
    with pytest.raises(BadInputError, match=r"manifest has no 'takeovers' list \(keys: \[\]\)"):
        dpo_round(clone(reference), reference, unnamed, keep, RoundParams(epochs=1))
    assert steps_per_epoch(RoundParams(steps_per_takeover=0.5), 96, 20) == 10  # 20 takeovers: the floor still binds
    assert steps_per_epoch(RoundParams(steps_per_takeover=0.5), 5000, 20) == 20  # a pass over 5,000 pairs is longer
    assert steps_per_epoch(RoundParams(steps_per_takeover=0.3), 96, 45) == 14  # rounded up
    cfg = load_config(None, ["learner.steps_per_takeover=0.25"])
    assert RoundParams.from_config(cfg, "dpo").steps_per_takeover == 0.25
    # the defaults of a round are the config's (0.5 and beta 0.1, chosen by the efficacy loop run)
    assert RoundParams.from_config(load_config(None, []), "dpo") == RoundParams() and RoundParams().steps_per_takeover == 0.5
    with pytest.raises(CorevlaError, match="steps_per_takeover"):
        load_config(None, ["learner.steps_per_takeover=-1"])


def test_nan_loss_stops_the_round_naming_the_batch():
    reference = build_policy(SPEC, seed=0).eval()
    pairs = synthetic_pairs(reference, n=16)
    pairs.state["observation"][3, 0, 0, 1] = float("nan")
    pairs.state["takeover"][3] = 5
    with pytest.raises(TrainingDiverged, match=r"round loss is nan at epoch 1, batch 0 \(takeover rows \[0, 5\]\)"):
        dpo_round(clone(reference), reference, pairs, None, RoundParams(epochs=1))



def _loss_batches(reference, n: int = 32, q: int = 3, t: int = 4):
    """A state, trajectory, anchor and retention batch with the reference's log-probabilities."""
    pairs = synthetic_pairs(reference, n=n)
    state = pairs.state.clone()
    traj = TensorDict({"chosen_observation": synthetic_obs(q * t, 1).reshape(q, t, F, N, D),
                       "rejected_observation": synthetic_obs(q * t, 2).reshape(q, t, F, N, D),
                       "chosen_action": torch.arange(q * t).reshape(q, t) % A,
                       "rejected_action": (torch.arange(q * t).reshape(q, t) + 2) % A,
                       "chosen_weight": torch.ones(q, t), "rejected_weight": torch.ones(q, t)}, batch_size=[q, t])
    keep = retention_states(n=16)
    with torch.no_grad():
        lp = torch.log_softmax(reference(state["observation"]), -1)
        state["ref_chosen"] = gather_logp(lp, state["chosen"])
        state["ref_rejected"] = gather_logp(lp, state["rejected"])
        for side in ("chosen", "rejected"):
            obs = traj[f"{side}_observation"].reshape(q * t, F, N, D)
            traj[f"ref_{side}"] = gather_logp(torch.log_softmax(reference(obs), -1),
                                              traj[f"{side}_action"].reshape(-1)).reshape(q, t)
        ret = TensorDict({"observation": keep["observation"],
                          "ref_logp": torch.log_softmax(reference(keep["observation"]), -1)}, batch_size=[16])
    return state, traj, pairs.anchor, ret


def test_refinement_loss_returns_named_parts_that_add_up_to_the_total():
    reference = build_policy(SPEC, seed=0).eval()
    policy = clone(reference)
    with torch.no_grad():  # move the policy off the reference so that every part is non-zero
        for p in policy.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
    state, traj, anchor, ret = _loss_batches(reference)
    parts = refinement_loss(policy, state, traj, anchor, ret, beta=0.5, kind=PreferenceLoss.SIGMOID,
                            label_smoothing=0.0, anchor=0.7, kl=0.3)
    for name in ("loss", "preference", "trajectory", "anchor_nll", "kl", "rewards_chosen", "rewards_rejected",
                 "rewards_accuracies", "rewards_margins", "logps_chosen", "logps_rejected", "trajectory_accuracies",
                 "trajectory_margins"):
        value = getattr(parts, name)
        assert isinstance(value, torch.Tensor) and value.shape == () and torch.isfinite(value), name
    assert parts.kl.item() > 0 and parts.anchor_nll.item() > 0
    assert (parts.anchor_weight, parts.kl_weight) == (0.7, 0.3)
    total = parts.preference + parts.trajectory + 0.7 * parts.anchor_nll + 0.3 * parts.kl
    assert torch.equal(parts.loss, total)  # bit for bit: the same additions in the same order
    assert parts.loss.requires_grad and not parts.rewards_margins.requires_grad
    assert list(parts.metrics()) == ["loss/preference", "rewards/chosen", "rewards/rejected", "rewards/accuracies",
                                     "rewards/margins", "logps/chosen", "logps/rejected", "loss/trajectory",
                                     "trajectory/accuracies", "trajectory/margins", "nll", "kl", "agreement", "loss"]
    assert not any(v.requires_grad for v in parts.metrics().values())
    # absent batches: absent parts, not in the sum nor in the metrics; the kind may be a string
    bare = refinement_loss(policy, state, None, None, None, beta=0.5, kind="ipo", anchor=0.7, kl=0.3)
    assert bare.trajectory is None and bare.anchor_nll is None and bare.kl is None
    assert torch.equal(bare.loss, bare.preference) and (bare.anchor_weight, bare.kl_weight) == (0.0, 0.0)
    assert set(bare.metrics()) == {"loss", "loss/preference", "rewards/chosen", "rewards/rejected",
                                   "rewards/accuracies", "rewards/margins", "logps/chosen", "logps/rejected"}
    # a round logs exactly these keys (means over the epoch's steps)
    pairs = synthetic_pairs(reference, n=32)
    [row] = dpo_round(clone(reference), reference, pairs, retention_states(n=16), RoundParams(epochs=1))
    assert row["steps"] >= 1  # the optimiser steps of the epoch
    assert set(row) - {"epoch", "wall_s", "steps"} == {"loss", "loss/preference", "rewards/chosen", "rewards/rejected",
                                              "rewards/accuracies", "rewards/margins", "logps/chosen",
                                              "logps/rejected", "nll", "kl", "agreement"}


def test_loss_shape_mismatches_are_refused_naming_the_shapes():
    reference = build_policy(SPEC, seed=0).eval()
    state, traj, anchor, ret = _loss_batches(reference, n=32)
    kw = dict(beta=0.5, anchor=1.0, kl=1.0)
    short = {k: state[k] for k in state.keys()}
    short["chosen"] = short["chosen"][:31]
    with pytest.raises(ValueError, match=r"state batch: 'chosen' has shape \(31,\), expected \(32,\) .*"
                                         rf"\(32, {F}, {N}, {D}\)"):
        refinement_loss(reference, short, None, None, None, **kw)
    flat = {k: traj[k] for k in traj.keys()}
    flat["rejected_action"] = flat["rejected_action"].reshape(-1)
    with pytest.raises(ValueError, match=r"trajectory batch: 'rejected_action' has shape \(12,\), expected \(3, 4\) "
                                         r"\(\(Q, T\)"):
        refinement_loss(reference, state, flat, None, None, **kw)
    with pytest.raises(ValueError, match=r"trajectory batch: 'chosen_observation' has shape \(12,\), expected "
                                         r"\(Q, T, \.\.\.\)"):
        refinement_loss(reference, state, {**flat, "chosen_observation": torch.zeros(12)}, None, None, **kw)
    anchor_bad = {"observation": anchor["observation"], "action": anchor["action"], "weight": torch.ones(5)}
    with pytest.raises(ValueError, match=r"anchor batch: 'weight' has shape \(5,\), expected \(32,\)"):
        refinement_loss(reference, state, None, anchor_bad, None, **kw)
    ret_bad = {"observation": ret["observation"], "ref_logp": ret["ref_logp"][:, :3]}
    with pytest.raises(ValueError, match=rf"retention batch: 'ref_logp' has shape \(16, 3\), expected \(16, {A}\)"):
        refinement_loss(reference, state, None, None, ret_bad, **kw)
    with pytest.raises(ValueError, match=r"retention batch: 'ref_logp' has shape \(8, 5\), expected \(B, A\)"):
        refinement_loss(reference, state, None, None, {**ret_bad, "ref_logp": torch.zeros(8, 5)}, **kw)
    with pytest.raises(ValueError, match=r"got shapes \(2,\), \(2,\), \(3,\), \(2,\)"):
        preference_loss(torch.zeros(2), torch.zeros(2), torch.zeros(3), torch.zeros(2), beta=0.5)
    with pytest.raises(ValueError, match="unknown preference loss 'kto'; expected one of sigmoid, ipo, hinge"):
        refinement_loss(reference, state, None, None, None, kind="kto", **kw)
    # the enum and its value are the same loss
    pi = torch.tensor([-1.0, -0.5])
    assert torch.equal(preference_loss(pi, pi - 1, pi, pi, beta=0.5, kind=PreferenceLoss.IPO).losses,
                       preference_loss(pi, pi - 1, pi, pi, beta=0.5, kind="ipo").losses)


def test_method_hyper_parameters_from_config_zero_the_ablation_and_stay_plain_json():
    cfg = load_config(None, ["learner.anchor=0.5", "learner.kl=2.0", "learner.loss=ipo", "learner.epochs=7",
                             "learner.seed=3"])
    dpo = RoundParams.from_config(cfg, "dpo")
    assert dpo.method is Method.DPO and dpo.loss is PreferenceLoss.IPO
    assert (dpo.anchor, dpo.kl, dpo.epochs, dpo.seed) == (0.5, 2.0, 7, 3)
    ablation = RoundParams.from_config(cfg, Method.DPO_NO_ANCHOR)
    assert ablation.method is Method.DPO_NO_ANCHOR and (ablation.anchor, ablation.kl) == (0.0, 0.0)
    assert RoundParams.from_config(cfg, "bc").method is Method.BC
    doc = ablation.as_dict()
    assert doc["method"] == "dpo-no-anchor" and doc["loss"] == "ipo"
    assert type(doc["method"]) is str and type(doc["loss"]) is str  # plain JSON values: round ids hash them
    assert list(doc) == ["method", "loss", "beta", "label_smoothing", "anchor", "kl", "epochs", "lr", "batch_size",
                         "trajectory_batch", "min_steps_per_epoch", "steps_per_takeover", "max_grad_norm", "seed"]
    assert RoundParams.from_manifest(json.loads(json.dumps(doc))) == ablation  # a manifest read back from disk
    # off, steps_per_takeover is left out of the id (rounds from before it keep theirs) and reads back as off
    off = RoundParams(steps_per_takeover=0)
    assert "steps_per_takeover" not in off.as_dict() and RoundParams.from_manifest(off.as_dict()) == off
    assert RoundParams(method="bc").method is Method.BC
    with pytest.raises(ValueError, match="method 'ppo': expected one of dpo, bc, dpo-no-anchor"):
        RoundParams.from_config(cfg, "ppo")
    with pytest.raises(ValueError, match="method 'ppo': expected one of dpo, bc, dpo-no-anchor"):
        RoundParams(method="ppo")
    with pytest.raises(ValueError, match="loss 'kto': expected one of sigmoid, ipo, hinge"):
        RoundParams(loss="kto")

# -- the pre-stage on real demonstrations ----------------------------------------------------
def test_behaviour_cloning_reduces_held_out_loss(suite):
    nominal = [suite.get("highway-dense"), suite.get("merge-ramp")]
    train, _ = collect(nominal_tasks(nominal, 4), processes=2)
    held, summaries = collect(nominal_tasks(nominal, 2, offset=10), processes=1)
    assert train.batch_size[0] > 60 and held.batch_size[0] > 30
    assert train["observation"].shape[1:] == (F, N, D) and set(train["action"].unique().tolist()) <= set(range(A))
    assert all(s["success"] for s in summaries)  # the demonstrator drives nominal traffic
    net = build_policy(SPEC, seed=0)
    before = bc_eval(net, held)["loss"]
    hist = fit_bc(net, train, epochs=6, lr=1e-3, batch_size=64, seed=0, holdout=held)
    assert hist[-1]["holdout_loss"] < 0.7 * before, (before, hist[-1])
    assert hist[-1]["loss"] < hist[0]["loss"]


def test_the_oracle_demonstrates_where_idm_fails_and_an_unknown_demonstrator_is_refused(suite):
    """``expert="oracle"`` labels with the lookahead oracle (the ceiling benchmark clones it on the
    long tail): on collection seeds of cut-in where idm crashes, the oracle drives them through."""
    fam = [suite.get("cut-in")]
    tasks = nominal_tasks(fam, 3)
    by_idm, s_idm = collect(tasks, processes=1)
    by_oracle, s_oracle = collect(tasks, processes=1, expert="oracle")
    assert all(s["success"] for s in s_oracle) and not all(s["success"] for s in s_idm), (s_idm, s_oracle)
    assert by_oracle["observation"].shape[1:] == (F, N, D)
    assert set(by_oracle["action"].unique().tolist()) <= set(range(A))
    # record_idm: what idm would do in each state, beside the label; the labels themselves unchanged
    marked, _ = collect(tasks, processes=1, expert="oracle", record_idm=True)
    assert torch.equal(marked["action"], by_oracle["action"]) and "idm_action" not in by_oracle.keys()
    intervening = marked["action"] != marked["idm_action"]
    assert 0 < int(intervening.sum()) < len(intervening)  # it intervenes where idm would crash, not everywhere
    idm_marked, _ = collect(tasks[:1], processes=1, record_idm=True)
    assert torch.equal(idm_marked["idm_action"], idm_marked["action"])
    with pytest.raises(ValueError, match="demonstrator 'human': expected one of idm, oracle"):
        collect(tasks, expert="human")


# -- real takeovers, rounds and the registry -------------------------------------------------
SMALL = ["learner.dagger_rounds=1", "learner.dagger_episodes=4", "learner.pretrain_epochs=4",
         "learner.eval_seeds=1", "learner.epochs=4", "learner.retention_episodes=4"]


def _records(store, suite, cfg, family: str = "cut-in", want: int = 3) -> list[AnsweredTakeover]:
    """Failures of the champion on ``family``'s collection seeds, answered by the oracle."""
    policy = NetworkPolicy.from_registry(store, "@champion")
    fam = suite.get(family)
    out = []
    for seed in list(fam.seeds.collection)[:12]:
        res = run_episode(fam, seed, policy, cfg.detectors)
        if res.failure_report is None or res.success:
            continue
        claim = Claim(item_id=res.failure_report.episode_id, lease_id="lease", lease_expires=time.time() + 600,
                      attempts=1, report=res.failure_report, takeover_before_s=3.0)
        rec = oracle_answer(claim, suite, cfg.detectors, worker_id="oracle-test")
        if rec.outcome == TakeoverOutcome.RECOVERED:
            out.append(AnsweredTakeover(report=res.failure_report, record=rec))
        if len(out) == want:
            break
    assert out, f"the pre-stage clone did not fail on {family} (cannot build takeovers)"
    return out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A workdir with a small pre-stage v1 (champion) and oracle takeovers of its cut-in failures."""
    from learner.pretrain import run_pretrain

    wd = tmp_path_factory.mktemp("learner")
    cfg = load_config(None, [f"run.workdir={wd}", *SMALL])
    store = RegistryStore(cfg.registry.store_root(wd))
    summary = run_pretrain(cfg, store, episodes=6).to_json()
    suite = ScenarioSuite.default()
    records = _records(store, suite, cfg)
    (wd / "takeovers.jsonl").write_text("".join(r.model_dump_json(by_alias=True) + "\n" for r in records))
    store.close()
    return {"workdir": wd, "cfg": cfg, "summary": summary, "records": records}


def _copy_workdir(src: Path, dst: Path) -> None:
    import shutil

    shutil.copytree(src / "registry", dst / "registry")
    shutil.copytree(src / "learner" / "demos", dst / "learner" / "demos")


def test_pretrain_publishes_v1_as_champion_with_lineage(trained):
    s = trained["summary"]
    assert s["version"] == "policy@v1" and s["champion"] == "policy@v1"
    m = s["metrics"]
    assert m["holdout_loss"] < m["holdout_loss_before"]
    assert set(s["success"]) == set(ScenarioSuite.default().names())
    store = RegistryStore(trained["cfg"].registry.store_root(trained["workdir"]))
    rec = store.resolve("@champion")
    assert rec.producer == "pretrain" and rec.parents == []
    assert rec.data_manifest["demonstrations"]["demonstrator"] == "idm"
    assert rec.data_manifest["dagger"][0]["states"] > 0
    assert rec.spec["observation"]["frames"] == F
    assert rec.hyperparams["threads"] == trained["cfg"].learner.threads  # how it was fitted (corevla.numerics)
    assert rec.hyperparams["cpu_kernels"] == torch.backends.cpu.get_cpu_capability()
    store.close()
    data, manifest = load_dataset(trained["workdir"] / "learner" / "demos")
    assert manifest["kind"] == "demonstrations" and data.batch_size[0] > 0
    # its training curves: a point per optimiser step of the clone and of each DAgger round
    from corevla.curves import read_curves
    from learner.pretrain import curves_dir

    curves = read_curves(curves_dir(trained["cfg"]))
    assert sorted(curves) == ["bc", *(f"dagger-{r + 1}" for r in range(trained["cfg"].learner.dagger_rounds))]
    for fit in curves.values():
        steps = [st for st, _ in fit["loss/bc"]]
        assert steps == list(range(1, len(steps) + 1)) and len(steps) >= trained["cfg"].learner.pretrain_epochs
        assert all(0.0 <= v <= 1.0 for _, v in fit["accuracy/bc"])


def test_the_pre_stage_may_clone_the_oracle_instead_of_idm(tmp_path):
    """``learner.pretrain_expert=oracle``: the oracle drives the demonstrations and labels the DAgger
    states, and the lineage and the kept demonstrations say so."""
    from learner.pretrain import plan_pretrain, run_pretrain

    cfg = load_config(None, [f"run.workdir={tmp_path}", *SMALL, "learner.pretrain_expert=oracle",
                             "learner.dagger_episodes=2", "learner.processes=1"])
    with RegistryStore(cfg.registry.store_root(tmp_path)) as store:
        run_pretrain(cfg, store, episodes=4)
        rec = store.resolve("@champion")
    assert rec.data_manifest["demonstrations"]["demonstrator"] == "oracle"
    assert rec.config["learner"]["pretrain_expert"] == "oracle"
    data, manifest = load_dataset(tmp_path / "learner" / "demos")
    assert manifest["demonstrator"] == "oracle"
    oracle, _ = collect(plan_pretrain(cfg, episodes=4).tasks, expert="oracle")
    assert torch.equal(data["action"], oracle["action"])  # the oracle's own labels, state by state


def test_pairs_from_real_takeovers_replay_the_episode(trained):
    from learner.pairs import build_pairs

    store = RegistryStore(trained["cfg"].registry.store_root(trained["workdir"]))
    from corevla.registry_api import load_policy

    reference, _ = load_policy(store, "@champion")
    store.close()
    recs = trained["records"]
    pairs = build_pairs(recs, reference, failure_window=2, failure_window_weight=0.0)
    m = pairs.manifest
    assert [t["id"] for t in m["takeovers"]] == [r.episode_id for r in recs]
    assert sum(t["states"] for t in m["takeovers"]) == pairs.anchor.batch_size[0]
    for t, r in zip(m["takeovers"], recs):  # the chosen side is the takeover, step for step
        assert t["states"] <= len(r.record.takeover_actions) and t["start_step"] == r.record.start_step
    rows = pairs.anchor["takeover"] == 0
    assert pairs.anchor["action"][rows].tolist() == recs[0].record.takeover_actions[:int(rows.sum())]
    # chosen != rejected in every per-state pair, and rejected is the reference's greedy action
    assert bool((pairs.state["chosen"] != pairs.state["rejected"]).all())
    with torch.no_grad():
        assert pairs.state["rejected"].tolist() == reference(pairs.state["observation"]).argmax(-1).tolist()
    # the failure window is excluded: no pair from the two steps before the reported failure
    fail = {i: t["fail_step"] for i, t in enumerate(m["takeovers"])}
    for k, step in zip(pairs.state["takeover"].tolist(), pairs.state["step"].tolist()):
        assert not (fail[k] - 2 <= step < fail[k])
    assert pairs.trajectory is not None and pairs.trajectory.batch_size[0] == m["trajectory_pairs"]
    traj = pairs.trajectory[0]
    n_rej = int((traj["rejected_weight"] > 0).sum())
    key = recs[0].report.replay_key
    assert traj["rejected_action"][:n_rej].tolist() == [a for a in key.actions[recs[0].record.start_step:]][:n_rej]


def test_round_publishes_a_candidate_whose_lineage_names_parent_and_takeovers(trained, tmp_path):
    _copy_workdir(trained["workdir"], tmp_path)  # the module's registry stays at v1 for the other tests
    cfg = trained["cfg"].with_workdir(tmp_path)
    store = RegistryStore(cfg.registry.store_root(tmp_path))
    try:
        res = run_round(cfg, store, trained["records"], base="@champion", method="dpo").to_json()
        rec = store.resolve(res["version"])
        assert rec.parents == ["policy@v1"] and rec.producer == "learner" and rec.round == 1
        assert [t["id"] for t in rec.data_manifest["takeovers"]] == [r.episode_id for r in trained["records"]]
        assert rec.hyperparams["anchor"] == 1.0 and rec.hyperparams["kl"] == 1.0 and rec.tags["method"] == "dpo"
        assert rec.hyperparams["threads"] == cfg.learner.threads and rec.hyperparams["cpu_kernels"]
        for key in ("train/rewards/accuracies", "train/rewards/margins", "train/logps/chosen", "train/kl",
                    "retention/agreement", "pairs/chosen_greedy"):
            assert key in rec.metrics
        assert len(res["history"]) == cfg.learner.epochs
        # the round's curves: every optimiser step, read back; their means are the epochs' rows
        from corevla.curves import read_curves

        curves = read_curves(Path(res["round_dir"]) / "curves")["round"]
        total = sum(row["steps"] for row in res["history"])
        for name in ("loss/total", "loss/preference", "rewards/accuracies", "kl", "agreement"):
            assert [st for st, _ in curves[name]] == list(range(1, total + 1)), name
        first = res["history"][0]
        head = [v for _, v in curves["rewards/accuracies"][:first["steps"]]]
        assert sum(head) / len(head) == pytest.approx(first["rewards/accuracies"], rel=1e-5)
        assert (Path(res["round_dir"]) / "done.json").is_file() and not pending_rounds(cfg)
        state, manifest = load_dataset(Path(res["round_dir"]) / "pairs" / "state")
        assert manifest["state_pairs"] == state.batch_size[0] == rec.metrics["data/state_pairs"]
        # the same round again is found by its tag, not published twice
        again = run_round(cfg, store, trained["records"], base="policy@v1", method="dpo")
        assert again.version == res["version"] and again.resumed
        # the baselines run on the same data
        for method in ("bc", "dpo-no-anchor"):
            b = run_round(cfg, store, trained["records"], base="policy@v1", method=method)
            brec = store.resolve(b.version)
            assert brec.tags["method"] == method and brec.parents == ["policy@v1"]
        assert store.resolve(b.version).hyperparams["anchor"] == 0.0
    finally:
        store.close()


def test_a_round_aggregates_the_takeovers_of_its_lineages_earlier_rounds(trained, tmp_path):
    """DAgger's aggregation: round 2 on v2 learns from its own takeovers and round 1's (replayed
    against v2), lists them apart, and consumes only its own; off by config, it learns from its own."""
    _copy_workdir(trained["workdir"], tmp_path)
    cfg = trained["cfg"].with_workdir(tmp_path)
    recs = trained["records"]
    assert len(recs) >= 2
    store = RegistryStore(cfg.registry.store_root(tmp_path))
    try:
        first = run_round(cfg, store, recs[:1], base="policy@v1", method="dpo")
        assert first.aggregated == [] and first.takeovers == [recs[0].episode_id]
        second = run_round(cfg, store, recs[1:], base=first.version, method="dpo")
        assert second.takeovers == [r.episode_id for r in recs[1:]]
        assert second.aggregated == [recs[0].episode_id]
        rec = store.resolve(second.version)
        assert rec.parents == [first.version] and rec.data_manifest["aggregated"] == [recs[0].episode_id]
        assert {t["id"] for t in rec.data_manifest["takeovers"]} == {r.episode_id for r in recs}
        assert rec.metrics["data/aggregated"] == 1 and rec.metrics["data/takeovers"] == len(recs)
        rdir = Path(second.round_dir)
        manifest = json.loads((rdir / "manifest.json").read_text())
        assert [t["id"] for t in manifest["takeovers"]] == second.takeovers
        assert [t["id"] for t in manifest["aggregated"]] == second.aggregated
        assert [t.episode_id for t in read_takeovers(rdir / "aggregated.jsonl")] == [recs[0].episode_id]
        # round 1 again: its own takeovers are not aggregated twice, so it is the same round
        again = run_round(cfg, store, recs[:1], base="policy@v1", method="dpo")
        assert again.resumed and again.version == first.version
        off = load_config(None, [f"run.workdir={tmp_path}", *SMALL, "learner.aggregate=false"])
        alone = run_round(off, store, recs[1:], base=first.version, method="bc")
        assert alone.aggregated == [] and store.resolve(alone.version).metrics["data/aggregated"] == 0
    finally:
        store.close()


def test_bad_rounds_are_refused_before_training(trained, tmp_path):
    cfg = trained["cfg"].with_workdir(tmp_path)
    store = RegistryStore(cfg.registry.store_root(tmp_path))
    src = RegistryStore(trained["cfg"].registry.store_root(trained["workdir"]))
    v1 = src.resolve("policy@v1")
    store.publish(src.blob(v1.weights_sha256), v1.spec, VersionDraft(producer="pretrain"))
    src.close()
    try:
        n = len(store.versions())
        with pytest.raises(BadInputError, match="the set is empty"):
            run_round(cfg, store, [], base="@champion")
        with pytest.raises(NotFoundError, match="policy@v9"):
            run_round(cfg, store, trained["records"], base="v9")
        three = PolicySpec(frames=3)
        store.publish(weights_bytes(build_policy(three, seed=0)), three.model_dump(mode="json"),
                      VersionDraft(producer="import"))
        with pytest.raises(CorevlaError, match=r"does not match the observation config.*\(3, 8, 7\)"):
            run_round(cfg, store, trained["records"], base="v2")
        assert not (tmp_path / "learner" / "rounds").exists()  # refused before any work
        # all-agreeing: "takeovers" whose actions are what v1 itself did (its own episode)
        policy = NetworkPolicy.from_registry(store, "v1")
        fam = ScenarioSuite.default().get("highway-dense")
        res = run_episode(fam, fam.seeds.collection[0], policy, cfg.detectors)
        key = res.replay_key
        report = FailureReport(episode_id=key.episode_id, sender="test", reason=FailureReason.NEAR_MISS, severity=0.1,
                               step=len(key.actions), time=1.0, policy_version="policy@v1", trigger_score=0.1,
                               detections=[], replay_key=key, metrics={}, created_at=time.time())
        agree = TakeoverRecord(episode_id=key.episode_id, report_sha256=report_sha256(report), worker_id="t",
                               worker_kind=WorkerKind.ORACLE, lease_id="l", start_step=0,
                               takeover_actions=list(key.actions), outcome="recovered", success=True)
        with pytest.raises(BadInputError, match="agrees with the takeover action at every weighted state"):
            run_round(cfg, store, [AnsweredTakeover(report=report, record=agree)], base="v1")
        assert len(store.versions()) == n + 1  # only the v2 published above
    finally:
        store.close()


# -- the CLI and the worker over zenoh -------------------------------------------------------
def _start(args, cwd) -> subprocess.Popen:
    return subprocess.Popen([COREVLA, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=cwd, env=_cli_env())


def _run(args, cwd, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([COREVLA, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=timeout,
                          env=_cli_env())


def test_cli_learn_from_queue_over_zenoh_consumes_and_publishes(trained, tmp_path):
    """pretrain's v1 → failures submitted to a queue service → oracle takeovers → `corevla learn
    --from-queue --connect` publishes a candidate through the registry service and consumes them."""
    from corevla.queue_client import QueueClient
    from corevla.transport import Keys, open_client

    _copy_workdir(trained["workdir"], tmp_path)
    port, run = free_port(), f"l{free_port()}"
    ep = f"tcp/127.0.0.1:{port}"
    common = ["--workdir", tmp_path, "--set", f"run.name={run}"]
    procs = [_start(["queue", "serve", "--listen", ep, *common], tmp_path)]
    procs.append(_start(["registry", "serve", "--connect", ep, *common], tmp_path))
    session = open_client([ep])
    try:
        client = QueueClient(session, Keys("corevla", run), timeout=5.0)
        client.wait_ready(60)
        reports = [r.report for r in trained["records"][:2]]
        for rep in reports:
            client.submit(rep)
        work = _run(["takeover", "--worker", "oracle", "--until-empty", "--connect", ep, *common], tmp_path)
        assert work.returncode == 0, work.stderr
        res = None
        deadline = time.time() + 60
        while time.time() < deadline:  # the registry service may still be coming up
            r = _run(["learn", "--method", "dpo", "--from-queue", "--connect", ep, "--json", *common,
                      "--set", "learner.epochs=3"], tmp_path)
            if r.returncode == 0:
                res = json.loads(r.stdout)
                break
            assert "registry" in r.stderr or "did not answer" in r.stderr, r.stderr
            time.sleep(1)
        assert res is not None, r.stderr
        assert res["parent"] == "policy@v1" and sorted(res["consumed"]) == sorted(x.episode_id for x in reports)
        for rep in reports:
            assert client.show(rep.episode_id).state.value == "consumed"
            assert client.show(rep.episode_id).consumed_round == 1
        lin = _run(["registry", "show", res["version"], "--json", "--connect", ep, *common], tmp_path)
        shown = json.loads(lin.stdout)
        assert shown["parents"] == ["policy@v1"]
        assert sorted(t["id"] for t in shown["data_manifest"]["takeovers"]) == sorted(x.episode_id for x in reports)
        # nothing left: a clear message, nothing published, exit 2
        empty = _run(["learn", "--from-queue", "--connect", ep, *common], tmp_path)
        assert empty.returncode == 2 and "the set is empty" in " ".join(empty.stderr.split())
        assert "Traceback" not in empty.stderr
    finally:
        session.close()
        for p in procs:
            p.terminate()
            p.wait(timeout=20)


@pytest.mark.slow  # one of the longest of the suite (1-3 min): run with -m slow
def test_cli_pretrain_publishes_v1_and_refuses_a_missing_device(tmp_path):
    common = ["--workdir", tmp_path, "--set", "learner.dagger_rounds=0", "--set", "learner.eval_seeds=1",
              "--set", "learner.pretrain_epochs=2"]
    if not torch.cuda.is_available():
        bad = _run(["pretrain", "--episodes", "2", "--device", "cuda", *common], tmp_path)
        assert bad.returncode == 2 and "CUDA is not available" in bad.stderr and "Traceback" not in bad.stderr
        assert not (tmp_path / "learner").exists()  # refused before collecting anything
    r = _run(["pretrain", "--episodes", "4", "--json", *common], tmp_path)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["version"] == "policy@v1" and doc["champion"] == "policy@v1"
    assert set(doc["success"]) == set(ScenarioSuite.default().names())
    again = _run(["pretrain", "--episodes", "4", "--json", *common], tmp_path)
    assert json.loads(again.stdout)["version"] == "policy@v2"
    assert json.loads(again.stdout)["champion"] == "policy@v1"  # an existing champion is left alone


def test_learner_worker_runs_a_round_when_takeovers_arrive(trained, tmp_path):
    from corevla.queue_client import QueueClient
    from corevla.transport import Keys, open_client

    _copy_workdir(trained["workdir"], tmp_path)
    port, run = free_port(), f"w{free_port()}"
    ep = f"tcp/127.0.0.1:{port}"
    common = ["--workdir", tmp_path, "--set", f"run.name={run}"]
    procs = [_start(["queue", "serve", "--listen", ep, *common], tmp_path),
             _start(["registry", "serve", "--connect", ep, *common], tmp_path)]
    session = open_client([ep])
    try:
        client = QueueClient(session, Keys("corevla", run), timeout=5.0)
        client.wait_ready(60)
        worker = _start(["learner", "serve", "--once", "--connect", ep, *common, "--set", "learner.trigger_takeovers=2",
                         "--set", "learner.poll_s=0.5", "--set", "learner.epochs=2"], tmp_path)
        procs.append(worker)
        for rec in trained["records"][:2]:
            client.submit(rec.report)
        work = _run(["takeover", "--worker", "oracle", "--until-empty", "--connect", ep, *common], tmp_path)
        assert work.returncode == 0, work.stderr
        _, stderr = worker.communicate(timeout=300)
        assert worker.returncode == 0, stderr
        assert "round done: policy@v2" in stderr
        assert client.stats().depth["consumed"] == 2
        # asked over zenoh: a worker whose trigger is out of reach runs a round on request
        from corevla.errors import WireError
        from corevla.rpc import Request, RpcClient
        from corevla.learner_api import RoundRequest

        class Raw(Request):  # a request the worker's own model would refuse to build
            method: str

        client.submit(trained["records"][2].report)
        work = _run(["takeover", "--worker", "oracle", "--until-empty", "--connect", ep, *common], tmp_path)
        assert work.returncode == 0, work.stderr
        asked = _start(["learner", "serve", "--connect", ep, *common, "--set", "learner.trigger_takeovers=100",
                        "--set", "learner.poll_s=0.5", "--set", "learner.epochs=2"], tmp_path)
        procs.append(asked)
        rpc = RpcClient(session, Keys("corevla", run).learner, timeout=2.0)
        deadline = time.time() + 120
        while True:
            try:
                rpc.call("ping")
                break
            except Exception:
                assert time.time() < deadline and asked.poll() is None
                time.sleep(0.5)
        assert rpc.call("round", RoundRequest(method="dpo"))["queued"]
        while not rpc.call("status")["rounds"]:
            assert time.time() < deadline, "the requested round did not run"
            time.sleep(0.5)
        [entry] = rpc.call("status")["rounds"]
        assert entry["ok"] and entry["version"] == "policy@v3" and entry["consumed"] == 1
        with pytest.raises(WireError, match="method: Input should be 'dpo', 'bc' or 'dpo-no-anchor'"):
            rpc.call("round", Raw(method="ppo"))
    finally:
        session.close()
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=20)


def test_a_round_killed_mid_training_reruns_from_its_manifest(trained, tmp_path):
    _copy_workdir(trained["workdir"], tmp_path)
    common = ["--workdir", tmp_path, "--set", "learner.epochs=12"]  # long enough to be killed a second into it
    proc = _start(["learn", "--takeovers", trained["workdir"] / "takeovers.jsonl", *common], tmp_path)
    rounds = tmp_path / "learner" / "rounds"
    deadline = time.time() + 240
    while time.time() < deadline and not any(rounds.glob("*/pairs/state/manifest.json")):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    time.sleep(1.0)  # training has started
    assert proc.poll() is None, "the round finished before it could be killed; make it longer"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    cfg = load_config(None, [f"run.workdir={tmp_path}"])
    [pending] = pending_rounds(cfg)
    store = RegistryStore(cfg.registry.store_root(tmp_path))
    assert [v.label for v in store.versions()] == ["policy@v1"]  # nothing half-published
    store.close()
    r = _run(["learn", "--resume", "--json", *common], tmp_path)
    assert r.returncode == 0, r.stderr
    [res] = json.loads(r.stdout)["resumed"]
    assert res["round_id"] == pending.name and res["parent"] == "policy@v1"
    store = RegistryStore(cfg.registry.store_root(tmp_path))
    try:
        found = store.search(SearchQuery(tags={"round_id": pending.name}))
        assert [v.label for v in found] == [res["version"]]
        assert store.verify().ok
    finally:
        store.close()
    assert not pending_rounds(cfg)
    assert read_takeovers(pending)[0].episode_id == trained["records"][0].episode_id


def test_embedded_run_drives_the_champion_then_learn_from_the_workdir_queue(trained, tmp_path):
    """`corevla run` with actors on registry:@champion (the launcher starts the registry service),
    then `corevla learn --from-queue` with no service running: it reads the workdir's queue
    database itself, the round publishes v2 and consumes what the run's oracle answered."""
    _copy_workdir(trained["workdir"], tmp_path)
    common = ["--workdir", tmp_path]
    run = _run(["run", "--collect-only", "--actors", "1", "--episodes", "3", "--json", *common, "--set", "actor.policy=registry:@champion",
                "--set", "scenarios.mix={cut-in: 1}", "--set", "actor.record=false"], tmp_path, timeout=600)
    assert run.returncode == 0, run.stderr
    doc = json.loads(run.stdout)
    assert doc["episodes"] == 3 and doc["flagged"] >= 1, doc
    assert doc["queue"]["depth"]["answered"] >= 1, doc["queue"]
    reports = [json.loads(f.read_text()) for f in (Path(doc["run_dir"]) / "failures").glob("*.json")]
    assert reports and {r["policy_version"] for r in reports} == {"policy@v1"}
    learn = _run(["learn", "--from-queue", "--json", *common, "--set", "learner.epochs=2"], tmp_path)
    assert learn.returncode == 0, learn.stderr
    res = json.loads(learn.stdout)
    assert res["version"] == "policy@v2" and res["parent"] == "policy@v1"
    assert len(res["consumed"]) == doc["queue"]["depth"]["answered"]


def test_curves_are_written_through_torchrls_loggers_and_read_back(tmp_path):
    from corevla.errors import ConfigError
    from corevla.curves import Curves, read_curves

    log = Curves(tmp_path / "c", "fit", "csv")
    for i in range(3):
        log({"loss/total": 1.0 / (i + 1), "kl": float("nan") if i == 1 else 0.1 * i})
    log.close()
    got = read_curves(tmp_path / "c")
    assert got["fit"]["loss/total"] == [(1, 1.0), (2, 0.5), (3, pytest.approx(1 / 3))]
    assert [st for st, _ in got["fit"]["kl"]] == [1, 3]  # a non-finite value is left out, its step kept
    with open(tmp_path / "c" / "fit" / "scalars" / "kl.csv", "a") as f:
        f.write("4,0.")  # a run killed mid-write: what parses is kept
    assert read_curves(tmp_path / "c")["fit"]["kl"][-1] == (4, 0.0)
    off = Curves(tmp_path / "off", "fit", "off")
    off({"loss": 1.0})
    assert not (tmp_path / "off").exists() and read_curves(tmp_path / "off") == {}
    with pytest.raises(ConfigError, match="expected one of auto, csv, tensorboard, off"):
        Curves(tmp_path / "x", "fit", "wandb")

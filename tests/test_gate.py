"""The benchmark and the regression gate: the statistics on their own, then real gates on real
episodes (a small pre-stage network, its perturbed copy, the built-in policies) through the CLI."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from PIL import Image

from corevla.config import load_config
from corevla.episode.metrics import PENALTY, comfort_share, infractions
from corevla.errors import ConfigError, ExitCode
from corevla.policy.checkpoint import weights_bytes
from corevla.policy.network import PolicySpec, build_policy
from corevla.registry_api import VersionDraft, load_policy
from corevla.scenarios import ScenarioSuite
from corevla.schemas import Detection, FailureReason
from orchestrator.bench import Suite, dump_suite, load_suite
from orchestrator.stats import (bootstrap_mean, floor_failures_allowed, floor_min_episodes, floor_p, holm,
                                obf_spending, wilson)
from registry.store import RegistryStore
from tests.conftest import TEN_POINTS, REPO, squash

SMALL = ["learner.dagger_rounds=1", "learner.dagger_episodes=4", "learner.pretrain_epochs=4", "learner.eval_seeds=0"]
FAST = ["--set", "learner.processes=2"]


# -- the statistics ---------------------------------------------------------------------------
def test_wilson_holm_and_spending():
    lo, hi = wilson(8, 10)
    assert (round(lo, 3), round(hi, 3)) == (0.490, 0.943)  # the textbook Wilson interval
    assert wilson(0, 0) == (0.0, 1.0)
    assert holm([0.01, 0.04, 0.03], 0.05) == [True, False, False]
    assert holm([0.01, 0.02, 0.04], 0.06) == [True, True, True]
    assert obf_spending(0.0, 0.05) == 0.0 and obf_spending(1.0, 0.05) == pytest.approx(0.05)
    spent = [obf_spending(k / 3, 0.05) for k in range(1, 4)]
    assert spent == sorted(spent) and spent[0] < 0.001  # little at the first look, all of it at the last
    mean, lo, hi = bootstrap_mean([1, 2, 3, 4, 10])
    assert mean == 4.0 and lo < mean < hi
    assert bootstrap_mean([0.5] * 7) == (0.5, 0.5, 0.5)


def test_the_floor_test_is_the_exact_binomial_tail_and_knows_what_it_takes():
    assert floor_p(299, 299, 0.99) == pytest.approx(0.99 ** 299)  # none failed: floor ** n
    assert floor_p(298, 299, 0.99) == pytest.approx(0.99 ** 299 + 299 * 0.01 * 0.99 ** 298)
    assert floor_p(0, 0, 0.99) == 1.0
    assert floor_min_episodes(0.99, 0.05) == 299 and 0.99 ** 298 > 0.05  # the textbook "rule of three"'s exact form
    assert floor_min_episodes(0.9, 0.05) == 29
    for n in (10, 299, 472, 473, 600, 1000):
        f = floor_failures_allowed(n, 0.99, 0.05)
        if f >= 0:
            assert floor_p(n - f, n, 0.99) <= 0.05 < floor_p(n - f - 1, n, 0.99)  # f shows it, one more does not
        else:
            assert floor_p(n, n, 0.99) > 0.05
    assert [floor_failures_allowed(n, 0.99, 0.05) for n in (298, 299, 473, 1000)] == [-1, 0, 1, 4]


class _Pool:
    """Stands in for the gate's EpisodePool in the floor's pure logic: seeds in ``fails`` fail."""

    def __init__(self, fails):
        self.fails, self.calls = set(fails), []

    def run(self, tasks, progress=None):
        self.calls.append(len(tasks))
        return [{"policy": n, "family": f, "seed": s, "success": s not in self.fails, "failure_reason":
                 None if s not in self.fails else "collision"} for n, f, s in tasks]


def _floor_suite(floor, seeds, look=10):
    return Suite(families=["highway-dense", "merge-ramp"],
                 gate={"nominal_floor": floor, "floor_seeds": seeds, "look_seeds": look})


def test_the_floor_reuses_the_pairs_episodes_and_stops_once_it_cannot_be_shown():
    from orchestrator.gate import Floor, drive_floor

    scen = ScenarioSuite.default()
    hd, mr = (list(scen.get(f).seeds.gate) for f in ("highway-dense", "merge-ramp"))
    driven = {("highway-dense", s): {"family": "highway-dense", "seed": s, "success": True} for s in hd[:40]}
    clean = Floor(0.99, ["highway-dense", "merge-ramp"], 150)
    pool = _Pool([])
    drive_floor(clean, pool, scen, _floor_suite(0.99, 150), driven)
    assert clean.tested and clean.shown and clean.n == 300 and clean.successes == 300 and clean.allowed == 0
    assert clean.episodes == 260 and sum(pool.calls) == 260  # the pairs' 40 are not driven again
    assert clean.p == pytest.approx(0.99 ** 300) and clean.low <= 1.0 == clean.high

    one = Floor(0.99, ["highway-dense", "merge-ramp"], 150)
    pool = _Pool([mr[3]])  # one failure: 299/300 cannot show 0.99
    drive_floor(one, pool, scen, _floor_suite(0.99, 150), driven)
    assert one.tested and not one.shown and one.stopped_early and one.failures == 1
    assert one.failed == [f"merge-ramp/{mr[3]}: collision"]
    assert one.n < 300 and one.episodes < 260  # it stopped driving at the batch after the failure
    assert one.p > 0.05  # even had every remaining episode passed

    tolerant = Floor(0.95, ["highway-dense", "merge-ramp"], 150)
    drive_floor(tolerant, _Pool([mr[3], mr[7]]), scen, _floor_suite(0.95, 150), driven)
    assert tolerant.shown and tolerant.n == 300 and tolerant.failures == 2 and not tolerant.stopped_early


def test_a_floor_that_cannot_be_shown_is_refused_with_what_it_takes():
    scen = ScenarioSuite.default()
    with pytest.raises(ConfigError) as info:
        load_suite(None, scen, ["gate.nominal_floor=0.99", "gate.floor_seeds=100"])
    text = squash(str(info.value))
    assert "200 episodes cannot show a success floor of 0.99 at alpha 0.05" in text and "299 are needed" in text
    assert "gate.floor_seeds ≥ 150" in text
    with pytest.raises(ConfigError) as info:
        load_suite(None, scen, ["families=[cut-in]", "gate.nominal_floor=0.9"])
    assert "needs a nominal family" in squash(str(info.value)) and "highway-dense" in str(info.value)
    with pytest.raises(ConfigError) as info:
        load_suite(None, scen, ["gate.nominal_floor=0.99", "gate.floor_seeds=5000"])
    assert "gate.floor_seeds: 5000 seeds of family 'highway-dense', its gate set has 1000" in squash(str(info.value))
    assert load_suite(None, scen, ["gate.nominal_floor=0.99", "gate.floor_seeds=150"]).gate.floor_seeds == 150
    cfg = load_config(None, ["loop.gate_nominal_floor=0.99"])
    assert cfg.loop.gate_nominal_floor == 0.99 and cfg.loop.gate_floor_seeds == 300


def test_the_loops_gate_carries_the_nominal_floor_and_a_floor_it_cannot_show_is_refused_at_load():
    from types import SimpleNamespace

    from corevla.config import LOOP_GATE_ALPHA
    from orchestrator.bench import GateSettings
    from orchestrator.controller import Controller, RoundState

    assert GateSettings().alpha == LOOP_GATE_ALPHA  # the loop's config check sizes the floor at the gate's alpha
    cfg = load_config(None, ["loop.gate_nominal_floor=0.97", "loop.gate_floor_seeds=200"])
    me = SimpleNamespace(cfg=cfg, scenarios=ScenarioSuite.default())  # what gate_suite reads of its controller
    suite = Controller.gate_suite(me, RoundState(number=2, families={"cut-in": 3}))
    assert set(suite.families) == {"highway-dense", "merge-ramp", "cut-in"}
    assert (suite.gate.nominal_floor, suite.gate.floor_seeds) == (0.97, 200)
    off = Controller.gate_suite(SimpleNamespace(cfg=load_config(None), scenarios=me.scenarios), RoundState(number=1))
    assert off.gate.nominal_floor == 0.0
    with pytest.raises(ConfigError) as info:
        load_config(None, ["loop.gate_nominal_floor=0.99", "loop.gate_floor_seeds=100"])
    assert "100 seeds × 2 nominal family(ies) cannot show a nominal floor of 0.99" in squash(str(info.value))
    assert "299 episodes are needed (at least 150 seeds)" in squash(str(info.value))
    with pytest.raises(ConfigError) as info:
        load_config(None, ["loop.gate_nominal_floor=0.9", "loop.gate_families=[cut-in]"])
    assert "needs a nominal family in the round's gate" in squash(str(info.value))


# -- the scores -------------------------------------------------------------------------------
def _det(reason, **detail):
    return Detection(reason=reason, step=1, time=0.5, severity=0.5, score=1.0, detail=detail)


def test_infractions_and_their_penalties():
    assert PENALTY == {"vehicle": 0.60, "obstacle": 0.65, "offroad": 0.70, "deadlock": 0.70, "timeout": 0.70,
                       "near_miss": 0.90}
    found = infractions([_det(FailureReason.NEAR_MISS), _det(FailureReason.COLLISION, **{"with": "obstacle"})], True)
    assert found == ["near_miss", "obstacle"]
    assert infractions([], completed=False) == ["timeout"]  # the route was not finished in time
    assert infractions([_det(FailureReason.DEADLOCK)], completed=False) == ["deadlock"]  # no double count


def test_comfort_bounds():
    t = np.arange(100) / 15.0
    cruise = comfort_share(t, np.full(100, 25.0), np.zeros(100))
    brake = comfort_share(t, np.maximum(25.0 - 8.0 * t, 0.0), np.zeros(100))  # −8 m/s², past −4.05
    swerve = comfort_share(t, np.full(100, 25.0), 0.3 * np.sin(2 * np.pi * t))  # yaw rate up to 1.9 rad/s
    assert cruise == 1.0 and brake < 0.5 and swerve < 0.5


# -- suites -----------------------------------------------------------------------------------
def test_pooled_nominal_cells_let_a_near_ceiling_family_pass_but_never_hide_an_inferior_one():
    """38/40 against 39/40 on one nominal family cannot be shown non-inferior alone (p 0.08 at the
    0.10 margin); pooled with a second nominal family at 40/40 it can, while a family that is
    clearly worse still rejects on its own cell."""
    from orchestrator.gate import Cell, Superiority, _update_cell, _update_superiority, decide_look, pooled_cells

    scenarios = ScenarioSuite.default()
    families = ["highway-dense", "merge-ramp", "cut-in"]
    assert [c.name for c in pooled_cells(families, scenarios, TEN_POINTS, True)] == [
        "nominal/success", "nominal/driving_score"]
    assert pooled_cells(families, scenarios, TEN_POINTS, False) == []
    assert pooled_cells(["highway-dense", "cut-in"], scenarios, TEN_POINTS, True) == []

    def row(ok: bool, score: float) -> dict:
        return {"success": ok, "metrics": {"driving_score": score}}

    def run(merge_ramp: list[tuple[dict, dict]], pool: bool) -> tuple[list[Cell], list[Cell], Superiority]:
        pairs = {"highway-dense": [(row(True, 0.9), row(True, 0.9))] * 40, "merge-ramp": merge_ramp,
                 "cut-in": [(row(True, 0.8), row(False, 0.3))] * 30 + [(row(False, 0.3), row(False, 0.3))] * 10}
        cells = [Cell(f, m, 0.10) for f in families for m in ("success", "driving_score")]
        pooled = pooled_cells(families, scenarios, TEN_POINTS, pool)
        sup = Superiority(families=["cut-in"])
        for c in cells:
            _update_cell(c, pairs[c.family], 0.05, 400)
        for c in pooled:
            _update_cell(c, [p for f in c.members for p in pairs[f]], 0.05, 400)
        _update_superiority(sup, pairs["cut-in"], 0.05, 400)
        decide_look(cells, pooled, sup, 0.019, 2)
        return cells, pooled, sup

    one_lost = [(row(False, 0.3), row(True, 0.9))] + [(row(True, 0.9), row(True, 0.9))] * 39
    alone, _, sup = run(one_lost, pool=False)
    by = {c.name: c for c in alone}
    assert by["merge-ramp/success"].decision == "open" and by["merge-ramp/success"].p_noninferior > 0.019
    assert by["cut-in/success"].decision == "non-inferior" and sup.decided
    cells, pooled, _ = run(one_lost, pool=True)
    by = {c.name: c for c in cells}
    assert pooled[0].decision == "non-inferior" and pooled[0].n == 80 and pooled[0].p_noninferior <= 0.019
    assert by["merge-ramp/success"].decision == "non-inferior" and by["merge-ramp/success"].via == "nominal/success"
    # 40 tied pairs alone: p 0.0196 (Tango's ordering) against the look's 0.019, so through the pool too
    assert by["highway-dense/success"].via == "nominal/success" and 0.019 < by["highway-dense/success"].p_noninferior < 0.02
    assert all(c.decision == "non-inferior" for c in cells)
    # a nominal family far worse: its own cell rejects, the pooled cell does not save it
    worse = [(row(False, 0.2), row(True, 0.9))] * 16 + [(row(True, 0.9), row(True, 0.9))] * 24
    cells, pooled, _ = run(worse, pool=True)
    by = {c.name: c for c in cells}
    assert by["merge-ramp/success"].decision == "inferior" and by["merge-ramp/success"].via is None
    assert pooled[0].decision == "open"


def test_the_gate_report_prints_each_cells_p_values_against_the_level_it_was_decided_at():
    """At the last of four Pocock looks the gate tests at 0.0086, not at the full alpha: 5 wins and
    5 losses in 80 pairs (Δ 0, its 90% interval clear of the 0.10 margin) have a non-inferiority
    p of 0.017, so the cell stays open. The report must show that p and that level."""
    from orchestrator.gate import Cell, GateResult, Superiority, _update_cell, decide_look
    from orchestrator.gate_report import render_markdown
    from corevla.registry_api import GateVerdict
    from orchestrator.stats import pocock_spending

    def row(ok: bool) -> dict:
        return {"success": ok, "metrics": {"driving_score": 0.9 if ok else 0.4}}

    pairs = [(row(True), row(False))] * 5 + [(row(False), row(True))] * 5 + [(row(True), row(True))] * 70
    cell, sup = Cell("cut-in", "success", 0.10), Superiority(families=["cut-in"])
    _update_cell(cell, pairs, 0.05, 400)
    increment = pocock_spending(1.0, 0.05) - pocock_spending(0.75, 0.05)
    decide_look([cell], [], sup, increment, 4)
    assert cell.low > -0.10 and 0.0086 < cell.p_noninferior < 0.05  # clear at the full alpha, not at the look's
    assert cell.decision == "open" and cell.level == pytest.approx(increment) and sup.level == pytest.approx(increment)
    res = GateResult(verdict=GateVerdict.INCONCLUSIVE, candidate="v2", baseline="v1", suite=Suite(), cells=[cell],
                     superiority=sup, looks=[{"look": 4, "seeds": 80, "alpha_increment": increment}])
    text = render_markdown(res)
    assert f"| {cell.p_noninferior:.4f} | {cell.p_inferior:.4f} | {increment:.4f} | open | - |" in text
    assert f"4 (seeds < 80, level {increment:.4f})" in text and f"(level {increment:.4f})" in text
    assert f"p non-inferior {cell.p_noninferior:.4f}" in cell.describe()
    # the round's document in the viewer (corevla view --round) carries the p-value and its level,
    # and still reads a round report written before cells had a level
    from dataclasses import asdict

    from corevla.viz.rounds import round_markdown

    doc = {"number": 4, "state": {"verdict": "inconclusive"}, "gate": {"cells": [asdict(cell)]}}
    assert f"| {cell.p_noninferior:.4f} ({increment:.4f}) | open |" in round_markdown(doc)
    old = {k: v for k, v in asdict(cell).items() if k != "level"}
    assert f"| {cell.p_noninferior:.4f} | open |" in round_markdown({**doc, "gate": {"cells": [old]}})


def test_pooled_long_tail_cells_let_ties_on_one_family_pass_when_the_long_tail_as_a_whole_is_not_worse():
    """A family tied at 70% with 12 discordant pairs in 40 is not shown within 0.10 at a look's
    0.019 (p 0.14; within 0.20 it is, p 0.0189: Tango's ordering counts the wins); with ``gate.pool_long_tail`` (the loop's ``loop.gate_pool_long_tail``)
    the long tail pooled is, and the tied family is non-inferior via it. A long-tail family far
    worse still rejects on its own cell."""
    from orchestrator.gate import Cell, Superiority, _update_cell, _update_superiority, decide_look, pooled_cells

    scenarios = ScenarioSuite.default()
    families = ["highway-dense", "merge-ramp", "stalled-reveal", "cut-in"]
    pooled_on = TEN_POINTS.model_copy(update={"pool_long_tail": True})
    assert pooled_on.pool_long_tail and not Suite().gate.pool_long_tail
    names = [c.name for c in pooled_cells(families, scenarios, pooled_on, True, True)]
    assert names == ["nominal/success", "nominal/driving_score", "long-tail/success", "long-tail/driving_score"]
    assert [c.members for c in pooled_cells(families, scenarios, pooled_on, False, True)][0] == [
        "stalled-reveal", "cut-in"]

    def row(ok: bool) -> dict:
        return {"success": ok, "metrics": {"driving_score": 0.9 if ok else 0.4}}

    tied = ([(row(True), row(False))] * 6 + [(row(False), row(True))] * 6 + [(row(True), row(True))] * 22
            + [(row(False), row(False))] * 6)
    for margin, decision in ((0.10, "open"), (0.20, "non-inferior")):
        alone = Cell("stalled-reveal", "success", margin)
        _update_cell(alone, tied, 0.05, 400)
        decide_look([alone], [], Superiority(families=[]), 0.019, 2)
        assert alone.decision == decision, (margin, alone.p_noninferior)

    def run(stalled: list[tuple[dict, dict]]) -> tuple[list[Cell], Superiority]:
        pairs = {"highway-dense": [(row(True), row(True))] * 40, "merge-ramp": [(row(True), row(True))] * 40,
                 "stalled-reveal": stalled,
                 "cut-in": [(row(True), row(False))] * 20 + [(row(True), row(True))] * 10 + [(row(False), row(False))] * 10}
        cells = [Cell(f, m, 0.10) for f in families for m in ("success", "driving_score")]
        pooled = pooled_cells(families, scenarios, pooled_on, True, True)
        sup = Superiority(families=["stalled-reveal", "cut-in"])
        for c in cells:
            _update_cell(c, pairs[c.family], 0.05, 400)
        for c in pooled:
            _update_cell(c, [p for f in c.members for p in pairs[f]], 0.05, 400)
        _update_superiority(sup, pairs["stalled-reveal"] + pairs["cut-in"], 0.05, 400)
        decide_look(cells, pooled, sup, 0.019, 2)
        return cells, sup

    cells, sup = run(tied)
    by = {c.name: c for c in cells}
    assert sup.decided and all(c.decision == "non-inferior" for c in cells)
    assert by["stalled-reveal/success"].decision == "non-inferior" and by["stalled-reveal/success"].via == "long-tail/success"
    assert by["cut-in/success"].via is None  # shown on its own pairs
    worse = [(row(False), row(True))] * 20 + [(row(True), row(True))] * 20
    by = {c.name: c for c in run(worse)[0]}
    assert by["stalled-reveal/success"].decision == "inferior"
    cfg = load_config(None, ["loop.gate_pool_long_tail=true"])
    assert cfg.loop.gate_pool_long_tail and not load_config(None).loop.gate_pool_long_tail


def test_the_default_suite_file_holds_the_defaults():
    doc = yaml.safe_load((REPO / "configs" / "suite.yaml").read_text())
    assert doc == yaml.safe_load(dump_suite(Suite()))
    assert load_suite(REPO / "configs" / "suite.yaml", ScenarioSuite.default()) == Suite()


def test_a_bad_suite_is_refused_with_every_problem(tmp_path):
    bad = tmp_path / "suite.yaml"
    bad.write_text("families: [cut-in, cutin]\nseed_set: evaluation\ngate: {max_seeds: 5000, margins: {speed: 1}}\n")
    with pytest.raises(ConfigError) as info:
        load_suite(bad, ScenarioSuite.default())
    text = str(info.value)
    assert "seed_set" in text and "'collection', 'gate' or 'report'" in text
    assert "margins.speed: unknown key" in text and "success, driving_score" in text
    ok_set = tmp_path / "ok.yaml"
    ok_set.write_text("families: [cut-in, cutin]\ngate: {max_seeds: 5000}\n")
    with pytest.raises(ConfigError) as info:
        load_suite(ok_set, ScenarioSuite.default())
    assert "unknown scenario family 'cutin'" in str(info.value)
    assert "gate.max_seeds: 5000 seeds of family 'cut-in', its gate set has 1000" in str(info.value)


# -- real gates -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def champion(tmp_path_factory):
    """A workdir whose registry holds a small pre-stage clone (v1, champion) and a copy of it with
    its weights perturbed until it crashes often on highway-dense (v2): its output layer is pushed
    towards FASTER, a little more each try, so it rear-ends the traffic."""
    from corevla.config import CorevlaConfig
    from corevla.episode.rollout import run_episode
    from corevla.policy.builtin import NetworkPolicy
    from learner.pretrain import run_pretrain

    wd = tmp_path_factory.mktemp("gate")
    cfg = load_config(None, [f"run.workdir={wd}", *SMALL])
    with RegistryStore(cfg.registry.store_root(wd)) as store:
        run_pretrain(cfg, store, episodes=6)
        net, rec = load_policy(store, "@champion")
        fam = ScenarioSuite.default().get("highway-dense")
        from corevla.policy.builtin import FASTER

        for scale in (2.0, 4.0, 8.0, 16.0):
            state = {k: v.clone() for k, v in net.state_dict().items()}
            state["head.2.bias"][FASTER] += scale
            bad = build_policy(net.spec)
            bad.load_state_dict(state)
            policy = NetworkPolicy(bad, "perturbed", "perturbed")
            fails = sum(not run_episode(fam, s, policy, CorevlaConfig().detectors).success for s in fam.seeds.gate[:6])
            if fails >= 4:
                break
        assert fails >= 4, "perturbing the clone did not make it crash"
        v2 = store.publish(weights_bytes(bad), rec.spec, VersionDraft(producer="import", parents=[rec.label],
                                                                       tags={"perturbed": f"{scale:g}"}))
    return {"workdir": wd, "v1": rec.label, "v2": v2.label}


# the paired design (no census) at the ten-point margins these tests were measured with
PAIRED = {"census": {"seeds": 0}, "nominal_margins": None, "nominal_reject_margins": None,
          "margins": {"success": 0.1, "driving_score": 0.1}}
SMALL_SUITE = {"families": ["highway-dense"], "gate": {"look_seeds": 10, "max_seeds": 30, **PAIRED}}
ONE_LOOK_SUITE = {"families": ["highway-dense"], "gate": {"look_seeds": 10, "max_seeds": 10, **PAIRED}}


FLOOR_SUITE = {"families": ["highway-dense"], "gate": {"look_seeds": 10, "max_seeds": 30, "nominal_floor": 0.99,
                                                      "floor_seeds": 300, **PAIRED}}
SUITE_FILES = {id(SMALL_SUITE): "small-suite.yaml", id(ONE_LOOK_SUITE): "one-look-suite.yaml",
               id(FLOOR_SUITE): "floor-suite.yaml"}


def _gate(cli, wd, *args, timeout=600, env=None, doc: dict = SMALL_SUITE):
    suite = Path(wd) / SUITE_FILES[id(doc)]
    if not suite.exists():
        suite.write_text(yaml.safe_dump(doc))
    return cli("gate", "--workdir", wd, "--suite", suite, *FAST, *args, timeout=timeout, env=env)


def test_a_clearly_worse_candidate_is_rejected_and_the_champion_against_itself_is_not(cli, champion, tmp_path):
    wd = champion["workdir"]
    rep, junit = tmp_path / "rep", tmp_path / "out" / "gate.xml"
    summary = tmp_path / "step-summary.md"
    worse = _gate(cli, wd, "--candidate", champion["v2"], "--report", rep, "--junit", junit, "--json",
                  env={"GITHUB_STEP_SUMMARY": str(summary)})
    assert worse.returncode == ExitCode.FAILED, worse.stderr
    doc = json.loads(worse.stdout)
    assert doc["verdict"] == "reject" and any("highway-dense" in r for r in doc["reasons"])
    assert "highway-dense" in (rep / "gate.md").read_text() and json.loads((rep / "gate.json").read_text())["verdict"] == "reject"
    assert "![" in (rep / "gate.md").read_text() and "](gate.png)" in (rep / "gate.md").read_text()
    assert "detects (80%)" in (rep / "gate.md").read_text()  # what each cell's rejection test could see
    assert all(c["mde"] > c["margin"] and 0 < c["mde_level"] < 0.05 for c in doc["cells"])
    with Image.open(rep / "gate.png") as im:  # the forest plot: each cell's effect and interval
        im.verify()
        assert im.format == "PNG" and im.size[0] > 300
    cases = ET.parse(junit).getroot().find("testsuite[@name='corevla-gate']").findall("testcase")
    assert sorted((c.get("classname"), c.get("name")) for c in cases) == [
        ("gate.highway-dense", "driving_score"), ("gate.highway-dense", "success")]
    failed = [c for c in cases if c.find("failure") is not None]
    assert failed and all("Δ" in c.find("failure").get("message") for c in failed)  # the effect and its interval
    assert "REJECT" in summary.read_text()
    with RegistryStore(Path(wd) / "registry") as store:  # the verdict is on the candidate, champion unmoved
        assert store.resolve(champion["v2"]).gate.verdict == "reject"
        assert store.resolve("@champion").label == champion["v1"]
    assert doc["seeds"]["set"] == "gate" and doc["seeds"]["offset"] == 0 and doc["seeds"]["wrapped"] == []
    same = _gate(cli, wd, "--candidate", "@champion", "--json", "--seed-offset", "995", "--report", tmp_path / "same",
                 doc=ONE_LOOK_SUITE)  # a tie: it drives the budget
    assert same.returncode == ExitCode.GATE_INCONCLUSIVE, same.stderr  # never rejected, never promoted
    doc = json.loads(same.stdout)
    assert doc["verdict"] == "inconclusive"
    # seeds 995–1004 of a set of 1,000: the report says which were driven, and that some were reused
    assert doc["seeds"] == {"set": "gate", "offset": 995, "families": {"highway-dense": 10}, "wrapped": ["highway-dense"]}
    assert "from index 995 on" in (tmp_path / "same" / "gate.md").read_text()
    assert "seeds were reused" in (tmp_path / "same" / "gate.md").read_text()


@pytest.mark.slow  # one of the longest of the suite (1-3 min): run with -m slow
def test_better_on_its_families_but_worse_on_another_is_rejected_naming_that_family(cli, tmp_path):
    """`random` beats `constant` on sudden-obstacle (its "takeover family") and loses on highway-dense."""
    suite = tmp_path / "suite.yaml"
    suite.write_text(yaml.safe_dump({"families": ["sudden-obstacle", "highway-dense"],
                                     "gate": {"targets": ["sudden-obstacle"], "look_seeds": 20, "max_seeds": 40}}))
    r = cli("gate", "--candidate", "random", "--baseline", "constant", "--suite", suite, "--json",
            "--workdir", tmp_path, *FAST, timeout=600)
    assert r.returncode == ExitCode.FAILED, r.stderr
    doc = json.loads(r.stdout)
    inferior = [c for c in doc["cells"] if c["decision"] == "inferior"]
    assert inferior and {c["family"] for c in inferior} == {"highway-dense"}
    assert all("highway-dense" in reason for reason in doc["reasons"])


def test_promote_moves_champion_only_through_the_gate(cli, champion, tmp_path):
    import shutil

    wd = tmp_path / "wd"
    shutil.copytree(Path(champion["workdir"]) / "registry", wd / "registry")
    with RegistryStore(wd / "registry") as store:  # the perturbed copy is the champion now
        store.set_alias("champion", champion["v2"], expect=champion["v1"], force=True, why="test")
    # better than the champion and no worse, but not shown at a 0.99 nominal floor: held back
    rep, junit = tmp_path / "floor", tmp_path / "floor.xml"
    held = _gate(cli, wd, "--candidate", champion["v1"], "--promote", "--json", "--report", rep, "--junit", junit,
                 doc=FLOOR_SUITE)
    assert held.returncode == ExitCode.GATE_INCONCLUSIVE, held.stderr + held.stdout
    doc = json.loads(held.stdout)
    floor = doc["floor"]
    assert doc["verdict"] == "inconclusive" and doc["promoted"] is None
    assert all(c["decision"] == "non-inferior" for c in doc["cells"]) and doc["superiority"]["decided"]
    assert floor["tested"] and not floor["shown"] and floor["allowed"] == 0 and floor["n"] - floor["successes"] >= 1
    assert floor["stopped_early"] and floor["n"] < 300  # it stopped once the floor could not be shown
    assert floor["p"] > 0.05 and floor["families"] == ["highway-dense"] and floor["failed"]
    assert any("not shown at the nominal floor 0.99" in r for r in doc["reasons"])
    assert "Nominal floor: not shown" in (rep / "gate.md").read_text()
    case = ET.parse(junit).getroot().find("testsuite[@name='corevla-gate-promotion']/testcase[@name='nominal-floor']")
    assert case.find("failure") is not None and "0.99" in case.find("failure").get("message")
    with RegistryStore(wd / "registry") as store:
        assert store.resolve("@champion").label == champion["v2"]  # unmoved
    # better than the champion, but not shown within gate.root_margin of a root it must not drift from
    drift = _gate(cli, wd, "--candidate", champion["v1"], "--root", "idm", "--json", "--report", tmp_path / "drift",
                  "--junit", tmp_path / "drift.xml")
    assert drift.returncode == ExitCode.GATE_INCONCLUSIVE, drift.stderr + drift.stdout
    doc = json.loads(drift.stdout)
    assert doc["root"] == "idm" and [c["decision"] for c in doc["drift"]] == ["open", "open"]
    assert all(c["decision"] == "non-inferior" for c in doc["cells"]) and doc["superiority"]["decided"]
    assert [c["n"] for c in doc["drift"]] == [30, 30]  # the root drove every nominal seed of the budget
    assert doc["episodes"] == sum(x["episodes"] for x in doc["looks"]) < 3 * 30  # the pairs stopped once decided
    assert any("within 0.1 of the lineage's root idm" in r for r in doc["reasons"])
    assert "against the root idm" in (tmp_path / "drift" / "gate.md").read_text()
    case = ET.parse(tmp_path / "drift.xml").getroot().find(
        "testsuite[@name='corevla-gate-promotion']/testcase[@name='within-root-margin']")
    assert case is not None and case.find("failure") is not None
    # v1 is the root of v2's lineage: against the root it is itself, nothing to bound
    r = _gate(cli, wd, "--candidate", champion["v1"], "--promote", "--json")
    assert r.returncode == 0, r.stderr + r.stdout
    assert json.loads(r.stdout)["drift"] == []
    doc = json.loads(r.stdout)
    assert doc["verdict"] == "promote" and doc["promoted"].endswith(f"{champion['v2']} → {champion['v1']}")
    with RegistryStore(wd / "registry") as store:
        assert store.resolve("@champion").label == champion["v1"]
        last = store.alias_history("champion")[-1]
        assert last.via_promotion and not last.forced and last.by == "corevla gate"
        assert store.resolve(champion["v1"]).gate.verdict == "promote"


def test_the_nominal_floor_is_driven_once_the_rest_of_the_promotion_holds(cli, tmp_path):
    """`idm` against `random` on highway-dense: better and no worse after one look of 10 pairs; the
    floor of 0.9 then needs 29 episodes with none failed, and idm passes its first 30 seeds there."""
    suite = tmp_path / "suite.yaml"
    suite.write_text(yaml.safe_dump({"families": ["highway-dense"], "gate": {
        "look_seeds": 10, "max_seeds": 10, "nominal_floor": 0.9, "floor_seeds": 30, **PAIRED}}))
    r = cli("gate", "--candidate", "idm", "--baseline", "random", "--suite", suite, "--json", "--workdir", tmp_path,
            "--junit", tmp_path / "gate.xml", *FAST, timeout=600)
    assert r.returncode == ExitCode.OK, r.stderr + r.stdout
    doc = json.loads(r.stdout)
    floor = doc["floor"]
    assert doc["verdict"] == "promote" and floor["shown"] and floor["tested"] and not floor["stopped_early"]
    assert floor["n"] == floor["successes"] == 30 and floor["episodes"] == 20  # the pairs' 10 count, not driven again
    assert floor["p"] == pytest.approx(0.9 ** 30) and floor["allowed"] == 0
    assert doc["episodes"] == 2 * 10 + 20 and any("nominal floor 0.9: 30/30" in x for x in doc["reasons"])
    case = ET.parse(tmp_path / "gate.xml").getroot().find(
        "testsuite[@name='corevla-gate-promotion']/testcase[@name='nominal-floor']")
    assert case is not None and case.find("failure") is None and case.find("skipped") is None


def test_bad_input_is_refused_before_any_episode(cli, champion, tmp_path):
    wd = champion["workdir"]
    unknown = _gate(cli, wd, "--candidate", "v9")
    assert unknown.returncode == 2 and "unknown reference 'policy@v9'" in squash(unknown.stderr)
    family = _gate(cli, wd, "--candidate", champion["v2"], "--family", "nowhere")
    assert family.returncode == 2 and "unknown scenario family 'nowhere'" in squash(family.stderr)
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    report = _gate(cli, wd, "--candidate", champion["v2"], "--report", blocked / "sub")
    assert report.returncode == 2 and "--report" in report.stderr and "cannot be written" in squash(report.stderr)
    with RegistryStore(Path(wd) / "registry") as store:
        three = PolicySpec(frames=3)
        v3 = store.publish(weights_bytes(build_policy(three, seed=0)), three.model_dump(mode="json"),
                           VersionDraft(producer="import"))
    spec = _gate(cli, wd, "--candidate", v3.label)
    assert spec.returncode == 2 and "would not be comparable" in squash(spec.stderr)
    for r in (unknown, family, report, spec):
        assert "look 1" not in r.stderr and "Traceback" not in r.stderr  # refused before any episode


def test_bench_scores_a_policy_per_family_with_intervals(cli, tmp_path):
    r = cli("bench", "idm", "--family", "highway-dense", "--family", "hard-brake", "--seeds", "4", "--json",
            *FAST, timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["episodes"] == 8 and set(doc["table"]) == {"highway-dense", "hard-brake", "overall"}
    hd = doc["table"]["highway-dense"]
    assert hd["episodes"] == 4 and 0 <= hd["success"]["low"] <= hd["success"]["rate"] <= hd["success"]["high"] <= 1
    for key in ("driving_score", "route_completion", "efficiency", "comfort", "min_ttc"):
        row = hd[key]
        assert row["low"] <= row["mean"] <= row["high"] or math.isnan(row["mean"]), key
    assert doc["table"]["overall"]["episodes"] == 8
    bad = cli("bench", "nothing-like-this", "--workdir", tmp_path, *FAST)
    assert bad.returncode == 2 and "nothing-like-this" in squash(bad.stderr) and "no registry" in squash(bad.stderr)


def test_the_target_families_come_from_the_candidates_takeovers(tmp_path):
    """`better on the families this round's takeovers came from`: read from the version's lineage."""
    from orchestrator.bench import resolve_policy
    from orchestrator.gate import target_families

    scenarios = ScenarioSuite.default()
    spec = PolicySpec()
    with RegistryStore(tmp_path / "registry") as store:
        rec = store.publish(weights_bytes(build_policy(spec, seed=0)), spec.model_dump(mode="json"), VersionDraft(
            producer="learner", data_manifest={"takeovers": [{"id": "a", "family": "cut-in"},
                                                             {"id": "b", "family": "jam-tail"}]}))
        cand = resolve_policy(rec.label, store)
    suite = Suite.model_validate({"families": ["highway-dense", "cut-in", "jam-tail"]})
    assert target_families(cand, suite, scenarios) == ["cut-in", "jam-tail"]
    only = Suite.model_validate({"families": ["highway-dense"]})  # none of them gated: every family
    assert target_families(cand, only, scenarios) == ["highway-dense"]
    told = Suite.model_validate({"families": ["highway-dense", "cut-in"], "gate": {"targets": ["highway-dense"]}})
    assert target_families(cand, told, scenarios) == ["highway-dense"]


def test_a_candidate_that_forgets_its_lineages_fixes_is_rejected_on_the_bank(cli, champion, tmp_path):
    """A first gate of the perturbed v2 against v1 puts every episode v2 failed into the bank, with
    v1's outcome on it. A second gate, on fresh seeds, drives v2 on those cases first: it fails the
    ones v1 passes again (it has forgotten the fixes), so the gate rejects on the bank alone, naming
    the family and the cases, before any random seed."""
    import shutil

    from takeover.queue_store import QueueStore

    wd = tmp_path / "wd"
    shutil.copytree(Path(champion["workdir"]) / "registry", wd / "registry")
    QueueStore(wd / "queue" / "queue.db").close()  # a workdir with a queue: the gate keeps its bank there
    first = _gate(cli, wd, "--candidate", champion["v2"], "--baseline", champion["v1"], "--json", doc=ONE_LOOK_SUITE)
    assert first.returncode == ExitCode.FAILED, first.stderr
    assert json.loads(first.stdout)["bank"] == []  # the bank was empty
    with QueueStore(wd / "queue" / "queue.db") as q:
        cases = q.bank_cases("highway-dense")
    kept = [c.seed for c in cases if champion["v1"] in c.passed_by]
    assert cases and all(champion["v2"] in c.failed_by for c in cases) and kept
    again = _gate(cli, wd, "--candidate", champion["v2"], "--baseline", champion["v1"], "--json", "--seed-offset", "10",
                  "--report", tmp_path / "rep", "--junit", tmp_path / "gate.xml", doc=ONE_LOOK_SUITE)
    assert again.returncode == ExitCode.FAILED, again.stderr
    doc = json.loads(again.stdout)
    (cell,) = doc["bank"]
    assert cell["family"] == "highway-dense" and cell["decision"] == "forgets" and cell["kept"] == len(kept)
    assert sorted(cell["forgot"]) == sorted(kept) and cell["p"] <= 0.05 * 0.25
    assert doc["episodes"] == len(cases) and [x["look"] for x in doc["looks"]] == [0]  # the bank alone decided
    reason = next(r for r in doc["reasons"] if r.startswith("forgets fixes"))
    assert "highway-dense bank" in reason and str(kept[0]) in reason
    assert "Regression bank" in (tmp_path / "rep" / "gate.md").read_text()
    case = ET.parse(tmp_path / "gate.xml").getroot().find("testsuite[@name='corevla-gate-bank']/testcase")
    assert case.get("classname") == "gate.highway-dense" and case.find("failure") is not None
    quiet = _gate(cli, wd, "--candidate", champion["v2"], "--baseline", champion["v1"], "--json", "--no-bank",
                  doc=ONE_LOOK_SUITE)
    assert json.loads(quiet.stdout)["bank"] == []

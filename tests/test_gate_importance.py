"""The census design in real gates through the CLI, beside those of tests/test_gate_census.py (a
file of their own, so that the test runner can run the two on different workers): importance
sampling of the sampled stratum where it is told to, and bank cases on census seeds driven once."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml


CENSUS_SEEDS = 20


@pytest.fixture
def suite_file(tmp_path) -> Path:
    path = tmp_path / "suite.yaml"
    path.write_text(yaml.safe_dump({
        "name": "census", "seed_set": "gate", "families": ["highway-dense", "merge-ramp"],
        "gate": {"margins": {"success": 0.05, "driving_score": 0.05}, "look_seeds": 10, "max_seeds": 20,
                 "census": {"seeds": CENSUS_SEEDS, "sample_seeds": 20}}}))
    return path


def test_a_real_gate_draws_its_census_by_importance_where_told_and_keeps_the_design_with_the_census(cli, tmp_path):
    suite = tmp_path / "suite.yaml"
    suite.write_text(yaml.safe_dump({
        "name": "importance", "seed_set": "gate", "families": ["highway-dense", "merge-ramp"],
        "gate": {"margins": {"success": 0.05, "driving_score": 0.05}, "look_seeds": 10, "max_seeds": 20,
                 "census": {"seeds": CENSUS_SEEDS, "sample_seeds": 20,
                            "importance": {"min_gain": 0.0, "min_ess": 0.05, "min_failures": 4}}}}))
    wd = tmp_path / "w"
    # the constant policy fails often: a census with failures to fit on; idm, the candidate, is no worse
    r = cli("gate", "--candidate", "idm", "--baseline", "constant", "--suite", str(suite), "--no-bank",
            "--report", str(tmp_path / "r"), "--workdir", str(wd), "--set", "learner.processes=2")
    assert r.returncode in (0, 12), r.stdout + r.stderr
    doc = json.loads((tmp_path / "r" / "gate.json").read_text())
    used = {f: d["importance"] for f, d in doc["census"].items()}
    assert any(u["used"] for u in used.values()), used
    assert all(u["fitted_on"] >= 4 and u["ess_fraction"] > 0 for u in used.values() if u["used"])
    assert all(c["decision"] != "inferior" for c in doc["cells"])
    assert "importance-sampled" in (tmp_path / "r" / "gate.md").read_text()
    assert len(list((wd / "census").glob("*.importance"))) == 2  # fitted once, kept beside the censuses


def test_bank_cases_on_census_seeds_are_not_driven_twice(cli, suite_file, tmp_path):
    """The bank holds what a gate's census failed; the next gate drives the candidate on those
    cases first, and its census look takes those rows instead of driving the seeds again."""
    from takeover.queue_store import QueueStore

    wd = tmp_path / "w"
    QueueStore(wd / "queue" / "queue.db").close()  # a workdir with a queue: the gate keeps its bank there

    def gate(name: str) -> dict:
        r = cli("gate", "--candidate", "idm", "--baseline", "constant", "--suite", str(suite_file),
                "--report", str(tmp_path / name), "--workdir", str(wd), "--set", "learner.processes=2")
        assert r.returncode in (0, 12), r.stdout + r.stderr
        return json.loads((tmp_path / name / "gate.json").read_text())

    first, second = gate("r1"), gate("r2")
    with QueueStore(wd / "queue" / "queue.db") as q:
        cases = {f: {c.seed for c in q.bank_cases(f)} for f in ("highway-dense", "merge-ramp")}
    looks = [{x["look"]: x for x in doc["looks"] if not x.get("bank") and not x.get("census")} for doc in (first, second)]
    assert not [x for x in first["looks"] if x.get("bank")]  # the bank was empty
    bank_look = [x for x in second["looks"] if x.get("bank")]
    assert bank_look and bank_look[0]["episodes"] > 0
    seeds = {f: set(list(ScenarioSuiteSeeds(f))[:CENSUS_SEEDS]) for f in cases}
    on_census = sum(len(cases[f] & seeds[f]) for f in cases)
    assert on_census > 0  # constant's census failures are bank cases
    # the same strata, draws and decisions (same census, same offset): every bank case is a seed the
    # first gate's candidate drove, so the looks drive exactly that many fewer
    assert sorted(looks[1]) == sorted(looks[0])
    assert sum(x["episodes"] for x in looks[1].values()) == sum(x["episodes"] for x in looks[0].values()) - on_census


def ScenarioSuiteSeeds(family: str):
    from corevla.scenarios.suite import ScenarioSuite

    return ScenarioSuite.default().get(family).seeds.gate

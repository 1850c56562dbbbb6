"""The run configuration: defaults, overrides, all-at-once error reports, frozen models."""

from __future__ import annotations

from pathlib import Path

import pydantic
import pytest
import yaml

from corevla.config import CorevlaConfig, dump_config, load_config
from corevla.errors import ConfigError, CorevlaError
from corevla.scenarios.suite import ScenarioSuite
from corevla.transport import concrete_endpoints

REPO = Path(__file__).resolve().parents[1]


def problems_of(*sets: str, path=None, workdir=None) -> list[str]:
    with pytest.raises(ConfigError) as info:
        load_config(path, list(sets), workdir)
    err = info.value
    assert isinstance(err, CorevlaError) and err.exit_code == 2
    assert f"({len(err.problems)} problem(s))" in str(err)
    for p in err.problems:
        assert p in str(err)
    return err.problems


def test_default_yaml_equals_the_model_defaults():
    text = (REPO / "configs" / "default.yaml").read_text()
    assert text.lstrip().startswith("#")
    assert yaml.safe_load(text) == CorevlaConfig().model_dump(mode="json")
    # And the file is what dump_config writes, apart from the comment.
    body = "".join(line for line in text.splitlines(keepends=True) if not line.startswith("#"))
    assert body == dump_config(CorevlaConfig())


def test_loading_the_default_file_gives_the_defaults():
    assert load_config(REPO / "configs" / "default.yaml") == CorevlaConfig()
    assert load_config(None) == CorevlaConfig()


def test_set_overrides_are_typed():
    cfg = load_config(None, ["actor.count=3", "detectors.near_miss.ttc=1.5", "actor.record=false",
                             "zenoh.listen=[tcp/127.0.0.1:7999]", "scenarios.mix={cut-in: 2, hard-brake: 0.5}",
                             "actor.max_steps=10", "run.name=my-run"])
    assert cfg.actor.count == 3 and cfg.detectors.near_miss.ttc == 1.5 and cfg.actor.record is False
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:7999"]
    assert cfg.scenarios.mix == {"cut-in": 2.0, "hard-brake": 0.5}
    assert cfg.actor.max_steps == 10 and cfg.run.name == "my-run"
    # Untouched values keep their defaults.
    assert cfg.detectors.deadlock == CorevlaConfig().detectors.deadlock


def test_several_bad_values_are_reported_at_once():
    bad = {"actor.count=0": "actor.count", "detectors.near_miss.ttc=-1": "detectors.near_miss.ttc",
           "run.name=Bad Name!": "run.name", "actor.seed_set=train": "actor.seed_set",
           "detectors.deadlock.speed=fast": "detectors.deadlock.speed"}
    problems = problems_of(*bad)
    assert len(problems) == len(bad), problems
    joined = "\n".join(problems)
    for item, loc in bad.items():
        value = item.partition("=")[2]
        assert any(p.startswith(loc + ":") and repr(yaml.safe_load(value)) in p for p in problems), (item, joined)


def test_unknown_key_names_the_allowed_keys():
    (p,) = problems_of("actor.cnt=3")
    assert p.startswith("actor.cnt: unknown key")
    for key in CorevlaConfig.model_fields["actor"].annotation.model_fields:
        assert key in p
    (p,) = problems_of("nope=1")
    for key in ("run", "zenoh", "scenarios", "detectors", "actor"):
        assert key in p
    (p,) = problems_of("detectors.near_miss.distance=3")
    assert "ttc" in p and "gap" in p and "enabled" in p


def test_unknown_family_in_mix_is_reported():
    (p,) = problems_of("scenarios.mix={no-such-family: 1.0, cut-in: 1.0}")
    assert "scenarios.mix.no-such-family" in p and "unknown scenario family" in p
    for name in ScenarioSuite.default().names():
        assert name in p


def test_bad_mix_weights_and_policy_are_reported_together():
    problems = problems_of("scenarios.mix={cut-in: -1.0, nope: 0.5}", "actor.policy=no/such/checkpoint")
    joined = "\n".join(problems)
    assert "scenarios.mix.cut-in: weight -1.0 is negative" in joined
    assert "scenarios.mix.nope: unknown scenario family" in joined
    assert "actor.policy: 'no/such/checkpoint'" in joined and "idm, constant, random" in joined
    assert "scenarios.mix: weights sum to -0.5" in joined
    assert len(problems) == 4
    (p,) = problems_of("scenarios.mix={cut-in: 0.0}")
    assert "weights sum to 0" in p


def test_malformed_set_items_are_reported_with_the_others():
    problems = problems_of("actor.count", "actor.episodes=[1, 2", "actor.count=0")
    assert len(problems) == 3
    assert "--set 'actor.count': expected KEY.PATH=VALUE" in problems[0]
    assert "not valid YAML" in problems[1]
    assert problems[2].startswith("actor.count:")


def test_type_errors_and_unknown_families_are_reported_together():
    problems = problems_of("actor.count=0", "scenarios.mix={no-such-family: 1.0}")
    assert any(p.startswith("actor.count:") for p in problems)
    assert any("no-such-family" in p for p in problems)


def test_workdir_override(tmp_path):
    assert load_config(None).run.workdir == Path("corevla-work")
    cfg = load_config(None, [], workdir=tmp_path / "wd")
    assert cfg.run.workdir == tmp_path / "wd"
    # --workdir wins over the file and over --set.
    conf = tmp_path / "c.yaml"
    conf.write_text("run:\n  workdir: from-file\n")
    assert load_config(conf).run.workdir == Path("from-file")
    assert load_config(conf, ["run.workdir=from-set"]).run.workdir == Path("from-set")
    assert load_config(conf, ["run.workdir=from-set"], workdir=tmp_path / "x").run.workdir == tmp_path / "x"
    assert CorevlaConfig().with_workdir(None) == CorevlaConfig()


def test_yaml_file_and_overrides_combine(tmp_path):
    conf = tmp_path / "c.yaml"
    conf.write_text("actor:\n  count: 5\n  policy: constant\ndetectors:\n  deadlock:\n    duration: 4\n")
    cfg = load_config(conf, ["actor.count=6"])
    assert (cfg.actor.count, cfg.actor.policy, cfg.detectors.deadlock.duration) == (6, "constant", 4.0)


def test_bad_config_files(tmp_path):
    (p,) = problems_of(path=tmp_path / "missing.yaml")
    assert "cannot read" in p
    broken = tmp_path / "broken.yaml"
    broken.write_text("actor: [unclosed\n")
    (p,) = problems_of(path=broken)
    assert "not valid YAML" in p
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("42\n")
    (p,) = problems_of(path=scalar)
    assert "expected a mapping" in p
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text("actor:\n  count: many\n  colour: red\n")
    problems = problems_of(path=wrong)
    assert len(problems) == 2 and any("'many'" in p for p in problems) and any("colour" in p for p in problems)


def test_config_objects_are_frozen():
    cfg = load_config(None, ["actor.count=3"])
    with pytest.raises(pydantic.ValidationError, match="frozen"):
        cfg.actor.count = 4
    with pytest.raises(pydantic.ValidationError, match="frozen"):
        cfg.run = cfg.run
    with pytest.raises(pydantic.ValidationError, match="frozen"):
        cfg.detectors.near_miss.ttc = 0.1
    assert cfg.actor.count == 3
    # Copies are the way to change a value; the original stays as it was.
    other = cfg.with_workdir("elsewhere")
    assert other.run.workdir == Path("elsewhere") and cfg.run.workdir == Path("corevla-work")
    assert hash(cfg.detectors) == hash(CorevlaConfig().detectors)


# -- zenoh endpoints ------------------------------------------------------------------------------
def test_port_zero_endpoints_get_a_free_port():
    (ep,) = concrete_endpoints(["tcp/127.0.0.1:0"])
    host, _, port = ep.rpartition(":")
    assert host == "tcp/127.0.0.1" and int(port) > 0
    assert concrete_endpoints(["tcp/127.0.0.1:7447"]) == ["tcp/127.0.0.1:7447"]
    for bad in ("127.0.0.1:7447", "tcp/127.0.0.1", "tcp/:7447", "tcp/127.0.0.1:http"):
        with pytest.raises(ConfigError, match="PROTO/HOST:PORT"):
            concrete_endpoints([bad])


def _ipv6_loopback() -> bool:
    import socket

    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_STREAM) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.skipif(not _ipv6_loopback(), reason="no IPv6 loopback on this machine")
def test_ipv6_port_zero_endpoint_gets_a_free_port():
    (ep,) = concrete_endpoints(["tcp/[::1]:0"])
    assert ep.startswith("tcp/[::1]:") and int(ep.rpartition(":")[2]) > 0

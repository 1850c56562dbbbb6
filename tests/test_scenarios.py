"""The scenario suite: families, seed sets, determinism, user families, line of sight, braking."""

from __future__ import annotations

import hashlib
import textwrap

import numpy as np
import pytest

from corevla.episode.rollout import run_episode
from corevla.config import load_config
from corevla.errors import ConfigError, CorevlaError, NotFoundError
from corevla.policy.builtin import SLOWER, make_policy
from corevla.replay import state_bytes, verify
from corevla.scenarios import ACTIONS
from corevla.scenarios.suite import BUILTIN_FAMILIES, FamilyKind, ScenarioSuite, SeedSets
from corevla.scenarios.vehicles import StalledVehicle


def digest0(env) -> str:
    return hashlib.sha256(state_bytes(env)).hexdigest()


# -- the suite --------------------------------------------------------------------------------
def test_default_suite_has_nominal_and_long_tail_families(suite):
    nominal = suite.by_kind(FamilyKind.NOMINAL)
    long_tail = suite.by_kind(FamilyKind.LONG_TAIL)
    assert len(nominal) >= 2
    assert len(long_tail) >= 6
    assert len(suite.names()) == len(set(suite.names())) == len(nominal) + len(long_tail)
    for fam in suite:
        d = fam.describe()
        assert d["name"] == fam.name and d["kind"] in ("nominal", "long-tail")
        assert d["description"] and d["success"]
        assert d["env_id"] == f"corevla/{fam.name}-v0"


def test_seed_sets_are_disjoint_for_every_family(suite):
    for fam in suite:
        s = fam.seeds
        col, gate, rep = set(s.collection), set(s.gate), set(s.report)
        assert col and gate and rep
        assert not col & gate, fam.name
        assert not col & rep, fam.name
        assert not gate & rep, fam.name
        assert s.sizes() == {"collection": len(col), "gate": len(gate), "report": len(rep)}
        assert s.of("gate") == s.gate
    with pytest.raises(ValueError, match="collection, gate or report"):
        SeedSets().of("train")


def test_overlapping_seed_sets_are_refused():
    with pytest.raises(ConfigError, match="overlap"):
        SeedSets(collection=range(0, 100), gate=range(50, 150), report=range(1000, 1100))
    with pytest.raises(ConfigError, match="overlap"):
        SeedSets(collection=range(0, 100), gate=range(200, 300), report=range(99, 101))


def test_same_seed_same_config_and_initial_state_in_fresh_envs(suite):
    for fam in suite:
        seed = fam.seeds.gate[3]
        assert fam.env_config(seed) == fam.env_config(seed)
        env_a, obs_a = fam.make_env(seed)
        env_b, obs_b = fam.make_env(seed)
        try:
            assert env_a is not env_b
            assert digest0(env_a) == digest0(env_b), fam.name
            np.testing.assert_array_equal(obs_a, obs_b)
        finally:
            env_a.close()
            env_b.close()


def test_different_seeds_give_different_instances(suite):
    for fam in suite:
        a, b = fam.seeds.gate[0], fam.seeds.gate[1]
        assert fam.env_config(a) != fam.env_config(b), fam.name
        env_a, _ = fam.make_env(a)
        env_b, _ = fam.make_env(b)
        try:
            assert digest0(env_a) != digest0(env_b), fam.name
        finally:
            env_a.close()
            env_b.close()


def test_env_config_holds_the_drawn_scenario(suite):
    fam = suite.get("cut-in")
    cfg = fam.env_config(7)
    drawn = fam.env_type().sample_scenario(fam._rng(7))
    for key, value in drawn["scenario"].items():
        assert cfg["scenario"][key] == value
    assert cfg["ego"]["speed"] == drawn["ego"]["speed"]
    env, _ = fam.make_env(7)
    try:
        assert env.config["scenario"] == cfg["scenario"]
        assert env.vehicle.speed == pytest.approx(cfg["ego"]["speed"])
    finally:
        env.close()


def test_unknown_family_lists_the_known_ones(suite):
    with pytest.raises(NotFoundError) as info:
        suite.get("no-such-family")
    err = info.value
    assert isinstance(err, CorevlaError) and isinstance(err, KeyError)
    msg = str(err)
    assert "no-such-family" in msg
    for name in suite.names():
        assert name in msg
    with pytest.raises(NotFoundError, match="Did you mean cut-in"):
        suite.get("cut-inn")


# -- user families ----------------------------------------------------------------------------
_USER_FAMILY = '''
from corevla.scenarios.base import CorevlaEnv
from corevla.scenarios.suite import FamilyKind, ScenarioFamily
from corevla.scenarios.vehicles import StalledVehicle


class QuietRoadEnv(CorevlaEnv):
    """A short two-lane road with light traffic and a stalled car far ahead in lane 1."""

    @classmethod
    def default_config(cls):
        config = super().default_config()
        config.update(lanes_count=2, duration=6.0, route_length=1000.0)
        config["ego"] = dict(config["ego"], lane=0, speed=20.0)
        config["traffic"] = dict(config["traffic"], count=3)
        return config

    @classmethod
    def sample_scenario(cls, rng):
        return {"scenario": {"stall_at": round(float(rng.uniform(200.0, 300.0)), 3)}}

    def _create_hazards(self):
        x = float(self.vehicle.position[0]) + float(self.config["scenario"]["stall_at"])
        self.add(StalledVehicle(self.road, self.lane(1).position(x, 0.0), 0.0, 0.0))


FAMILY = ScenarioFamily("{name}", FamilyKind.LONG_TAIL, "a user family", "drive on", QuietRoadEnv)


def make_family():
    return FAMILY
'''


def _write_user_family(tmp_path, monkeypatch, module: str, name: str) -> None:
    (tmp_path / f"{module}.py").write_text(textwrap.dedent(_USER_FAMILY.replace("{name}", name)))
    monkeypatch.syspath_prepend(str(tmp_path))


def test_user_family_from_import_path_joins_the_suite_and_runs(tmp_path, monkeypatch):
    _write_user_family(tmp_path, monkeypatch, "corevla_user_fam_a", "quiet-road-a")
    ref = "corevla_user_fam_a:FAMILY"
    cfg = load_config(None, [f"scenarios.extra=[{ref}]", "scenarios.mix={quiet-road-a: 1.0, cut-in: 1.0}"])
    assert cfg.scenarios.extra == [ref]
    suite = ScenarioSuite.default(cfg.scenarios.extra)
    assert "quiet-road-a" in suite.names()
    assert len(suite.names()) == len(ScenarioSuite.default().names()) + 1
    fam = suite.get("quiet-road-a")
    assert fam.source == ref and fam.kind is FamilyKind.LONG_TAIL
    res = run_episode(fam, fam.seeds.collection[5], make_policy("idm"), cfg.detectors)
    assert res.steps == 12  # 6 s at 2 Hz, nothing ends it earlier
    assert res.replay_key.family == "quiet-road-a"
    assert res.replay_key.family_source == ref
    assert res.replay_key.config["lanes_count"] == 2
    assert 200.0 <= res.replay_key.config["scenario"]["stall_at"] <= 300.0
    # A replay finds the user family through the key's import path, even from the default suite.
    assert verify(res.replay_key).matched


def test_user_family_factory_callable(tmp_path, monkeypatch):
    _write_user_family(tmp_path, monkeypatch, "corevla_user_fam_b", "quiet-road-b")
    suite = ScenarioSuite.default(["corevla_user_fam_b:make_family"])
    fam = suite.get("quiet-road-b")
    env, obs = fam.make_env(3)
    try:
        assert any(isinstance(v, StalledVehicle) for v in env.road.vehicles)
        assert obs.shape == (5, 8, 7)
    finally:
        env.close()


@pytest.mark.parametrize("ref, needle", [
    ("no_colon_here", "not an import path"),
    ("corevla_no_such_module_xyz:FAMILY", "cannot import"),
    ("corevla.scenarios.suite:SeedSets", "expected a ScenarioFamily"),
])
def test_bad_user_family_is_a_config_error(ref, needle):
    with pytest.raises(ConfigError) as info:
        load_config(None, [f"scenarios.extra=[{ref!r}]"])
    assert any(needle in p and ref in p for p in info.value.problems), info.value.problems


@pytest.mark.parametrize("module, source", [
    ("corevla_user_fam_syntax", "def broken(:\n"),
    ("corevla_user_fam_raises", "raise RuntimeError('boom at import')\n"),
], ids=["syntax-error", "raises-at-import"])
def test_user_family_module_that_fails_to_import_is_a_config_error(tmp_path, monkeypatch, module, source):
    (tmp_path / f"{module}.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ConfigError) as info:
        load_config(None, [f"scenarios.extra=[{module}:FAMILY]"])
    assert any(f"{module}:FAMILY" in p for p in info.value.problems)


def test_a_family_may_name_its_env_class_by_import_path_and_a_bad_one_is_a_config_error(tmp_path, monkeypatch):
    """As the built-ins do: the class is imported on first use, and checked then."""
    _write_user_family(tmp_path, monkeypatch, "corevla_user_fam_d", "quiet-road-d")
    (tmp_path / "corevla_user_fam_d_by_path.py").write_text(textwrap.dedent('''
        from corevla.scenarios.suite import FamilyKind, ScenarioFamily

        FAMILY = ScenarioFamily("quiet-road-e", FamilyKind.LONG_TAIL, "by path", "drive on",
                                "corevla_user_fam_d:QuietRoadEnv")
        BAD = ScenarioFamily("quiet-road-f", FamilyKind.LONG_TAIL, "by path", "drive on",
                             "corevla.scenarios.suite:SeedSets")
    '''))
    fam = ScenarioSuite.default(["corevla_user_fam_d_by_path:FAMILY"]).get("quiet-road-e")
    assert fam.env_type().__name__ == "QuietRoadEnv" and fam.env_config(3)["lanes_count"] == 2
    with pytest.raises(ConfigError) as info:
        ScenarioSuite.default(["corevla_user_fam_d_by_path:BAD"])
    [problem] = info.value.problems
    assert "corevla_user_fam_d_by_path:BAD" in problem and "corevla.scenarios.suite:SeedSets" in problem
    assert "expected a subclass of corevla.scenarios.CorevlaEnv" in problem
    assert all(isinstance(f.env_class, str) for f in BUILTIN_FAMILIES)  # the built-ins name theirs


def test_user_family_name_clash_is_refused(tmp_path, monkeypatch):
    _write_user_family(tmp_path, monkeypatch, "corevla_user_fam_c", "cut-in")
    with pytest.raises(ConfigError, match="defined twice"):
        ScenarioSuite.default(["corevla_user_fam_c:FAMILY"])


# -- line of sight ----------------------------------------------------------------------------
def _stalled(env) -> StalledVehicle:
    stalled = [v for v in env.road.vehicles if isinstance(v, StalledVehicle)]
    assert len(stalled) == 1
    return stalled[0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stalled_car_hidden_behind_the_lead_at_reset(suite, seed):
    fam = suite.get("stalled-reveal")
    # The stalled car stands 100-170 m ahead: widen the perception range so that only the
    # line of sight (not the range) decides whether it is seen.
    over = {"observation": {"range": 400.0}}
    env_los, _ = fam.make_env(seed, config=fam.env_config(seed, over))
    env_all, _ = fam.make_env(seed, config=fam.env_config(seed, {"observation": {"range": 400.0, "occlusion": False}}))
    try:
        assert env_los.config["observation"]["occlusion"] is True
        assert env_all.config["observation"]["occlusion"] is False
        s_los, s_all = _stalled(env_los), _stalled(env_all)
        assert s_los.position[0] - env_los.vehicle.position[0] >= 100.0
        assert s_los not in env_los.observation_type.visible()
        assert s_all in env_all.observation_type.visible()
        # The lead that hides it is itself seen.
        lead = min((v for v in env_los.road.vehicles if v is not env_los.vehicle
                    and v.lane_index[2] == env_los.vehicle.lane_index[2]
                    and v.position[0] > env_los.vehicle.position[0]), key=lambda v: v.position[0])
        assert lead in env_los.observation_type.visible()
        assert lead is not s_los
    finally:
        env_los.close()
        env_all.close()


def _lead(env):
    """The scripted lead that swerves out of the ego's lane (stalled-reveal, jam-tail)."""
    leads = [v for v in env.road.vehicles if getattr(v, "lane_to", None) is not None]
    assert len(leads) == 1
    return leads[0]


def test_stalled_car_stays_hidden_within_range_while_behind_the_lead(suite):
    """Closing in behind the lead (constant policy), the car enters the 150 m range but stays
    hidden under line of sight, while an occlusion-free twin env sees it from then on."""
    fam = suite.get("stalled-reveal")
    seed = 0
    env_los, _ = fam.make_env(seed)
    env_all, _ = fam.make_env(seed, config=fam.env_config(seed, {"observation": {"occlusion": False}}))
    try:
        stalled_los, stalled_all = _stalled(env_los), _stalled(env_all)
        lead = _lead(env_los)
        rng = env_los.config["observation"]["range"]
        in_range_steps = 0
        for _ in range(60):
            _, _, term, trunc, _ = env_los.step(ACTIONS.index("IDLE"))
            env_all.step(ACTIONS.index("IDLE"))
            assert digest0(env_los) == digest0(env_all)  # the observation never changes the dynamics
            if term or trunc or lead.fired or env_los.vehicle.crashed:
                break
            dist = float(np.linalg.norm(stalled_los.position - env_los.vehicle.position))
            assert stalled_los not in env_los.observation_type.visible()
            if dist <= rng:
                in_range_steps += 1
                assert stalled_all in env_all.observation_type.visible()
                assert stalled_all.uid in env_all.observation_type.visible_uids
        assert in_range_steps >= 2, "the test never brought the stalled car into range"
    finally:
        env_los.close()
        env_all.close()


@pytest.mark.parametrize("family", ["stalled-reveal", "jam-tail"])
def test_lead_swerves_at_speed_revealing_the_hazard(suite, family):
    fam = suite.get(family)
    for seed in (0, 1, 2):
        env, _ = fam.make_env(seed)
        try:
            lead = _lead(env)
            v0 = lead.speed
            swerve_speed = None
            for _ in range(80):
                _, _, terminated, truncated, _ = env.step(ACTIONS.index("IDLE"))
                if lead.fired and swerve_speed is None:
                    swerve_speed = lead.fired_speed
                if terminated or truncated:
                    break
            assert swerve_speed is not None, f"{family} seed {seed}: the lead never swerved (ego crashed into it)"
            assert swerve_speed >= 0.9 * v0, f"{family} seed {seed}: the lead braked to {swerve_speed:.1f} before swerving"
        finally:
            env.close()


# -- ego dynamics ------------------------------------------------------------------------------
def _decelerations(env) -> np.ndarray:
    log = np.asarray(env.frame_log, dtype=float)
    return -np.diff(log[:, 3]) / np.diff(log[:, 0])


def test_ego_braking_is_bounded(clear_env):
    env = clear_env(ego={"speed": 25.0, "lane": 1})
    assert env.vehicle.speed == pytest.approx(25.0)
    for _ in range(12):
        env.step(SLOWER)
    assert len(env.frame_log) == 1 + 12 * 5
    decel = _decelerations(env)
    assert decel.max() <= 8.0 + 1e-6
    assert decel.max() >= 7.5  # the limit is actually reached: the ego brakes as hard as it may
    assert env.vehicle.speed < 5.0


def test_ego_braking_limit_follows_the_config(clear_env):
    env = clear_env(ego={"speed": 25.0, "lane": 1, "max_brake": -4.0})
    for _ in range(8):
        env.step(SLOWER)
    decel = _decelerations(env)
    assert decel.max() <= 4.0 + 1e-6
    assert decel.max() >= 3.5
    assert env.vehicle.speed >= 25.0 - 4.0 * 4.0 - 1e-6  # 4 s at 4 m/s² at most


def test_ego_acceleration_is_bounded(clear_env):
    env = clear_env(ego={"speed": 5.0, "lane": 1})
    for _ in range(10):
        env.step(ACTIONS.index("FASTER"))
    acc = -_decelerations(env)
    assert acc.max() <= 3.0 + 1e-6
    assert acc.max() >= 2.5
    assert env.vehicle.speed <= 5.0 + 3.0 * 5.0 + 1e-6


def test_ego_never_drives_backwards(clear_env):
    env = clear_env(ego={"speed": 6.0, "lane": 1})
    for _ in range(20):
        env.step(SLOWER)
    speeds = np.asarray(env.frame_log)[:, 3]
    assert speeds.min() >= 0.0
    assert speeds[-1] < 0.5


def test_the_configured_observation_reaches_every_env_this_process_and_its_children_make(monkeypatch):
    """scenarios.observation is process-wide: the envs, the policy spec and a child process all see it."""
    import json
    import subprocess
    import sys

    from corevla.errors import BadInputError
    from corevla.policy.network import check_spec, observation_spec
    from corevla.scenarios.switches import DEFAULT_OBSERVATION, observation_config
    from corevla.scenarios.switches import OBSERVATION_VAR as ENV_VAR

    monkeypatch.setenv(ENV_VAR, "")  # restored after the test, whatever load_config sets
    suite = ScenarioSuite.default()
    default_spec = observation_spec(suite)
    assert default_spec.obs_shape == (5, 8, 7) and observation_config() == DEFAULT_OBSERVATION

    load_config(None, ["scenarios.observation.frames=3", "scenarios.observation.occlusion=false"])
    _, obs = suite.get("stalled-reveal").make_env(0)
    assert obs.shape == (3, 8, 7)
    spec = observation_spec(suite)
    assert spec.obs_shape == (3, 8, 7) and spec.observation["occlusion"] is False
    check_spec(spec, suite)
    with pytest.raises(BadInputError, match=r"\(5, 8, 7\).*\(3, 8, 7\)"):  # a checkpoint of the default refused
        check_spec(default_spec, suite)
    child = subprocess.run([sys.executable, "-c", "from corevla.scenarios.suite import ScenarioSuite; "
                            "import json; _, o = ScenarioSuite.default().get('cut-in').make_env(1); "
                            "print(json.dumps(list(o.shape)))"], capture_output=True, text=True, check=True)
    assert json.loads(child.stdout) == [3, 8, 7]

    # Occlusion off sees the stalled car behind the lead that line of sight hides.
    env_on, _ = suite.get("stalled-reveal").make_env(0, config=suite.get("stalled-reveal").env_config(0, {
        "observation": {"occlusion": True}}))
    env_off, _ = suite.get("stalled-reveal").make_env(0)
    assert set(env_on.observation_type.visible_uids) < set(env_off.observation_type.visible_uids)

    # ego_target_speed: the ego row's x carries its target speed (the set point the meta-actions move)
    load_config(None, ["scenarios.observation.ego_target_speed=true"])
    env, obs = suite.get("hard-brake").make_env(0)
    assert obs[-1, 0, 1] == np.float32(env.vehicle.target_speed / 30.0) and obs[-1, 0, 1] > 0
    for _ in range(6):
        obs, *_ = env.step(ACTIONS.index("SLOWER"))
    assert obs[-1, 0, 1] == np.float32(env.vehicle.target_speed / 30.0) and env.vehicle.target_speed < env.vehicle.speed
    assert observation_spec(suite).observation["ego_target_speed"] is True

    load_config(None)  # the default config puts the default back
    assert observation_config() == DEFAULT_OBSERVATION and suite.get("hard-brake").make_env(0)[1][-1, 0, 1] == 0.0
    monkeypatch.setenv(ENV_VAR, '{"frame": 3}')
    with pytest.raises(ConfigError, match="COREVLA_OBSERVATION.*frames"):
        observation_config()


# -- declared parameters ------------------------------------------------------------------------
#: sha256 over the JSON of ``env_config(seed)`` (key order included) for the first 40 seeds of
#: every seed set of every built-in family, as drawn before the parameters were declared
#: (in code, inside each family's ``sample_scenario``). Declaring them changed no draw.
CONFIGS_SHA256 = "396e594fde4f1fbfe4ba1e23f9d7b005ca6e4dc203cc2f6bd824821758128289"


def test_the_declared_parameters_draw_exactly_what_the_code_drew(suite):
    import json

    h = hashlib.sha256()
    for fam in suite:
        assert fam.parameters(), fam.name  # every built-in declares what it draws
        for name in ("collection", "gate", "report"):
            for seed in list(fam.seeds.of(name))[:40]:
                h.update(json.dumps(fam.env_config(seed)).encode())
    assert h.hexdigest() == CONFIGS_SHA256


def test_a_declared_parameter_stays_in_its_support_and_knows_its_density(suite):
    import math

    import numpy as np

    from corevla.scenarios.params import Dist, Param, draw, log_density

    rng = np.random.default_rng(0)
    for fam in suite:
        params = fam.parameters()
        for _ in range(50):
            values = draw(params, rng)
            assert math.isfinite(log_density(params, values)), (fam.name, values)
    lane = Param("ego.lane", Dist.INTEGER, 1, 3)
    box = Param("box", Dist.UNIFORM, -6.0, 4.0, present=0.85)
    coin = Param("coin", Dist.BERNOULLI, p=0.25)
    side = Param("side", Dist.CHOICE, values=(0, 2))
    assert lane.log_density(1) == pytest.approx(math.log(0.5)) and lane.log_density(3) == -math.inf
    assert box.log_density(None) == pytest.approx(math.log(0.15))
    assert box.log_density(0.0) == pytest.approx(math.log(0.85 / 10.0)) and box.log_density(4.5) == -math.inf
    assert coin.log_density(True) == pytest.approx(math.log(0.25)) and side.log_density(1) == -math.inf
    # the joint density of independent parameters is the product of theirs
    assert log_density((lane, coin), {"ego.lane": 2, "coin": False}) == pytest.approx(math.log(0.5 * 0.75))
    with pytest.raises(ValueError, match="lack the parameter"):
        log_density((lane, coin), {"ego.lane": 2})
    # draws that are None skip the draw behind the coin: the stream stays where the code left it
    assert sum(box.draw(np.random.default_rng(s)) is None for s in range(400)) == pytest.approx(60, abs=25)


def test_a_bad_declaration_is_refused_naming_the_parameter():
    from corevla.scenarios.params import Dist, Param

    with pytest.raises(ValueError, match="parameter scenario.gap: a uniform needs low < high"):
        Param("scenario.gap", Dist.UNIFORM, 5.0, 5.0)
    with pytest.raises(ValueError, match="parameter side: a choice needs values"):
        Param("side", Dist.CHOICE)
    with pytest.raises(ValueError, match="bernoulli needs p"):
        Param("coin", Dist.BERNOULLI, p=1.5)


def test_a_family_that_draws_in_its_own_code_declares_nothing(tmp_path, monkeypatch):
    """A user family that overrides ``sample_scenario`` keeps working; its parameters are not
    declared (``parameters()`` is None), so nothing may claim to know their distribution."""
    _write_user_family(tmp_path, monkeypatch, "corevla_user_fam_p", "quiet-road-p")
    fam = ScenarioSuite.default(["corevla_user_fam_p:FAMILY"]).get("quiet-road-p")
    assert fam.parameters() is None
    assert 200.0 <= fam.env_config(3)["scenario"]["stall_at"] < 300.0

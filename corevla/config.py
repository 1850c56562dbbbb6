"""Typed, frozen run configuration: YAML file + ``--set a.b=value`` overrides.

The defaults of these models *are* the embedded default (``configs/default.yaml`` mirrors
them, and a test keeps the two equal). :func:`load_config` reports every problem at once —
unknown keys, bad values, unknown scenario families — each with the bad value and what is
allowed, in a single :class:`~corevla.errors.ConfigError`.

Example:
    >>> cfg = load_config(None, ["actor.count=3", "detectors.near_miss.ttc=1.5"])
    >>> cfg.actor.count
    3
"""

from __future__ import annotations

import enum
import math
import reprlib
from pathlib import Path
from typing import Any, Literal

import pydantic
import yaml
from pydantic import BaseModel, ConfigDict, Field

from corevla.errors import ConfigError, CorevlaError


class Method(enum.StrEnum):
    """How a refinement round learns from takeovers (see :mod:`learner.rounds`)."""

    DPO = "dpo"  # preference loss + behaviour-cloning anchor + KL to the reference
    BC = "bc"  # HG-DAgger: supervised on the takeover actions, aggregated with the demonstrations
    DPO_NO_ANCHOR = "dpo-no-anchor"  # the preference loss alone (the ablation)


class PreferenceLoss(enum.StrEnum):
    """The preference term of a round (see :mod:`learner.losses`)."""

    SIGMOID = "sigmoid"  # DPO
    IPO = "ipo"
    HINGE = "hinge"  # SLiC


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class RunSection(_Frozen):
    name: str = Field("default", pattern=r"^[a-z0-9][a-z0-9_-]{0,62}$", description="run name: the zenoh key prefix is <zenoh.prefix>/<name>")
    workdir: Path = Field(Path("corevla-work"), description="where everything the run writes goes")
    seed: int = Field(0, ge=0, description="master seed (episode seeds come from the families' seed sets)")
    serial: bool = Field(False, description="corevla run: every role in one process, no zenoh (debugging, fast tests)")


class ZenohTls(_Frozen):
    root_ca: Path | None = Field(None, description="CA certificate (PEM) the router's certificate is checked against "
                                                   "(on a router with mtls: the clients')")
    cert: Path | None = Field(None, description="this process's certificate (PEM): a router's for tls/ endpoints, "
                                                "a client's with mtls")
    key: Path | None = Field(None, description="the private key (PEM) of cert")
    mtls: bool = Field(False, description="mutual TLS: the router asks every client for a certificate of root_ca")
    verify_name: bool = Field(True, description="check the router's certificate names the host connected to")


class ZenohSection(_Frozen):
    prefix: str = Field("corevla", pattern=r"^[A-Za-z0-9_-]+$", description="first key-expression chunk")
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:0"],
                              description="endpoints the embedded router listens on (port 0: a free port)")
    connect: list[str] = Field(default_factory=list, description="endpoints of a router to join instead")
    scouting: bool = Field(False, description="multicast scouting (off: loopback runs stay private)")
    tls: ZenohTls = ZenohTls()
    user: str | None = Field(None, description="user name for the router's authentication, <role>[-<name>] "
                                               "(see corevla.security); the password comes from password_env")
    password_env: str = Field("COREVLA_ZENOH_PASSWORD", pattern=r"^[A-Za-z_][A-Za-z0-9_]*$",
                              description="environment variable holding the password of user")
    users_file: Path | None = Field(None, description="router: zenoh user:password file; clients without a valid "
                                                      "pair are refused")
    acl: bool = Field(True, description="router with users_file: allow each user only its role's key expressions")


class ObservationSection(_Frozen):
    """What the policy sees; every family and every process observes alike (see
    :mod:`corevla.scenarios.observation`). A checkpoint drives only the observation it was trained on."""

    vehicles: int = Field(8, ge=2, le=64, description="slots per frame, the ego included")
    frames: int = Field(5, ge=1, le=64, description="history length [policy steps]")
    range_m: float = Field(150.0, gt=0, description="[m] perception radius")
    occlusion: bool = Field(True, description="observe only what is in line of sight; false: every object within range")
    ego_target_speed: bool = Field(False, description="the ego row's x feature holds the ego's target speed (the set "
                                                      "point the meta-actions move); false: 0")

    def env_config(self) -> dict:
        """The env config's ``observation`` entry (``ego_target_speed`` only when on)."""
        out = {"vehicles": self.vehicles, "frames": self.frames, "range": self.range_m, "occlusion": self.occlusion}
        return {**out, "ego_target_speed": True} if self.ego_target_speed else out


class ScenariosSection(_Frozen):
    extra: list[str] = Field(default_factory=list, description="user families, as 'package.module:attribute'")
    mix: dict[str, float] = Field(default_factory=dict, description="family -> sampling weight for actors (empty: all families, equal weight)")
    fast_road: bool = Field(True, description="simulate on the fast road (the same trajectories to the bit, about 2x the steps/s); "
                                              "false: highway-env's stock road. Process-wide: a loaded config sets it for "
                                              "the process and the processes it starts")
    observation: ObservationSection = Field(default_factory=ObservationSection,
                                            description="what the policy sees. Process-wide, like fast_road")


class CollisionDetector(_Frozen):
    enabled: bool = True


class OffroadDetector(_Frozen):
    enabled: bool = True


class DeadlockDetector(_Frozen):
    enabled: bool = True
    speed: float = Field(0.5, gt=0, description="[m/s] below this the ego counts as stopped")
    duration: float = Field(8.0, gt=0, description="[s] stopped this long with a stationary blocker ahead")
    open_road_duration: float = Field(16.0, gt=0, description="[s] stopped this long with nothing blocking")
    lookahead: float = Field(40.0, gt=0, description="[m] how far ahead a blocker counts")


class NearMissDetector(_Frozen):
    enabled: bool = True
    ttc: float = Field(1.0, gt=0, description="[s] time to collision below this is a near miss")
    gap: float = Field(2.0, gt=0, description="[m] bumper gap below this (while moving) is a near miss")


class UncertaintyDetector(_Frozen):
    enabled: bool = False
    entropy: float = Field(1.2, gt=0, description="[nats] policy entropy above this flags the episode")


class DetectorsSection(_Frozen):
    collision: CollisionDetector = CollisionDetector()
    offroad: OffroadDetector = OffroadDetector()
    deadlock: DeadlockDetector = DeadlockDetector()
    near_miss: NearMissDetector = NearMissDetector()
    uncertainty: UncertaintyDetector = UncertaintyDetector()


class ActorSection(_Frozen):
    count: int = Field(2, ge=1, le=64, description="actor processes in the embedded run")
    episodes: int = Field(3, ge=1, description="episodes per actor (the embedded demonstration)")
    policy: str = Field("idm", description="idm, constant, random, a checkpoint directory, or registry:REF (e.g. registry:@champion: loaded from the registry service and swapped between episodes when the alias moves)")
    seed_set: Literal["collection", "gate", "report"] = "collection"
    record: bool = Field(True, description="write one MCAP file per episode under <workdir>/episodes")
    record_writer: bool = Field(True, description="record from a writer process beside the actor, off its decision loop (false: in the actor's own process)")
    max_steps: int | None = Field(None, ge=1, description="cap on decision steps per episode")


_PG_SCHEMA = r"^[a-z_][a-z0-9_]{0,62}$"


class PostgresBackend(_Frozen):
    """Where a store's state lives when its backend is ``postgres`` (see :mod:`corevla.sql`)."""

    url: str | None = Field(None, description="postgresql://user@host:port/database; no password in it: the password "
                                              "comes from password_env (or libpq's own PGPASSWORD / .pgpass)")
    password_env: str = Field("COREVLA_PG_PASSWORD", pattern=r"^[A-Za-z_][A-Za-z0-9_]*$",
                              description="environment variable holding the database password")
    db_schema: str = Field("corevla", pattern=_PG_SCHEMA,
                           description="PostgreSQL schema the store's tables live in (one database can hold several)")
    pool_size: int = Field(8, ge=1, le=256, description="connections a process keeps open to the database")

    @pydantic.field_validator("url")
    @classmethod
    def _no_password(cls, v: str | None) -> str | None:
        if v is None:
            return v
        from urllib.parse import urlsplit

        parts = urlsplit(v)
        if parts.scheme not in ("postgresql", "postgres"):
            raise ValueError(f"{v!r} is not a postgresql:// URL")
        if parts.password is not None or "password=" in parts.query:
            raise ValueError("the URL carries a password; leave it out and put it in the environment variable "
                             "named by password_env (a config file is committed, a password must not be)")
        return v


class QueuePostgres(PostgresBackend):
    db_schema: str = Field("corevla_queue", pattern=_PG_SCHEMA, description="PostgreSQL schema of the queue's tables")


class RegistryPostgres(PostgresBackend):
    db_schema: str = Field("corevla_registry", pattern=_PG_SCHEMA,
                           description="PostgreSQL schema of the registry's tables")


class S3Blobs(_Frozen):
    """Where the registry's blobs live when ``registry.blobs`` is ``s3``. Credentials come from
    the environment (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, a profile, or an instance role),
    never from this file."""

    bucket: str | None = Field(None, pattern=r"^[a-z0-9][a-z0-9.-]{1,61}[a-z0-9]$", description="the bucket (it must exist)")
    prefix: str = Field("corevla/", pattern=r"^([A-Za-z0-9_.-]+/)*$", description="key prefix of every object")
    endpoint_url: str | None = Field(None, description="an S3-compatible server (MinIO, Ceph); null: AWS S3")
    region: str | None = Field(None, description="the bucket's region (null: the environment's default)")


class RegistrySection(_Frozen):
    backend: Literal["sqlite", "postgres"] = Field("sqlite", description="where versions, aliases and their history "
                                                                          "live: a SQLite file under root, or PostgreSQL")
    postgres: RegistryPostgres = RegistryPostgres()
    blobs: Literal["local", "s3"] = Field("local", description="where weights live: files under root, or an S3 bucket")
    s3: S3Blobs = S3Blobs()
    root: Path | None = Field(None, description="the local store's folder (default <workdir>/registry); with s3 blobs "
                                                "it holds only uploads being staged")
    model: str = Field("policy", pattern=r"^[a-z0-9][a-z0-9_.-]{0,62}$", description="model name of published versions")
    keep_days: float = Field(30.0, ge=0, description="[days] gc keeps every version newer than this")
    timeout: float = Field(10.0, gt=0, description="[s] per-request timeout of the zenoh client")
    chunk_kib: int = Field(1024, ge=16, le=16384, description="[KiB] blob transfer chunk size over zenoh")

    def store_root(self, workdir: Path) -> Path:
        return self.root if self.root is not None else Path(workdir) / "registry"


class QueueSection(_Frozen):
    backend: Literal["sqlite", "postgres"] = Field("sqlite", description="where the queue lives: one SQLite file (one "
                                                                          "owner) or PostgreSQL (several replicas)")
    postgres: QueuePostgres = QueuePostgres()
    path: Path | None = Field(None, description="the queue's SQLite file (default <workdir>/queue/queue.db)")
    lease_s: float = Field(60.0, gt=0, description="[s] visibility timeout of a claim (workers extend it while working)")
    max_attempts: int = Field(3, ge=1, description="claims before an item goes to the dead letters")
    takeover_before_s: float = Field(3.0, ge=0, description="[s] workers take over this long before the failure step")
    budget_human: int | None = Field(None, ge=0, description="human answers per learner round (null: unlimited)")
    budget_oracle: int | None = Field(None, ge=0, description="oracle answers per learner round (null: unlimited)")
    submit: bool = Field(True, description="actors submit flagged reports to the queue (spooled until acknowledged)")
    flush_s: float = Field(10.0, ge=0, description="[s] an actor waits this long at exit for outstanding acknowledgements")
    timeout: float = Field(10.0, gt=0, description="[s] per-request timeout of the zenoh client")

    def db_path(self, workdir: Path) -> Path:
        return self.path if self.path is not None else Path(workdir) / "queue" / "queue.db"


class TakeoverSection(_Frozen):
    workers: int = Field(1, ge=0, le=64, description="oracle worker processes in the embedded run")
    horizon: int = Field(16, ge=1, description="[decision steps] the oracle's lookahead")
    earlier_s: float = Field(2.0, gt=0, description="[s] each further oracle try starts this much earlier")
    max_tries: int = Field(4, ge=1, description="takeover points the oracle tries before 'unrecoverable'")
    idle_poll_s: float = Field(1.0, gt=0, description="[s] a worker with nothing to claim waits this long")
    wait_s: float = Field(120.0, ge=0, description="[s] the embedded run waits this long after its actors for open takeovers")


class LearnerSection(_Frozen):
    device: str = Field("cpu", pattern=r"^(cpu|cuda(:[0-9]+)?)$", description="torch device for training: cpu, cuda or cuda:N")
    seed: int = Field(0, ge=0, description="training seed: the same seed and data give the same weights")
    processes: int = Field(2, ge=1, le=64, description="processes that collect demonstrations and evaluate")
    threads: int = Field(2, ge=1, le=256, description="torch threads of the pre-stage and of a round (fitting, and what they drive in this process): the same seed and data give the same weights on every machine only at the same count (corevla.numerics)")
    batch_size: int = Field(256, ge=1, description="minibatch size (states or pairs)")
    curves: Literal["auto", "csv", "tensorboard", "off"] = Field("auto", description="training curves of the pre-stage and of every round, one point per optimiser step (learner.curves): auto = CSV, plus TensorBoard when the tensorboard package is installed; csv; tensorboard; off")
    # pre-stage (behaviour cloning from the idm demonstrator on nominal collection seeds, then DAgger)
    pretrain_expert: Literal["idm", "oracle"] = Field("idm", description="the pre-stage's demonstrator, who drives the demonstrations and labels the DAgger states: idm, or the lookahead oracle (idm overridden where its lookahead foresees a failure; about 2.5 times slower to label)")
    demo_episodes: int = Field(120, ge=1, description="demonstration episodes, spread over the nominal families")
    dagger_rounds: int = Field(2, ge=0, description="rounds where the clone drives and idm labels the states it visits")
    dagger_episodes: int = Field(60, ge=1, description="episodes per DAgger round")
    pretrain_epochs: int = Field(12, ge=1, description="passes over the aggregated demonstrations per fit")
    pretrain_lr: float = Field(1e-3, gt=0, description="Adam learning rate of the pre-stage")
    holdout: float = Field(0.1, ge=0, lt=1, description="share of demonstration episodes held out to measure the loss")
    eval_seeds: int = Field(20, ge=0, description="gate seeds per family on which the pre-stage reports success (0: skip)")
    # refinement rounds
    method: Method = Field(Method.DPO, description="what the learner worker runs: dpo, bc (HG-DAgger) or dpo-no-anchor")
    base: str = Field("@champion", description="the reference version a worker's round starts from")
    loss: PreferenceLoss = Field(PreferenceLoss.SIGMOID, description="preference loss: DPO (sigmoid), IPO or hinge (SLiC)")
    beta: float = Field(0.1, gt=0, description="DPO temperature on the log-ratio")
    label_smoothing: float = Field(0.0, ge=0, lt=0.5, description="conservative DPO: assumed share of flipped preferences")
    anchor: float = Field(1.0, ge=0, description="alpha: weight of the NLL of the takeover actions (behaviour-cloning anchor)")
    kl: float = Field(1.0, ge=0, description="lambda: weight of KL(pi || pi_ref) on the retention set of nominal states")
    epochs: int = Field(20, ge=1, description="passes over the per-state pairs in one round")
    steps_per_takeover: float = Field(0.5, ge=0, description="optimiser steps per epoch per takeover learned from (own and aggregated), at least, in DPO rounds: a round on more takeovers takes more steps (0: off: an epoch is one pass over the pairs, at least 10 batches)")
    lr: float = Field(3e-4, gt=0, description="Adam learning rate of a round")
    max_grad_norm: float = Field(1.0, gt=0, description="gradient clipping")
    trajectory_pairs: bool = Field(True, description="also contrast the takeover continuation with the policy's own failing one")
    failure_window: int = Field(2, ge=0, description="[decision steps] states this close before the failure step get failure_window_weight")
    failure_window_weight: float = Field(0.0, ge=0, le=1, description="weight of those states (0: excluded)")
    aggregate: bool = Field(True, description="each round also learns from the takeovers of the earlier rounds on its base's lineage (DAgger's aggregation: replayed against the round's base; only the round's own takeovers are consumed)")
    retention_episodes: int = Field(16, ge=1, description="idm episodes on nominal collection seeds for the retention set (when the pre-stage's demonstrations are not at hand)")
    trigger_takeovers: int = Field(8, ge=1, description="the learner worker runs a round once this many answered takeovers wait")
    poll_s: float = Field(5.0, gt=0, description="[s] how often the learner worker looks at the queue")


class LoopSection(_Frozen):
    """The unattended Collect-and-Refine loop of ``corevla run`` (see :mod:`orchestrator.controller`)."""

    rounds: int = Field(1, ge=0, description="rounds to run (0: until stopped)")
    takeovers: int = Field(8, ge=1, description="answered takeovers that end a round's collection")
    collect_s: float = Field(900.0, gt=0, description="[s] collect at most this long, then learn from what was answered (at least one)")
    bootstrap: bool = Field(True, description="an empty registry is bootstrapped by the pre-stage")
    refine_from: Literal["champion", "root"] = Field(
        "champion", description="what a round's candidate is trained from: the champion, or the root of its lineage "
                                "(the pre-stage) on every takeover aggregated so far; either way it is gated "
                                "against the champion")
    gate_families: list[str] = Field(default_factory=list, description="families the round's gate drives (empty: those of the round's takeovers and the nominal ones)")
    gate_look_seeds: int = Field(20, ge=1, description="the round's gate: seeds per family per look")
    gate_pool_long_tail: bool = Field(False, description="the round's gate: the long-tail families may be shown non-inferior together (gate.pool_long_tail)")
    gate_nominal_floor: float = Field(0.0, ge=0, lt=1, description="the round's gate: the candidate's nominal success must also be shown at least this, absolute (gate.nominal_floor; 0: no floor)")
    gate_floor_seeds: int = Field(300, ge=1, description="the round's gate: seeds per nominal family the floor drives (gate.floor_seeds; 300 on two nominal families show 0.99 with none failed, at alpha 0.05)")
    pause_actors: bool = Field(True, description="in the embedded run, the actors stop between episodes while the controller drives the gate's and a new champion's census episodes (they compete for the same cores); the loop's phase is published on <prefix>/<run>/loop/phase about once a second, and an actor that hears nothing for 5 s drives on")
    gate_census_seeds: int = Field(1000, ge=0, description="the round's gate: census seeds per nominal family (gate.census.seeds: the champion driven once on them, cached in <workdir>/census; 0: the nominal families paired like the others)")
    gate_max_seeds: int = Field(40, ge=1, description="the round's gate: seeds per family at most (with looks of 20, 40 lets a candidate that succeeds on every nominal seed, as the champion does, be shown non-inferior at the 0.10 margin; 30 could not)")
    hang_s: float = Field(300.0, gt=0, description="[s] a role whose progress heartbeat is this late is restarted")
    restart_max_s: float = Field(30.0, gt=0, description="[s] the longest wait before restarting a crashed role (backoff from 1 s)")


class RerunSection(_Frozen):
    """Streaming the run to a Rerun viewer (``corevla run --rerun``; see :mod:`corevla.viz.live`)."""

    url: str = Field("", description="gRPC URL of the Rerun viewer or server to stream to, e.g. rerun+http://127.0.0.1:9876/proxy (empty: no streaming; corevla run --rerun sets it)")
    actors: int = Field(1, ge=0, le=64, description="how many actors (the first K) stream every step of their episodes")
    recording: str = Field("", pattern=r"^[A-Za-z0-9_.-]{0,100}$", description="the recording id every role streams into (empty: corevla-live-<run.name>)")


class CorevlaConfig(_Frozen):
    """The whole configuration of a run."""

    run: RunSection = RunSection()
    zenoh: ZenohSection = ZenohSection()
    scenarios: ScenariosSection = ScenariosSection()
    detectors: DetectorsSection = DetectorsSection()
    actor: ActorSection = ActorSection()
    registry: RegistrySection = RegistrySection()
    queue: QueueSection = QueueSection()
    takeover: TakeoverSection = TakeoverSection()
    learner: LearnerSection = LearnerSection()
    loop: LoopSection = LoopSection()
    rerun: RerunSection = RerunSection()

    def with_workdir(self, workdir: Path | str | None) -> CorevlaConfig:
        if workdir is None:
            return self
        return self.model_copy(update={"run": self.run.model_copy(update={"workdir": Path(workdir)})})


MAX_CONFIG_BYTES = 1 << 20  # a config file beyond this is refused before it is read
MAX_SET_BYTES = 64 << 10  # one --set KEY.PATH=VALUE beyond this is refused before it is parsed
_SHOWN = reprlib.Repr()
_SHOWN.maxlevel, _SHOWN.maxstring, _SHOWN.maxother = 3, 80, 80
_SHOWN.maxlist = _SHOWN.maxtuple = _SHOWN.maxdict = _SHOWN.maxset = 6


def _shown(value: Any) -> str:
    """A bounded repr of a value from a config: a YAML alias bomb or a deep nesting prints short."""
    return _SHOWN.repr(value)


def _parse_set(item: str) -> tuple[list[str], Any]:
    if len(item) > MAX_SET_BYTES:
        raise ValueError(f"--set {item[:60]!r}…: {len(item)} characters is over the {MAX_SET_BYTES}-character limit")
    key, sep, raw = item.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"--set {item!r}: expected KEY.PATH=VALUE, for example actor.count=4")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ValueError(f"--set {item!r}: value is not valid YAML ({exc})") from exc
    except RecursionError:  # PyYAML composes recursively
        raise ValueError(f"--set {item[:60]!r}: value is nested too deeply") from None
    return key.strip().split("."), value


def _apply(data: dict, path: list[str], value: Any) -> None:
    node = data
    for part in path[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            child = {}
            node[part] = child
        node = child
    node[path[-1]] = value


def describe_error(err: dict, root: type[BaseModel] | None = None) -> str:
    """One validation error of a config-like model: the key, what is wrong, the value given, and
    for an unknown key the keys allowed there."""
    loc = ".".join(str(p) for p in err["loc"])
    if err["type"] == "extra_forbidden":
        return (f"{loc}: unknown key (value {_shown(err['input'])}); allowed keys here: "
                f"{', '.join(_allowed(err['loc'], root or CorevlaConfig))}")
    return f"{loc}: {err['msg']} (got {_shown(err['input'])})"


def _allowed(loc: tuple, root: type[BaseModel]) -> list[str]:
    model: type[BaseModel] = root
    for part in loc[:-1]:
        field = model.model_fields.get(str(part))
        ann = field.annotation if field else None
        if not (isinstance(ann, type) and issubclass(ann, BaseModel)):
            return []
        model = ann
    return list(model.model_fields)


def semantic_problems(scenarios: ScenariosSection | None, policy: str | None) -> list[str]:
    """Problems that need more than types: family names, weights, policies.

    Either part may be None (when it did not even pass type validation).
    """
    from corevla.policy import BUILTIN_POLICIES, REGISTRY_PREFIX
    from corevla.scenarios.suite import ScenarioSuite

    problems: list[str] = []
    names = None
    if scenarios is not None:
        try:
            names = ScenarioSuite.default(scenarios.extra).names()
        except ConfigError as exc:
            problems += exc.problems
    if names is not None:
        for fam, w in scenarios.mix.items():
            if fam not in names:
                problems.append(f"scenarios.mix.{fam}: unknown scenario family; known: {', '.join(names)}")
            if w < 0:
                problems.append(f"scenarios.mix.{fam}: weight {w!r} is negative; expected >= 0")
        if scenarios.mix and sum(scenarios.mix.values()) <= 0:
            problems.append(f"scenarios.mix: weights sum to {sum(scenarios.mix.values())}; expected > 0")
    if policy is not None and policy.startswith(REGISTRY_PREFIX):
        from corevla.registry_api import parse_ref

        try:
            parse_ref(policy[len(REGISTRY_PREFIX):])
        except CorevlaError as exc:
            problems.append(f"actor.policy: {exc}")
    elif policy is not None and policy not in BUILTIN_POLICIES and not _is_path(policy):
        problems.append(f"actor.policy: {policy!r} is neither one of {', '.join(BUILTIN_POLICIES)}, an existing "
                        "checkpoint path, nor registry:REF (e.g. registry:@champion)")
    return problems


def _is_path(text: str) -> bool:
    """Whether ``text`` names an existing file or directory (False for one no OS could name:
    a NUL byte, a name too long)."""
    try:
        return Path(text).exists()
    except (OSError, ValueError):
        return False


def floor_min_episodes(floor: float, alpha: float) -> int:
    """The fewest episodes that can show a success floor at ``alpha`` (the gate's nominal floor,
    :func:`orchestrator.stats.floor_p`): all of them succeeding, ``floor ** n ≤ alpha``."""
    if floor <= 0:
        return 1
    n = max(1, math.ceil(math.log(alpha) / math.log(floor)))
    while floor ** n > alpha:  # guard the rounding of the logarithms
        n += 1
    return n


#: the error rate of the loop's gate (the suite's default ``gate.alpha``)
LOOP_GATE_ALPHA = 0.05


def _loop_problems(cfg: CorevlaConfig) -> list[str]:
    from corevla.scenarios.suite import FamilyKind, ScenarioSuite

    try:
        suite = ScenarioSuite.default(cfg.scenarios.extra)
    except ConfigError:
        return []  # reported by semantic_problems
    names, lc = suite.names(), cfg.loop
    problems = [f"loop.gate_families.{f}: unknown scenario family; known: {', '.join(names)}"
                for f in lc.gate_families if f not in names]
    if lc.gate_nominal_floor > 0:
        nominal = [f.name for f in suite.by_kind(FamilyKind.NOMINAL) if not lc.gate_families or f.name in lc.gate_families]
        need = floor_min_episodes(lc.gate_nominal_floor, LOOP_GATE_ALPHA)
        if not nominal:
            problems.append(f"loop.gate_nominal_floor: {lc.gate_nominal_floor:g} needs a nominal family in the round's "
                            f"gate; loop.gate_families {lc.gate_families} has none")
        elif lc.gate_floor_seeds * len(nominal) < need:
            problems.append(f"loop.gate_floor_seeds: {lc.gate_floor_seeds} seeds × {len(nominal)} nominal family(ies) "
                            f"cannot show a nominal floor of {lc.gate_nominal_floor:g} at alpha {LOOP_GATE_ALPHA:g} even "
                            f"with none failed: {need} episodes are needed (at least {-(-need // len(nominal))} seeds)")
    return problems


def _backend_problems(cfg: CorevlaConfig) -> list[str]:
    problems = []
    for name, section in (("queue", cfg.queue), ("registry", cfg.registry)):
        if section.backend == "postgres" and not section.postgres.url:
            problems.append(f"{name}.postgres.url: required with {name}.backend=postgres; expected "
                            "postgresql://user@host:port/database")
    if cfg.registry.blobs == "s3" and not cfg.registry.s3.bucket:
        problems.append("registry.s3.bucket: required with registry.blobs=s3; expected an existing bucket's name")
    return problems


def _partial(data: dict) -> tuple[ScenariosSection | None, str | None]:
    """The parts the semantic checks need, from a config that failed type validation."""
    try:
        scenarios = ScenariosSection.model_validate(data.get("scenarios") or {})
    except (pydantic.ValidationError, TypeError):
        scenarios = None
    actor = data.get("actor") if isinstance(data.get("actor"), dict) else {}
    policy = actor.get("policy", ActorSection().policy)
    return scenarios, policy if isinstance(policy, str) else None


def read_yaml(path: str | Path | None, sets: list[str] | tuple[str, ...], option: str) -> tuple[dict, list[str]]:
    """The mapping of a YAML file (``{}`` when None) with ``--set KEY.PATH=VALUE`` overrides
    applied; the problems of the overrides, to report with the validation's. An unreadable or
    non-mapping file is a :class:`ConfigError` at once (``option`` names it)."""
    problems: list[str] = []
    data: dict = {}
    if path is not None:
        p = Path(path)
        try:
            size = p.stat().st_size
            if size > MAX_CONFIG_BYTES:
                raise ConfigError([f"{option} {str(p)!r}: {size} bytes is over the {MAX_CONFIG_BYTES}-byte limit "
                                   "of a config file"])
            loaded = yaml.safe_load(p.read_text(encoding="utf-8")) or {}
        except OSError as exc:
            raise ConfigError([f"{option} {str(p)!r}: cannot read ({exc.strerror})"]) from exc
        except UnicodeDecodeError as exc:
            raise ConfigError([f"{option} {str(p)!r}: not UTF-8 text ({exc})"]) from exc
        except yaml.YAMLError as exc:
            raise ConfigError([f"{option} {str(p)!r}: not valid YAML ({exc})"]) from exc
        except RecursionError:  # PyYAML composes recursively
            raise ConfigError([f"{option} {str(p)!r}: YAML nested too deeply"]) from None
        if not isinstance(loaded, dict):
            raise ConfigError([f"{option} {str(p)!r}: expected a mapping at the top, got {type(loaded).__name__}"])
        data = loaded
    for item in sets:
        try:
            keys, value = _parse_set(item)
            _apply(data, keys, value)
        except ValueError as exc:
            problems.append(str(exc))
    return data, problems


def load_config(path: str | Path | None = None, sets: list[str] | tuple[str, ...] = (),
                workdir: str | Path | None = None) -> CorevlaConfig:
    """Load and validate a config: defaults ← YAML file ← ``--set`` overrides ← ``--workdir``.

    It also sets the process-wide simulation settings, ``scenarios.fast_road`` (see
    :mod:`corevla.scenarios.road`) and ``scenarios.observation`` (see
    :mod:`corevla.scenarios.observation`), for this process and the ones it starts."""
    data, problems = read_yaml(path, sets, "--config")
    try:
        cfg = CorevlaConfig.model_validate(data)
    except pydantic.ValidationError as exc:
        problems += [describe_error(e) for e in exc.errors()]
        problems += semantic_problems(*_partial(data))
        raise ConfigError(problems) from None
    cfg = cfg.with_workdir(workdir)
    problems += semantic_problems(cfg.scenarios, cfg.actor.policy)
    problems += _loop_problems(cfg)
    problems += _backend_problems(cfg)
    if problems:
        raise ConfigError(problems)
    from corevla.scenarios.switches import use_fast_road, use_observation

    use_fast_road(cfg.scenarios.fast_road)
    use_observation(cfg.scenarios.observation.env_config())
    return cfg


def dump_config(cfg: CorevlaConfig) -> str:
    """The config as YAML (what ``configs/default.yaml`` holds for the defaults)."""
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)


__all__ = ["ConfigError", "CorevlaConfig", "CorevlaError", "Method", "PreferenceLoss", "dump_config", "load_config"]

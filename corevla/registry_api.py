"""The checkpoint registry's contract: records, references, errors and the client protocol.

Every role that needs checkpoints (the learner publishes, actors load the champion, the
orchestrator promotes, a user asks) programs against :class:`Registry`. Two implementations
keep the same contract: the local store (``registry.store.RegistryStore``, the single owner
of the files) and the zenoh client (:class:`corevla.registry_client.RemoteRegistry`) of the
registry service. One contract test suite runs against both.

References (:func:`parse_ref`), for model ``policy`` unless named:

=======================  ==============================================
``7``, ``v7``            version 7
``@champion``            the target of alias ``champion``
``policy@champion``      alias ``champion`` of model ``policy``
``policy@v7``            version 7 of model ``policy``
``sha256:1f3a``          the version whose weights' SHA-256 starts so
=======================  ==============================================
"""

from __future__ import annotations

import enum
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field

from corevla.errors import BadInputError, CorevlaError, ExitCode, NotFoundError
from corevla.rpc import Request

DEFAULT_MODEL = "policy"
CHAMPION = "champion"
CANDIDATE = "candidate"
PROTECTED_ALIASES = frozenset({CHAMPION})
NAME_PATTERN = r"^[a-z0-9][a-z0-9_.-]{0,62}$"
_NAME_RE = re.compile(NAME_PATTERN)


# -- errors ---------------------------------------------------------------------------------
class AliasConflictError(CorevlaError):
    """A compare-and-set alias move whose ``expect`` did not match the current target."""

    exit_code = ExitCode.ALIAS_CONFLICT
    kind = "alias_conflict"

    def __init__(self, message: str, alias: str = "", current: str | None = None) -> None:
        self.alias, self.current = alias, current
        super().__init__(message)

    def wire_extra(self) -> dict[str, Any]:
        return {"alias": self.alias, "current": self.current}

    @classmethod
    def from_wire(cls, message: str, doc: dict[str, Any]) -> AliasConflictError:
        return cls(message, str(doc.get("alias", "")), doc.get("current"))


class ProtectedAliasError(CorevlaError):
    """A move of a protected alias (``champion``) outside the promotion path and without force."""

    exit_code = ExitCode.PROTECTED_ALIAS
    kind = "protected_alias"


def unknown_reference(ref: str, known: list[str] | tuple[str, ...] = (), why: str = "") -> NotFoundError:
    """The error of a reference that resolves to nothing; names the closest known references."""
    return NotFoundError("reference", ref, known, why=why)


# -- records --------------------------------------------------------------------------------
class _Record(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)


class GateVerdict(enum.StrEnum):
    """What the regression gate decided about a candidate (only ``promote`` may move ``champion``)."""

    PROMOTE = "promote"  # no worse than the champion anywhere (the evidence says so)
    REJECT = "reject"  # worse on at least one family and metric
    INCONCLUSIVE = "inconclusive"  # the budget ran out before the evidence was clear: never promoted


class GateAnnotation(_Record):
    """The regression gate's verdict on a version, attached once it was gated."""

    # sent to the registry and stored: NaN and infinity are not JSON (stored as null, unreadable)
    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True, allow_inf_nan=False)

    verdict: GateVerdict
    report: str  # where the gate report lives (path or URL)
    at: float  # unix time [s]
    detail: dict[str, Any] = {}


class VersionDraft(_Record):
    """What a producer says about a checkpoint it publishes (the registry adds the rest).

    ``parents`` are references (resolved and stored as labels); ``data_manifest`` says which
    data trained it, e.g. ``{"takeovers": [{"id": ..., "sha256": ...}]}`` or
    ``{"demonstrations": {...}}``.
    """

    name: str = Field(DEFAULT_MODEL, pattern=NAME_PATTERN)
    parents: list[str] = []
    producer: str = Field("import", pattern=r"^[a-z][a-z0-9_-]{0,31}$")
    round: int | None = Field(None, ge=0)
    data_manifest: dict[str, Any] = {}
    hyperparams: dict[str, Any] = {}
    metrics: dict[str, Any] = {}
    config: dict[str, Any] = {}
    code_version: str | None = None  # filled with code_version() when None
    tags: dict[str, str] = {}


class VersionRecord(_Record):
    """One immutable, published version of a model."""

    schema_: Literal["corevla.registry_version/1"] = Field("corevla.registry_version/1", alias="schema")
    name: str
    number: int
    weights_sha256: str
    weights_size: int
    sidecar_sha256: str
    spec: dict[str, Any]
    parents: list[str]
    producer: str
    round: int | None
    data_manifest: dict[str, Any]
    hyperparams: dict[str, Any]
    metrics: dict[str, Any]
    config: dict[str, Any]
    code_version: str
    created_at: float
    tags: dict[str, str]
    gate: GateAnnotation | None = None
    pruned_at: float | None = None  # set when gc removed its blobs

    @property
    def label(self) -> str:
        """The canonical reference, ``name@vN``."""
        return version_label(self.name, self.number)


class AliasMove(_Record):
    """One entry of an alias's append-only history (and the event published on every move)."""

    schema_: Literal["corevla.alias_move/1"] = Field("corevla.alias_move/1", alias="schema")
    name: str  # the model
    alias: str
    from_version: str | None  # label, None when the alias was created
    to_version: str
    at: float  # unix time [s]
    by: str
    why: str
    forced: bool = False
    via_promotion: bool = False
    seq: int  # position in the registry's alias history (monotonic)


class Lineage(_Record):
    version: str
    ancestors: list[str]  # nearest first
    descendants: list[str]  # nearest first
    edges: list[tuple[str, str]]  # (parent, child)


class SearchQuery(_Record):
    """Filters of :meth:`Registry.search`; every given filter must hold.

    ``metrics`` holds conditions like ``"success_rate>=0.9"`` (operators ``>= <= > < = ==``).
    """

    name: str | None = None
    tags: dict[str, str] = {}
    producer: str | None = None
    since: float | None = None  # unix time [s], inclusive
    until: float | None = None
    metrics: list[str] = []
    limit: int = Field(100, ge=1, le=10000)


METRIC_CONDITION = re.compile(r"^\s*([A-Za-z0-9_.:/-]+)\s*(>=|<=|==|=|>|<)\s*(-?[0-9.eE+-]+)\s*$")


def parse_metric_condition(text: str) -> tuple[str, str, float]:
    m = METRIC_CONDITION.match(text)
    if not m:
        raise BadInputError(f"metric condition {text!r}: expected NAME OP NUMBER, e.g. success_rate>=0.9 "
                            "(OP one of >=, <=, >, <, =)")
    try:
        value = float(m.group(3))
    except ValueError as exc:
        raise BadInputError(f"metric condition {text!r}: {m.group(3)!r} is not a number") from exc
    op = "=" if m.group(2) == "==" else m.group(2)
    return m.group(1), op, value


class VerifyReport(_Record):
    ok: bool
    versions_checked: int
    blobs_checked: int
    problems: list[str]  # each names the version(s), the blob and what is wrong
    orphan_blobs: list[str]  # blob files no version refers to (harmless; gc removes them)


class GcReport(_Record):
    dry_run: bool
    kept: list[str]  # labels
    pruned: list[str]  # labels whose blobs were (or would be) removed
    blobs_removed: list[str]
    bytes_freed: int
    rule: str


# -- the typed requests of the registry service (see registry.service) ------------------------
class RefRequest(Request):
    ref: str


class NameRequest(Request):
    name: str | None = None


class DiffRequest(Request):
    a: str
    b: str


class SetAliasRequest(Request):
    alias: str
    ref: str
    expect: str | None = None
    force: bool = False
    via_promotion: bool = False
    by: str = ""
    why: str = ""


class AliasHistoryRequest(Request):
    alias: str
    name: str = DEFAULT_MODEL


class AliasAtRequest(Request):
    alias: str
    at: float  # unix time [s]
    name: str = DEFAULT_MODEL


class AnnotateRequest(Request):
    ref: str
    gate: GateAnnotation


class BlobRequest(Request):
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")


class PublishRequest(Request):
    """Publish an uploaded blob (``upload`` first) as the next version."""

    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    size: int = Field(ge=0)
    spec: dict[str, Any]
    draft: VersionDraft


class GcRequest(Request):
    dry_run: bool = True
    keep_days: float | None = Field(None, ge=0)


# -- references -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Ref:
    """A parsed reference: exactly one of ``number``, ``alias``, ``sha_prefix`` is set."""

    name: str
    number: int | None = None
    alias: str | None = None
    sha_prefix: str | None = None
    text: str = ""


_VERSION_RE = re.compile(r"^v?([0-9]+)$")


def version_label(name: str, number: int) -> str:
    return f"{name}@v{number}"


def parse_ref(text: str, default_name: str = DEFAULT_MODEL) -> Ref:
    """Parse a reference string (see the module docstring); a malformed one is a :class:`BadInputError`."""
    raw = str(text).strip()
    if not raw:
        raise BadInputError("empty reference; expected e.g. 7, v7, @champion, policy@v7 or sha256:<prefix>")
    if raw.startswith("sha256:"):
        prefix = raw[7:].lower()
        if not re.fullmatch(r"[0-9a-f]{4,64}", prefix):
            raise BadInputError(f"reference {raw!r}: a sha256 prefix has 4 to 64 hex digits")
        return Ref(default_name, sha_prefix=prefix, text=raw)
    name, sep, rest = raw.partition("@")
    if not sep:
        m = _VERSION_RE.match(raw)
        if not m:
            raise BadInputError(f"reference {raw!r}: expected a version (7, v7), an alias (@champion), "
                                    "name@alias, name@v7 or sha256:<prefix>")
        return Ref(default_name, number=int(m.group(1)), text=raw)
    name = name or default_name
    if not _NAME_RE.match(name):
        raise BadInputError(f"reference {raw!r}: model name {name!r} must match {NAME_PATTERN}")
    if not rest:
        raise BadInputError(f"reference {raw!r}: nothing after '@'; expected an alias or a version")
    m = _VERSION_RE.match(rest)
    if m:
        return Ref(name, number=int(m.group(1)), text=raw)
    if not _NAME_RE.match(rest):
        raise BadInputError(f"reference {raw!r}: alias {rest!r} must match {NAME_PATTERN}")
    return Ref(name, alias=rest, text=raw)


def check_alias_name(alias: str) -> str:
    if not _NAME_RE.match(alias) or _VERSION_RE.match(alias):
        raise BadInputError(f"alias name {alias!r}: expected lower-case letters, digits, '_', '-' or '.', "
                            "not a version number")
    return alias


def whoami() -> str:
    """``user@host`` of this process: who moved an alias, for the history."""
    import getpass
    import os

    try:
        return f"{getpass.getuser()}@{os.uname().nodename}"
    except (OSError, KeyError):  # pragma: no cover
        return "unknown"


def code_version() -> str:
    """The producing code's version: ``git:<commit>[+dirty]`` inside a git checkout, else the package version."""
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        if commit:
            return f"git:{commit}{'+dirty' if dirty else ''}"
    except (OSError, subprocess.SubprocessError):
        pass
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"corevla=={version('corevla')}"
    except PackageNotFoundError:
        return "unknown"


# -- the protocol ---------------------------------------------------------------------------
class Registry(Protocol):
    """What every role may ask of the registry, locally or over zenoh."""

    def publish(self, weights: bytes, spec: dict[str, Any], draft: VersionDraft) -> VersionRecord:
        """Store the weights (safetensors bytes of ``spec``'s network) as the model's next version."""

    def resolve(self, ref: str) -> VersionRecord: ...

    def versions(self, name: str | None = None) -> list[VersionRecord]: ...

    def lineage(self, ref: str) -> Lineage: ...

    def search(self, query: SearchQuery) -> list[VersionRecord]: ...

    def diff(self, a: str, b: str) -> dict[str, Any]: ...

    def aliases(self, name: str | None = None) -> dict[str, str]: ...

    def set_alias(self, alias: str, ref: str, *, expect: str | None = None, force: bool = False,
                  via_promotion: bool = False, by: str = "", why: str = "") -> AliasMove: ...

    def alias_history(self, alias: str, name: str = DEFAULT_MODEL) -> list[AliasMove]: ...

    def alias_at(self, alias: str, at: float, name: str = DEFAULT_MODEL) -> VersionRecord | None: ...

    def annotate_gate(self, ref: str, gate: GateAnnotation) -> VersionRecord: ...

    def blob(self, sha256: str) -> bytes: ...

    def verify(self) -> VerifyReport: ...

    def gc(self, *, dry_run: bool = True, keep_days: float | None = None) -> GcReport: ...

    def close(self) -> None: ...


def diff_records(a: VersionRecord, b: VersionRecord) -> dict[str, Any]:
    """Config, hyper-parameter, spec and metric differences between two versions.

    Returns ``{"a": label, "b": label, "config": {...}, "hyperparams": {...}, "spec": {...},
    "metrics": {key: {"a": x, "b": y, "delta": y - x}}, "tags": {...}}``; each section maps a
    dotted key to ``{"a": ..., "b": ...}`` for the keys whose values differ.
    """

    def flat(d: Any, prefix: str = "") -> dict[str, Any]:
        if isinstance(d, dict):
            outd: dict[str, Any] = {}
            for k, v in d.items():
                outd.update(flat(v, f"{prefix}{k}."))
            return outd
        return {prefix[:-1]: d}

    def section(x: dict, y: dict) -> dict[str, Any]:
        fx, fy = flat(x), flat(y)
        return {k: {"a": fx.get(k), "b": fy.get(k)} for k in sorted(set(fx) | set(fy)) if fx.get(k) != fy.get(k)}

    metrics = section(a.metrics, b.metrics)
    for v in metrics.values():
        if isinstance(v["a"], (int, float)) and isinstance(v["b"], (int, float)) and not isinstance(v["a"], bool):
            v["delta"] = v["b"] - v["a"]
    return {"a": a.label, "b": b.label, "config": section(a.config, b.config),
            "hyperparams": section(a.hyperparams, b.hyperparams), "spec": section(a.spec, b.spec),
            "metrics": metrics, "tags": section(a.tags, b.tags),
            "parents": {"a": a.parents, "b": b.parents}, "producer": {"a": a.producer, "b": b.producer}}


def load_policy(registry: Registry, ref: str):
    """Resolve ``ref``, download its weights (hash-checked) and build the network.

    Returns (network in eval mode, its :class:`VersionRecord`).
    """
    from corevla.policy.checkpoint import net_from_bytes
    from corevla.policy.network import PolicySpec

    record = registry.resolve(ref)
    if record.pruned_at is not None:
        raise CorevlaError(f"{record.label} was garbage-collected; its weights are gone")
    data = registry.blob(record.weights_sha256)
    net = net_from_bytes(PolicySpec.model_validate(record.spec), data, record.weights_sha256, where=record.label)
    return net, record

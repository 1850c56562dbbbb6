"""The shape of the house: imports point from the roles to the shared contracts, the wiring is in
one place, every error has its own exit code, and the contracts keep their promises."""

from __future__ import annotations

import ast
import random
import threading
import time
from pathlib import Path

import pytest

from corevla.errors import CorevlaError, ExitCode, NotFoundError, error_from_wire, error_kinds
from tests.conftest import REPO

PROJECT = ("corevla", "actors", "takeover", "registry", "learner", "orchestrator", "cli")
ROLES = ("actors", "takeover", "registry", "learner")
WIRING = "orchestrator/wiring.py"


def _imports(path: Path) -> set[str]:
    """The project packages a module imports, at the top or inside functions."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found |= {n.split(".")[0] for n in names if n.split(".")[0] in PROJECT}
    return found


def _modules(package: str) -> list[Path]:
    return sorted((REPO / package).rglob("*.py"))


def test_roles_import_only_the_shared_contracts():
    bad = []
    for role in ROLES:
        for path in _modules(role):
            other = _imports(path) - {"corevla", role}
            if other:
                bad.append(f"{path.relative_to(REPO)} imports {sorted(other)}")
    for path in _modules("corevla"):
        other = _imports(path) - {"corevla"}
        if other:
            bad.append(f"{path.relative_to(REPO)} (a shared contract) imports {sorted(other)}")
    assert not bad, "roles may import only corevla (the shared contracts) and themselves:\n" + "\n".join(bad)


def test_the_wiring_is_in_one_place():
    """Only orchestrator/wiring.py builds roles; the orchestrator's other modules go through it,
    and nothing below the command line imports the command line."""
    bad = []
    for path in _modules("orchestrator"):
        rel = str(path.relative_to(REPO))
        allowed = set(PROJECT) - {"cli"} if rel == WIRING else {"corevla", "orchestrator"}
        other = _imports(path) - allowed
        if other:
            bad.append(f"{rel} imports {sorted(other)}")
    for package in ("corevla", *ROLES):
        for path in _modules(package):
            if "cli" in _imports(path):
                bad.append(f"{path.relative_to(REPO)} imports the command line")
    assert not bad, "\n".join(bad)


def test_every_role_has_a_builder_in_the_wiring():
    from orchestrator import wiring

    for name in ("open_registry", "open_queue", "open_queue_store", "build_queue_service", "build_registry_service",
                 "build_actor", "build_worker", "build_learner", "serve_queue", "serve_registry", "run_actor_role",
                 "run_worker_role", "run_learner_role"):
        assert callable(getattr(wiring, name)), name


# -- errors ---------------------------------------------------------------------------------
def _error_classes() -> list[type[CorevlaError]]:
    import importlib

    for module in ("corevla.registry_api", "corevla.takeover", "learner.train"):  # their classes register on import
        importlib.import_module(module)
    return list(error_kinds().values())


def test_no_two_kinds_of_error_share_an_exit_code():
    """Each code of the table belongs to one class; a subclass that keeps its parent's code is the
    same kind of error (a ConfigError is bad input)."""
    codes: dict[int, list[str]] = {}
    for cls in _error_classes():
        if "exit_code" in cls.__dict__:
            codes.setdefault(int(cls.exit_code), []).append(cls.__name__)
    assert all(len(names) == 1 for names in codes.values()), codes
    verdicts = {ExitCode.OK, ExitCode.GATE_INCONCLUSIVE}  # the gate's verdicts (reject is FAILED)
    assert sorted(codes) == sorted(int(c) for c in ExitCode if c not in verdicts)


def test_errors_cross_the_wire_as_themselves():
    from corevla.registry_api import AliasConflictError

    for exc in (NotFoundError("reference", "v9", ["policy@v1"]), AliasConflictError("moved", "policy@champion", "v2"),
                CorevlaError("plain")):
        back = error_from_wire(exc.to_wire())
        assert type(back) is type(exc) and str(back) == str(exc) and back.exit_code == exc.exit_code
    assert error_from_wire({"type": "alias_conflict", "message": "m", "current": "v3"}).current == "v3"
    assert type(error_from_wire({"type": "from-the-future", "message": "m"})) is CorevlaError


def test_checking_a_config_and_listing_the_families_import_no_simulator():
    """Every command loads the config; one that drives nothing (registry, queue, db, --help)
    must not pay for importing highway-env and its plotting and data-frame libraries."""
    import subprocess
    import sys

    code = ("import sys; from corevla.config import load_config; from corevla.scenarios import ScenarioSuite; "
            "load_config(None, ['actor.policy=idm', 'scenarios.mix={cut-in: 1}']); ScenarioSuite.default().names(); "
            "import cli; print(sorted(m for m in ('highway_env', 'gymnasium', 'torch', 'matplotlib', 'pandas') "
            "if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


# -- the retry helper -------------------------------------------------------------------------
def test_retry_backs_off_with_jitter_and_gives_up_at_the_deadline():
    from corevla.retry import Stopped, backoff_delays, retry

    delays = [d for d, _ in zip(backoff_delays(0.1, 1.0, random.Random(7)), range(40))]
    assert all(0.0 <= d <= min(1.0, 0.1 * 2 ** k) for k, d in enumerate(delays))
    assert len(set(round(d, 6) for d in delays)) == len(delays)  # jittered: no two clients in lock step
    calls = []

    def flaky():
        calls.append(time.monotonic())
        if len(calls) < 4:
            raise ConnectionError("not yet")
        return "ok"

    assert retry(flaky, on=(ConnectionError,), base_s=0.01, cap_s=0.02) == "ok" and len(calls) == 4
    t0 = time.monotonic()
    with pytest.raises(ConnectionError):
        retry(lambda: (_ for _ in ()).throw(ConnectionError("down")), on=(ConnectionError,), max_wait_s=0.2,
              base_s=0.05, cap_s=0.05)
    assert 0.15 < time.monotonic() - t0 < 2.0
    stop = threading.Event()
    stop.set()
    with pytest.raises(Stopped):
        retry(lambda: (_ for _ in ()).throw(ConnectionError("down")), on=(ConnectionError,), stop=stop)
    with pytest.raises(KeyError):  # not a retryable error: at once
        retry(lambda: {}["x"], on=(ConnectionError,))

"""Shared fixtures: the default suite, the ``corevla`` command, and clear-road envs.

Nothing here is mocked: envs are real highway-env episodes, the CLI runs as a real
subprocess, files are real files under ``tmp_path``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from corevla.scenarios.suite import ScenarioSuite, deep_merge
from orchestrator.bench import Suite

#: The gate's settings of the paired design at ten-point margins everywhere, as before the
#: census and the per-kind margins: for the tests of the paired cells' own logic.
TEN_POINTS = Suite.model_validate({"gate": {"margins": {"success": 0.1, "driving_score": 0.1}, "nominal_margins": None,
                                            "nominal_reject_margins": None, "census": {"seeds": 0}}}).gate

if "PYTEST_XDIST_WORKER" in os.environ:
    # One torch thread a process: the workers (one a core) and the processes they start share the
    # cores already, and torch's own threads on top of them made its steps 2-3x slower here.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(int(os.environ["OMP_NUM_THREADS"]))

REPO = Path(__file__).resolve().parents[1]
#: The console script of the editable install, next to the interpreter running the tests.
COREVLA = str(Path(sys.executable).with_name("corevla"))


def stop_rerun_server(server: subprocess.Popen, timeout_s: float = 30.0) -> bool:
    """Stop a ``rerun --save`` server so that it finishes its file: SIGINT, then SIGTERM (a pytest
    worker may leave SIGINT ignored in its children), each given ``timeout_s``; killed after that.
    Whether it exited on a signal it could handle."""
    import signal

    for sig in (signal.SIGINT, signal.SIGTERM):
        server.send_signal(sig)
        try:
            server.wait(timeout=timeout_s)
            return True
        except subprocess.TimeoutExpired:
            continue
    server.kill()
    server.wait()
    return False


def squash(text: str) -> str:
    """Collapse all whitespace (rich may wrap long lines on stderr) into single spaces."""
    return " ".join(text.split())


@pytest.fixture(scope="session")
def suite() -> ScenarioSuite:
    return ScenarioSuite.default()


def _cli_env(extra: dict | None = None) -> dict:
    env = dict(os.environ, NO_COLOR="1", COLUMNS="200", PYTHONUNBUFFERED="1")
    env.update(extra or {})
    return env


@pytest.fixture
def cli(tmp_path):
    """Run ``corevla ARGS...`` as a subprocess in ``tmp_path``; returns the CompletedProcess."""

    def run(*args, timeout: float = 120, env: dict | None = None, cwd: Path | None = None):
        return subprocess.run([COREVLA, *map(str, args)], capture_output=True, text=True, timeout=timeout,
                              cwd=cwd or tmp_path, env=_cli_env(env))

    return run


@pytest.fixture
def cli_popen(tmp_path):
    """Start ``corevla ARGS...`` without waiting; every process still running at teardown is killed."""
    procs: list[subprocess.Popen] = []

    def start(*args, env: dict | None = None, cwd: Path | None = None) -> subprocess.Popen:
        p = subprocess.Popen([COREVLA, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, cwd=cwd or tmp_path, env=_cli_env(env))
        procs.append(p)
        return p

    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)


@pytest.fixture
def clear_env(suite):
    """Factory of highway-dense envs with no traffic: an empty four-lane road with only the ego.

    Keyword arguments are merged into the env config (e.g. ``ego={"speed": 25.0, "lane": 1}``).
    """
    envs = []

    def make(seed: int = 0, **overrides):
        fam = suite.get("highway-dense")
        cfg = fam.env_config(seed, deep_merge({"traffic": {"count": 0}}, overrides))
        env, _ = fam.make_env(seed, config=cfg)
        envs.append(env)
        assert env.road.vehicles == [env.vehicle] and not env.road.objects
        return env

    yield make
    for env in envs:
        env.close()


@pytest.fixture(scope="session")
def profile_prestage(tmp_path_factory) -> Path:
    """The test profile's pre-stage (``corevla pretrain --config configs/test-profile.yaml``) in a
    workdir of its own, made once a session: v1 as champion, and its demonstrations. Tests copy
    its ``registry`` and ``learner/demos``, never write into it."""
    wd = tmp_path_factory.mktemp("profile-prestage")
    r = subprocess.run([COREVLA, "pretrain", "--config", REPO / "configs" / "test-profile.yaml", "--workdir", wd,
                        "--json"], capture_output=True, text=True, timeout=600, env=_cli_env())
    assert r.returncode == 0, r.stderr[-3000:]
    return wd



# -- PostgreSQL (the scale-out backends) ----------------------------------------------------------
#: the server the PostgreSQL tests use (trust auth on loopback, as CI has); override with the
#: environment variable, e.g. postgresql://user@db.example:5432/corevla_test
PG_URL = os.environ.get("COREVLA_TEST_PG_URL", "postgresql://postgres@127.0.0.1:5432/test")


def pg_unreachable() -> str | None:
    """Why the test server cannot be used (None: it answers)."""
    try:
        import psycopg
    except ImportError:
        return "psycopg is not installed (pip install -e '.[test]')"
    try:
        with psycopg.connect(PG_URL, connect_timeout=3) as conn:
            conn.execute("SELECT 1")
    except psycopg.Error as exc:
        return f"no PostgreSQL answers at {PG_URL} ({type(exc).__name__}: {str(exc).strip()[:200]}); set " \
               "COREVLA_TEST_PG_URL to a server where tests may create and drop schemas"
    return None


class PgSchema:
    """A fresh PostgreSQL schema for one test, migrated for ``schema`` on demand, dropped after."""

    def __init__(self, name: str) -> None:
        self.url, self.name = PG_URL, name

    def migrate(self, schema):
        from corevla.sql import migrate

        return migrate(self.url, self.name, schema)

    def open(self, schema, **kw):
        """A :class:`corevla.sql.PostgresDatabase` on this schema (migrated first)."""
        from corevla.sql import PostgresDatabase

        self.migrate(schema)
        return PostgresDatabase(self.url, self.name, schema, **kw)

    def sets(self, store: str) -> list[str]:
        """The ``--set`` overrides that put ``store`` ("queue" or "registry") on this schema."""
        return [f"{store}.backend=postgres", f"{store}.postgres.url={self.url}", f"{store}.postgres.db_schema={self.name}"]


@pytest.fixture
def pg_schema():
    why = pg_unreachable()
    if why:
        pytest.skip(why)
    import uuid

    from corevla.sql import drop_schema

    s = PgSchema(f"t_{uuid.uuid4().hex[:12]}")
    yield s
    drop_schema(PG_URL, s.name)

"""Authenticated roles with access control, over TLS: a real router, real services, real clients.

The router listens on ``tls/127.0.0.1:<port>`` with a certificate of a CA made here (openssl),
a user/password file and the role ACL of :mod:`corevla.security`; the queue and the registry
serve through it with their own credentials; each test opens a client as one role and shows
what that role may and may not do.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest

from corevla import security
from corevla.config import CorevlaConfig, ZenohSection, ZenohTls
from corevla.episode.rollout import run_episode
from corevla.errors import ConfigError, NotFoundError, ServiceUnavailable
from corevla.policy.builtin import make_policy
from corevla.policy.checkpoint import weights_bytes
from corevla.policy.network import PolicySpec, build_policy
from corevla.queue_client import QueueClient
from corevla.registry_api import VersionDraft
from corevla.registry_client import RemoteRegistry
from corevla.scenarios.suite import ScenarioSuite
from corevla.transport import Keys, free_port, open_client, open_session
from orchestrator import wiring

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI to make certificates")

USERS = {"queue": "q-pw", "registry": "r-pw", "actor-1": "a-pw", "worker-1": "w-pw", "learner": "l-pw",
         "controller": "c-pw", "admin": "adm-pw"}
RUN = "sec"


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_ca(d: Path, name: str) -> tuple[Path, Path]:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-days", "2",
             "-subj", f"/CN={name}", "-keyout", f"{name}.key", "-out", f"{name}.pem", cwd=d)
    return d / f"{name}.pem", d / f"{name}.key"


def make_server_cert(d: Path, ca: tuple[Path, Path]) -> tuple[Path, Path]:
    (d / "san.cnf").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-subj", "/CN=router",
             "-keyout", "router.key", "-out", "router.csr", cwd=d)
    _openssl("x509", "-req", "-in", "router.csr", "-CA", str(ca[0]), "-CAkey", str(ca[1]), "-CAcreateserial",
             "-days", "2", "-extfile", "san.cnf", "-out", "router.pem", cwd=d)
    return d / "router.pem", d / "router.key"


class Bus:
    """A TLS router with users and the role ACL, the queue and registry services behind it."""

    def __init__(self, d: Path) -> None:
        self.dir = d
        self.ca = make_ca(d, "ca")
        self.rogue_ca = make_ca(d, "rogue")
        cert, key = make_server_cert(d, self.ca)
        users = d / "users.txt"
        users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        self.router = open_session("router", listen=[self.endpoint], security=ZenohSection(
            tls=ZenohTls(cert=cert, key=key), users_file=users))
        for user, pw in USERS.items():
            os.environ[self.env(user)] = pw
        self.stop = threading.Event()
        ready = {"queue": threading.Event(), "registry": threading.Event()}
        self.threads = [
            threading.Thread(target=wiring.serve_queue, args=(self.cfg("queue"),), daemon=True,
                             kwargs=dict(connect=[self.endpoint], stop=self.stop,
                                         on_ready=lambda _m: ready["queue"].set())),
            threading.Thread(target=wiring.serve_registry, args=(self.cfg("registry"),), daemon=True,
                             kwargs=dict(connect=[self.endpoint], stop=self.stop,
                                         on_ready=lambda _m: ready["registry"].set()))]
        for t in self.threads:
            t.start()
        for what, ev in ready.items():
            assert ev.wait(60), f"the {what} service did not come up through the secure router"

    @staticmethod
    def env(user: str) -> str:
        return "COREVLA_TEST_PW_" + user.upper().replace("-", "_")

    def zenoh(self, user: str | None, *, ca: Path | None = None) -> ZenohSection:
        return ZenohSection(connect=[self.endpoint], tls=ZenohTls(root_ca=ca or self.ca[0]), user=user,
                            password_env=self.env(user or "nobody"))

    def cfg(self, user: str) -> CorevlaConfig:
        return CorevlaConfig.model_validate({"run": {"name": RUN, "workdir": str(self.dir / user)},
                                             "zenoh": self.zenoh(user).model_dump(mode="json")})

    def client(self, user: str):
        return open_client([self.endpoint], timeout=10, security=self.zenoh(user))

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(timeout=20)
        self.router.close()
        for user in USERS:
            os.environ.pop(self.env(user), None)


@pytest.fixture(scope="module")
def bus(tmp_path_factory):
    b = Bus(tmp_path_factory.mktemp("secure-bus"))
    yield b
    b.close()


@pytest.fixture(scope="module")
def failure():
    """A real flagged episode (idm in cut-in, collection seed 0) for the actor to submit."""
    res = run_episode(ScenarioSuite.default().get("cut-in"), 0, make_policy("idm"), CorevlaConfig().detectors)
    assert res.failure_report is not None
    return res.failure_report


KEYS = Keys("corevla", RUN)


def registry_of(session) -> RemoteRegistry:
    return RemoteRegistry(session, KEYS, timeout=3.0)


def queue_of(session) -> QueueClient:
    return QueueClient(session, KEYS, timeout=3.0)


WEIGHTS = weights_bytes(build_policy(PolicySpec(), seed=0))
SPEC = PolicySpec().model_dump(mode="json")


def test_a_client_without_credentials_or_with_a_wrong_password_is_refused(bus):
    with pytest.raises(ConfigError, match="cannot open a zenoh session"):
        open_session("client", connect=[bus.endpoint], security=bus.zenoh(None))
    os.environ["COREVLA_TEST_PW_BAD"] = "not-the-password"
    try:
        with pytest.raises(ConfigError, match="refused this session's credentials"):
            open_session("client", connect=[bus.endpoint],
                         security=bus.zenoh("actor-1").model_copy(update={"password_env": "COREVLA_TEST_PW_BAD"}))
    finally:
        del os.environ["COREVLA_TEST_PW_BAD"]


def test_a_tls_client_trusting_another_ca_is_refused(bus):
    with pytest.raises(ConfigError, match="cannot open a zenoh session"):
        open_session("client", connect=[bus.endpoint], security=bus.zenoh("admin", ca=bus.rogue_ca[0]))
    s = open_session("client", connect=[bus.endpoint], security=bus.zenoh("admin"))  # the right CA: admitted
    try:
        assert registry_of(s).versions("policy") == []
    finally:
        s.close()


def test_an_unset_password_is_a_clear_error_at_once(bus):
    with pytest.raises(ConfigError, match="COREVLA_TEST_PW_NOBODY"):
        open_client([bus.endpoint], timeout=30, security=bus.zenoh(None).model_copy(update={"user": "nobody"}))


def test_an_actor_submits_and_reads_but_cannot_publish_move_an_alias_or_claim(bus, failure):
    actor, admin = bus.client("actor-1"), bus.client("admin")
    try:
        q, reg = queue_of(actor), registry_of(actor)
        assert q.ping()
        ack = q.submit(failure)
        assert ack.item_id == failure.episode_id and ack.created
        assert queue_of(admin).stats().depth.get("pending", 0) >= 1
        assert isinstance(reg.versions("policy"), list)  # reading is allowed: an answer, not a timeout
        with pytest.raises(NotFoundError):
            reg.resolve("policy@champion")
        with pytest.raises(ServiceUnavailable, match="did not answer"):
            reg.publish(WEIGHTS, SPEC, VersionDraft(producer="actor"))
        v1 = registry_of(admin).publish(WEIGHTS, SPEC, VersionDraft(producer="admin"))
        with pytest.raises(ServiceUnavailable, match="did not answer"):
            reg.set_alias("champion", v1.label, expect="none")
        with pytest.raises(ServiceUnavailable, match="did not answer"):
            q.claim("worker-1", "oracle")
        assert "policy@champion" not in registry_of(admin).aliases("policy")
        assert queue_of(admin).stats().depth.get("pending", 0) >= 1  # nothing was claimed
    finally:
        actor.close()
        admin.close()


def test_only_the_learner_publishes_and_only_the_controller_moves_champion(bus):
    learner, controller, worker = bus.client("learner"), bus.client("controller"), bus.client("worker-1")
    try:
        with pytest.raises(ServiceUnavailable, match="did not answer"):
            registry_of(worker).publish(WEIGHTS, SPEC, VersionDraft(producer="worker"))
        with pytest.raises(ServiceUnavailable, match="did not answer"):
            registry_of(controller).publish(WEIGHTS, SPEC, VersionDraft(producer="controller"))
        rec = registry_of(learner).publish(weights_bytes(build_policy(PolicySpec(), seed=1)), SPEC,
                                           VersionDraft(producer="learner"))
        assert registry_of(controller).resolve(rec.label).producer == "learner"
        with pytest.raises(ServiceUnavailable, match="did not answer"):
            registry_of(learner).set_alias("champion", rec.label, expect="none")
        with pytest.raises(ServiceUnavailable, match="did not answer"):
            registry_of(worker).set_alias("champion", rec.label, expect="none")
        move = registry_of(controller).set_alias("champion", rec.label, expect="none", by="controller")
        assert move.to_version == rec.label and move.from_version is None
        assert registry_of(worker).resolve("policy@champion").label == rec.label  # workers read the registry
    finally:
        for s in (learner, controller, worker):
            s.close()


def test_a_worker_claims_and_answers_but_cannot_submit(bus, failure):
    worker = bus.client("worker-1")
    try:
        q = queue_of(worker)
        with pytest.raises(ServiceUnavailable, match="did not answer"):
            q.submit(failure.model_copy(update={"episode_id": "from-a-worker"}))
        claim = q.claim("worker-1", "oracle")
        assert claim is not None and claim.item_id  # the actor's submission, claimed through the ACL
        assert q.release(claim.lease_id).id == claim.item_id
    finally:
        worker.close()


def test_liveliness_crosses_the_acl(bus):
    actor, controller = bus.client("actor-1"), bus.client("controller")
    try:
        token = actor.liveliness().declare_token(KEYS.alive("actor", "actor-1"))
        deadline, seen = time.monotonic() + 5, []
        while not seen and time.monotonic() < deadline:
            seen = [r for r in controller.liveliness().get(KEYS.alive("actor", "*"), timeout=1.0) if r.ok]
        assert seen, "the controller does not see the actor's liveliness token through the ACL"
        token.undeclare()
    finally:
        actor.close()
        controller.close()


# -- pure logic -----------------------------------------------------------------------------------
def test_role_names_and_users_files_are_checked(tmp_path):
    assert security.role_of("actor-site2-7") == "actor"
    with pytest.raises(ConfigError, match="'intruder'.*not one of"):
        security.role_of("intruder")
    bad = tmp_path / "users.txt"
    bad.write_text("actor-1:pw\nno-colon-here\nghost:pw\n\n")
    with pytest.raises(ConfigError) as info:
        security.read_users(bad)
    assert len(info.value.problems) == 2 and ":2:" in info.value.problems[0] and "ghost" in info.value.problems[1]
    with pytest.raises(ConfigError, match="not a file"):
        security.read_users(tmp_path / "missing.txt")


def test_the_acl_denies_by_default_and_grants_each_role_only_its_keys():
    acl = security.access_control("corevla", ["actor-1", "learner", "controller"])
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    actor_queries = rules["actor-send-query"]["key_exprs"]
    assert "corevla/*/queue/rpc/submit" in actor_queries and "corevla/*/queue/rpc/claim" not in actor_queries
    assert not any(k.endswith(("publish", "set_alias", "upload/*")) for k in actor_queries)
    assert "corevla/*/registry/rpc/publish" in rules["learner-send-query"]["key_exprs"]
    assert not any("set_alias" in k for k in rules["learner-send-query"]["key_exprs"])
    controller = rules["controller-send-query"]["key_exprs"]
    assert "corevla/*/registry/rpc/set_alias" in controller and "corevla/*/registry/rpc/publish" not in controller
    assert {s["id"] for s in acl["subjects"]} == {"actor", "learner", "controller"}

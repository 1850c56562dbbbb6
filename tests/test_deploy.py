"""deploy/: the Kubernetes manifests and the compose file validate against their published
schemas (kubernetes-validate, strict; check-jsonschema's vendored compose-spec; the docker CLI's
`docker compose config` where the compose plugin is present), every role they start is a real
command, and a role's health check answers for a running role and not for a missing one."""

from __future__ import annotations

import copy
import shutil
import subprocess
import time
from pathlib import Path

import kubernetes_validate
import pytest
import yaml
from typer.testing import CliRunner

from cli import app
from corevla.transport import free_port
from tests.conftest import COREVLA, REPO

K8S = REPO / "deploy" / "k8s"
COMPOSE = REPO / "deploy" / "compose.yaml"
K8S_VERSION = "1.31"  # a version the manifests must hold for (apps/v1, no beta APIs)


def _docs(text: str) -> list[dict]:
    return [d for d in yaml.safe_load_all(text) if d]


def _base() -> list[dict]:
    docs = []
    for name in yaml.safe_load((K8S / "base" / "kustomization.yaml").read_text())["resources"]:
        docs += _docs((K8S / "base" / name).read_text())
    return docs


def _containers(doc: dict) -> list[dict]:
    return doc.get("spec", {}).get("template", {}).get("spec", {}).get("containers", [])


def test_the_kubernetes_manifests_validate_strictly_and_start_every_role():
    docs = _base()
    for doc in docs:
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)
    kinds = {(d["kind"], d["metadata"]["name"]) for d in docs}
    assert {("StatefulSet", "corevla-queue"), ("StatefulSet", "corevla-registry"), ("StatefulSet", "corevla-controller"),
            ("Deployment", "corevla-actor"), ("Deployment", "corevla-oracle"), ("Deployment", "corevla-learner"),
            ("Deployment", "corevla-router"), ("Service", "corevla-router")} <= kinds
    for d in docs:
        if d["kind"] == "StatefulSet":  # the stateful services keep their state on persistent volumes
            assert d["spec"]["volumeClaimTemplates"][0]["spec"]["accessModes"] == ["ReadWriteOnce"]
        for c in _containers(d):
            if c["name"] != "router":  # readiness from the role's own liveliness token
                probe = c["readinessProbe"]["exec"]["command"]
                assert probe[:3] == ["corevla", "health", "--role"] and "tcp/corevla-router:7447" in probe
    # The validator is not vacuous: an unknown field and a wrong type are refused.
    bad = copy.deepcopy(next(d for d in docs if d["kind"] == "Deployment"))
    bad["spec"]["replicaz"] = 2
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, K8S_VERSION, strict=True)
    bad = copy.deepcopy(next(d for d in docs if d["kind"] == "Deployment"))
    bad["spec"]["replicas"] = "many"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, K8S_VERSION, strict=True)


def test_the_gpu_overlay_renders_and_validates():
    if shutil.which("kubectl") is None:
        pytest.skip("kubectl is not installed: the kustomize overlay is rendered by `kubectl kustomize`")
    r = subprocess.run(["kubectl", "kustomize", str(K8S / "gpu")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    docs = _docs(r.stdout)
    for doc in docs:
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)
    [learner] = [c for d in docs if d["metadata"]["name"] == "corevla-learner" for c in _containers(d)]
    assert learner["resources"]["limits"] == {"nvidia.com/gpu": 1} and "learner.device=cuda" in learner["args"]


def _role_commands() -> list[list[str]]:
    cmds = [c["args"] for d in _base() for c in _containers(d)]
    compose = yaml.safe_load(COMPOSE.read_text())
    cmds += [s["command"] for s in compose["services"].values()]
    return cmds


def test_the_compose_file_validates_and_runs_every_role(tmp_path):
    r = subprocess.run([str(Path(COREVLA).with_name("check-jsonschema")), "--builtin-schema", "vendor.compose-spec",
                        str(COMPOSE)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    compose = yaml.safe_load(COMPOSE.read_text())
    services = compose["services"]
    assert {"router", "queue", "registry", "learner", "controller", "actor", "oracle"} <= set(services)
    for name in ("queue", "registry", "controller"):  # stateful: a named volume at /data
        [vol] = services[name]["volumes"]
        assert vol.endswith(":/data") and vol.split(":")[0] in compose["volumes"]
    assert services["actor"]["deploy"]["replicas"] >= 1 and "auto" in services["actor"]["command"]
    bad = copy.deepcopy(compose)  # the schema check is not vacuous: an unknown service key is refused
    bad["services"]["queue"]["restrt"] = "always"
    (tmp_path / "compose.yaml").write_text(yaml.safe_dump(bad))
    r = subprocess.run([str(Path(COREVLA).with_name("check-jsonschema")), "--builtin-schema", "vendor.compose-spec",
                        str(tmp_path / "compose.yaml")], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "restrt" in r.stdout + r.stderr
    has_compose = shutil.which("docker") and subprocess.run(["docker", "compose", "version"], capture_output=True,
                                                             timeout=30).returncode == 0
    if has_compose:
        r = subprocess.run(["docker", "compose", "-f", str(COMPOSE), "config", "--quiet"], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0, r.stderr


def test_every_role_the_deployments_start_is_a_command_that_parses():
    seen = set()
    for args in _role_commands():
        words = [a for a in args if not a.startswith("-")]
        key = tuple(words[:2]) if words[0] in ("queue", "registry", "learner") else (words[0],)
        if key in seen:
            continue
        seen.add(key)
        r = CliRunner().invoke(app, [*key, "--help"], env={"COLUMNS": "200", "NO_COLOR": "1"})
        assert r.exit_code == 0, (key, r.output)
        for opt in (a.split("=")[0] for a in args if a.startswith("--")):
            assert opt in r.output, (key, opt)  # every option the manifests pass exists
    assert {("router",), ("queue", "serve"), ("registry", "serve"), ("learner", "serve"), ("run",), ("actor",),
            ("takeover",)} <= seen



def test_the_health_check_answers_for_a_running_role_only(cli, cli_popen, tmp_path):
    port = free_port()
    router = cli_popen("router", "--listen", f"tcp/127.0.0.1:{port}")
    endpoint = f"tcp/127.0.0.1:{port}"
    queue = cli_popen("queue", "serve", "--connect", endpoint, "--workdir", tmp_path / "q")
    deadline = time.time() + 60
    while True:
        r = cli("health", "--role", "queue", "--connect", endpoint, "--timeout", "2", "--json")
        if r.returncode == 0 or time.time() > deadline:
            break
    assert r.returncode == 0, r.stderr
    assert '"alive":["queue-0"]' in r.stdout.replace(" ", "")
    r = cli("health", "--role", "learner", "--connect", endpoint, "--timeout", "1")
    assert r.returncode == 10 and "no learner role" in r.stderr
    queue.terminate()
    queue.wait(timeout=30)
    deadline = time.time() + 30
    while time.time() < deadline:  # the token goes with the process
        r = cli("health", "--role", "queue", "--connect", endpoint, "--timeout", "1")
        if r.returncode == 10:
            break
    assert r.returncode == 10, r.stdout
    router.terminate()
    router.wait(timeout=30)
    r = cli("health", "--role", "queue", "--connect", endpoint, "--timeout", "1")
    assert r.returncode == 10 and "no router answers" in " ".join(r.stderr.split())
    r = cli("health", "--role", "nobody", "--connect", endpoint)
    assert r.returncode == 2 and "expected one of" in r.stderr

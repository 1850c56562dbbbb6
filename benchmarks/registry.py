"""Registry benchmark: alias resolution and checkpoint fetch over zenoh, publish throughput.

Measures, on loopback:

- resolving ``@champion`` through the registry service (p50 / p99; target p99 < 5 ms);
- fetching a ~10 MB checkpoint's weights over zenoh (target < 100 ms) and from the local
  store, both hash-checked;
- publish throughput of small models with two concurrent publisher processes, into one
  local store and through the service.

Writes ``benchmarks/results/registry.{json,md}``.

    python benchmarks/registry.py [--resolves 2000] [--fetches 20] [--publishes 100]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from corevla.policy.checkpoint import weights_bytes  # noqa: E402
from corevla.policy.network import PolicySpec, build_policy  # noqa: E402
from corevla.registry_api import VersionDraft, load_policy  # noqa: E402
from corevla.registry_client import RemoteRegistry  # noqa: E402
from corevla.transport import Keys, free_port, open_session  # noqa: E402
from corevla.config import load_config  # noqa: E402
from orchestrator.wiring import build_registry_service, open_registry_store  # noqa: E402
from registry.store import RegistryStore  # noqa: E402

PUBLISHER = """
import sys, json, time
from corevla.policy.checkpoint import weights_bytes
from corevla.policy.network import PolicySpec, build_policy
from corevla.registry_api import VersionDraft
mode, where, run, n, tag = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]
if mode == "local":
    from registry.store import RegistryStore
    reg = RegistryStore(where)
else:
    from corevla.registry_client import RemoteRegistry
    from corevla.transport import Keys, open_session
    session = open_session("client", connect=[where])
    reg = RemoteRegistry(session, Keys("corevla", run))
    for _ in range(200):
        try:
            reg.ping(); break
        except Exception:
            time.sleep(0.05)
spec = PolicySpec()
blobs = [weights_bytes(build_policy(spec, seed=hash((tag, i)) % 100000)) for i in range(n)]
sys.stdout.write("ready\\n"); sys.stdout.flush()
sys.stdin.readline()  # start together
t0 = time.perf_counter()
for w in blobs:
    reg.publish(w, spec.model_dump(mode="json"), VersionDraft(producer="bc", code_version="bench"))
print(json.dumps({"n": n, "seconds": time.perf_counter() - t0}))
"""


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def two_publishers(mode: str, where: str, run: str, n: int) -> dict:
    procs = [subprocess.Popen([sys.executable, "-c", PUBLISHER, mode, where, run, str(n), tag], cwd=REPO,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for tag in ("a", "b")]
    for p in procs:
        line = p.stdout.readline()
        if line.strip() != "ready":
            raise SystemExit(f"publisher failed to start: {line}{p.stderr.read()}")
    t0 = time.perf_counter()
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    results = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=600)
        if p.returncode != 0:
            raise SystemExit(f"publisher failed: {stderr}")
        results.append(json.loads(stdout.strip().splitlines()[-1]))
    wall = time.perf_counter() - t0
    return {"publishers": 2, "versions": 2 * n, "wall_s": round(wall, 3),
            "versions_per_s": round(2 * n / wall, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--resolves", type=int, default=2000)
    ap.add_argument("--fetches", type=int, default=20)
    ap.add_argument("--publishes", type=int, default=100, help="versions per publisher process")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="corevla-registry-bench-"))
    endpoint, keys = f"tcp/127.0.0.1:{free_port()}", Keys("corevla", "bench")
    cfg = load_config(None, ["run.name=bench", f"registry.root={tmp / 'served'}"], tmp)
    store = open_registry_store(cfg)
    server = open_session("router", listen=[endpoint])
    svc = build_registry_service(cfg, server, store)
    session = open_session("client", connect=[endpoint])
    client = RemoteRegistry(session, keys)
    for _ in range(200):
        try:
            client.ping()
            break
        except Exception:
            time.sleep(0.05)

    small = PolicySpec()
    rec = client.publish(weights_bytes(build_policy(small, seed=0)), small.model_dump(mode="json"), VersionDraft())
    client.set_alias("champion", rec.label)
    for _ in range(100):  # warm-up
        client.resolve("@champion")
    lat = []
    for _ in range(args.resolves):
        t0 = time.perf_counter()
        client.resolve("@champion")
        lat.append((time.perf_counter() - t0) * 1e3)
    resolve = {"n": args.resolves, "p50_ms": round(pct(lat, 0.5), 3), "p99_ms": round(pct(lat, 0.99), 3),
               "max_ms": round(max(lat), 3), "target_p99_ms": 5.0}
    print(f"resolve @champion over zenoh: p50 {resolve['p50_ms']} ms, p99 {resolve['p99_ms']} ms")

    big = PolicySpec(embed_dim=512, hidden=1536)
    data = weights_bytes(build_policy(big, seed=0))
    t0 = time.perf_counter()
    brec = client.publish(data, big.model_dump(mode="json"), VersionDraft(name="big"))
    upload_s = time.perf_counter() - t0
    remote, local, remote_load = [], [], []
    for i in range(args.fetches):
        if i == 0:
            client.blob(brec.weights_sha256)  # first read fills the service's verified-blob cache
        t0 = time.perf_counter()
        assert client.blob(brec.weights_sha256) == data
        remote.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        load_policy(client, "big@v1")
        remote_load.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        assert store.blob(brec.weights_sha256) == data
        local.append((time.perf_counter() - t0) * 1e3)
    fetch = {"bytes": len(data), "n": args.fetches,
             "zenoh_p50_ms": round(statistics.median(remote), 2), "zenoh_max_ms": round(max(remote), 2),
             "zenoh_load_network_p50_ms": round(statistics.median(remote_load), 2),
             "local_p50_ms": round(statistics.median(local), 2), "upload_ms": round(upload_s * 1e3, 1),
             "target_ms": 100.0}
    print(f"fetch {len(data) / 1e6:.1f} MB: zenoh p50 {fetch['zenoh_p50_ms']} ms "
          f"(+ build network {fetch['zenoh_load_network_p50_ms']} ms), local {fetch['local_p50_ms']} ms")
    client.close()
    session.close()

    local_pub = two_publishers("local", str(tmp / "shared"), "bench", args.publishes)
    RegistryStore(tmp / "shared").close()
    print(f"publish, 2 processes, one local store: {local_pub['versions_per_s']} versions/s")
    zenoh_pub = two_publishers("zenoh", endpoint, "bench", args.publishes)
    print(f"publish, 2 processes, through the service: {zenoh_pub['versions_per_s']} versions/s")
    with RegistryStore(tmp / "shared") as shared:
        numbers = [v.number for v in shared.versions()]
    assert numbers == list(range(1, 2 * args.publishes + 1)), "publish numbers not gap-free"
    served = [v.number for v in store.versions("policy")]
    assert served == list(range(1, 2 * args.publishes + 2)), "publish numbers not gap-free"
    svc.close()
    server.close()
    store.close()

    result = {"machine": {"python": platform.python_version(), "cpus": __import__("os").cpu_count(),
                          "platform": platform.platform()},
              "resolve": resolve, "fetch_10mb": fetch,
              "publish": {"local_store": local_pub, "zenoh_service": zenoh_pub,
                          "model_bytes": len(weights_bytes(build_policy(small, seed=0)))}}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "registry.json").write_text(json.dumps(result, indent=2) + "\n")
    md = [
        "| measure | result | target |", "|---|---|---|",
        f"| resolve `@champion` over zenoh (n={resolve['n']}) | p50 {resolve['p50_ms']} ms, p99 {resolve['p99_ms']} ms | p99 < 5 ms |",
        f"| fetch {len(data) / 1e6:.1f} MB weights over zenoh, hash-checked | median {fetch['zenoh_p50_ms']} ms (max {fetch['zenoh_max_ms']} ms) | < 100 ms |",
        f"| same, and build the network | median {fetch['zenoh_load_network_p50_ms']} ms | |",
        f"| fetch from the local store, hash-checked | median {fetch['local_p50_ms']} ms | |",
        f"| publish, 2 processes into one local store ({local_pub['versions']} versions of {result['publish']['model_bytes'] // 1000} kB) | {local_pub['versions_per_s']} versions/s | |",
        f"| publish, 2 processes through the service | {zenoh_pub['versions_per_s']} versions/s | |",
    ]
    (args.out / "registry.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()

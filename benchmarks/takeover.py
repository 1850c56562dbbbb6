"""Takeover benchmark: durable submits over zenoh, claim/answer latency, the oracle on real failures.

1. Submits: ``--submits`` distinct reports from ``--threads`` concurrent clients to a queue
   service in its own process (``corevla queue serve``), each acknowledged only after the
   commit (fsync). Throughput and p50/p99 acknowledgement latency (targets ≥ 1,000/s,
   p99 < 20 ms).
2. The oracle: real failures of the ``idm`` demonstrator on the long-tail families'
   collection seeds (``--per-family`` each), submitted, claimed, answered by the lookahead
   oracle in ``--workers`` processes, every answer verified by the queue's re-simulation.
   Time per answered takeover (median, p95), recovered share (target ≥ 90%), and the claim
   and answer latency (the answer's includes the queue's re-simulation).

Writes ``benchmarks/results/takeover.{json,md}``.

    python benchmarks/takeover.py [--submits 5000] [--threads 12] [--per-family 6] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from corevla.config import CorevlaConfig  # noqa: E402
from corevla.queue_client import QueueClient  # noqa: E402
from corevla.transport import Keys, free_port, open_client  # noqa: E402

RUN = "bench"


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def start_service(workdir: Path, port: int) -> subprocess.Popen:
    corevla = str(Path(sys.executable).with_name("corevla"))
    return subprocess.Popen([corevla, "queue", "serve", "--listen", f"tcp/127.0.0.1:{port}", "--workdir", str(workdir),
                             "--set", f"run.name={RUN}", "--set", "queue.lease_s=3600"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def connect(port: int) -> tuple:
    session = open_client([f"tcp/127.0.0.1:{port}"])
    client = QueueClient(session, Keys("corevla", RUN), timeout=30.0)
    client.wait_ready(60)
    return session, client


def collect_failures(per_family: int, max_seeds: int = 60) -> list:
    """Real failure reports of the idm demonstrator on long-tail collection seeds."""
    from corevla.episode.rollout import run_episode
    from corevla.policy.builtin import make_policy
    from corevla.scenarios.suite import FamilyKind, ScenarioSuite

    suite, det = ScenarioSuite.default(), CorevlaConfig().detectors
    out = []
    for fam in suite:
        if fam.kind != FamilyKind.LONG_TAIL:
            continue
        found = 0
        for seed in fam.seeds.collection[:max_seeds]:
            res = run_episode(fam, int(seed), make_policy("idm"), det)
            if res.failure_report is not None and not res.success:
                out.append(res.failure_report)
                found += 1
                if found >= per_family:
                    break
        print(f"  {fam.name}: {found} idm failure(s)", flush=True)
    return out


def _oracle(claim_json: str) -> str:
    from corevla.scenarios.suite import ScenarioSuite
    from corevla.takeover import Claim
    from takeover.oracle import oracle_answer

    claim = Claim.model_validate_json(claim_json)
    rec = oracle_answer(claim, ScenarioSuite.default(), CorevlaConfig().detectors, worker_id=f"bench-{os.getpid()}")
    return rec.model_dump_json(by_alias=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--submits", type=int, default=5000)
    ap.add_argument("--threads", type=int, default=12)
    ap.add_argument("--per-family", type=int, default=6)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    ap.add_argument("--submits-only", action="store_true",
                    help="measure the submits again and keep the oracle figures of the last full run")
    args = ap.parse_args()
    from corevla.takeover import TakeoverRecord, WorkerKind

    tmp = Path(tempfile.mkdtemp(prefix="corevla-takeover-bench-"))
    print("collecting real idm failures on long-tail collection seeds …", flush=True)
    t0 = time.time()
    failures = collect_failures(1 if args.submits_only else args.per_family)
    collect_s = time.time() - t0

    # -- 1. durable submits ----------------------------------------------------------------
    port = free_port()
    srv = start_service(tmp / "submits", port)
    session, client = connect(port)
    template = failures[0]
    reports = [template.model_copy(update={"episode_id": f"bench-{i:06d}"}) for i in range(args.submits)]
    for r in reports[:50]:  # warm-up
        client.submit(r)
    lat: list[float] = []
    lock = threading.Lock()

    def submit(r) -> None:
        t = time.perf_counter()
        ack = client.submit(r)
        dt = time.perf_counter() - t
        assert ack.item_id == r.episode_id
        with lock:
            lat.append(dt * 1e3)

    t0 = time.perf_counter()
    with ThreadPoolExecutor(args.threads) as pool:
        list(pool.map(submit, reports[50:]))
    wall = time.perf_counter() - t0
    n = len(reports) - 50
    stored = client.stats().depth["pending"]
    assert stored == len(reports), (stored, len(reports))
    submits = {"n": n, "threads": args.threads, "per_s": round(n / wall, 1), "p50_ms": round(pct(lat, 0.5), 2),
               "p99_ms": round(pct(lat, 0.99), 2), "max_ms": round(max(lat), 2), "target_per_s": 1000,
               "target_p99_ms": 20}
    seq = []
    for r in reports[:200]:  # one at a time: the latency of a lone submit
        t = time.perf_counter()
        client.submit(r.model_copy(update={"episode_id": r.episode_id + "-solo"}))
        seq.append((time.perf_counter() - t) * 1e3)
    submits["sequential_p50_ms"] = round(pct(seq, 0.5), 2)
    print(f"submits: {submits['per_s']}/s with {args.threads} clients, p50 {submits['p50_ms']} ms, "
          f"p99 {submits['p99_ms']} ms (one at a time: p50 {submits['sequential_p50_ms']} ms)", flush=True)
    session.close()
    srv.terminate()
    srv.wait(timeout=20)

    # -- 2. the oracle on real failures ----------------------------------------------------
    if args.submits_only:
        previous = json.loads((args.out / "takeover.json").read_text())
        oracle = previous["oracle"]
        write(args, submits, oracle, n)
        return
    port = free_port()
    srv = start_service(tmp / "oracle", port)
    session, client = connect(port)
    for r in failures:
        client.submit(r)
    claims, claim_ms = [], []  # all claimed up front (the lease outlasts the run), answered as they finish
    while True:
        t = time.perf_counter()
        c = client.claim("bench", WorkerKind.ORACLE)
        claim_ms.append((time.perf_counter() - t) * 1e3)
        if c is None:
            break
        claims.append(c)
    answer_ms, records, refused = [], [], []
    t0 = time.time()
    with ProcessPoolExecutor(args.workers) as pool:
        for doc in pool.map(_oracle, [c.model_dump_json() for c in claims]):
            rec = TakeoverRecord.model_validate_json(doc)
            t = time.perf_counter()
            try:
                client.answer(rec)
            except Exception as exc:  # a refused answer is a finding, not a crash
                refused.append(f"{rec.episode_id}: {exc}")
                continue
            answer_ms.append((time.perf_counter() - t) * 1e3)
            records.append(rec)
    oracle_wall = time.time() - t0
    per = [r.timings["wall_s"] for r in records]
    recovered = [r for r in records if r.outcome.value == "recovered"]
    by_family: dict[str, list[int]] = {}
    family_of = {c.item_id: c.report.replay_key.family for c in claims}
    for r in records:
        row = by_family.setdefault(family_of[r.episode_id], [0, 0])
        row[0] += 1
        row[1] += r.outcome.value == "recovered"
    oracle = {"failures": len(failures), "answered": len(records), "refused": refused,
              "recovered": len(recovered), "recovered_share": round(len(recovered) / max(1, len(records)), 3),
              "target_share": 0.9, "per_takeover_median_s": round(statistics.median(per), 2),
              "per_takeover_p95_s": round(pct(per, 0.95), 2), "workers": args.workers,
              "wall_s": round(oracle_wall, 1), "answers_per_minute": round(60 * len(records) / oracle_wall, 1),
              "claim_p50_ms": round(pct(claim_ms, 0.5), 2), "claim_p99_ms": round(pct(claim_ms, 0.99), 2),
              "answer_p50_ms": round(pct(answer_ms, 0.5), 1), "answer_p99_ms": round(pct(answer_ms, 0.99), 1),
              "tries_mean": round(statistics.mean(len(r.tries) for r in records), 2),
              "by_family": {k: {"answered": a, "recovered": b} for k, (a, b) in sorted(by_family.items())},
              "collect_s": round(collect_s, 1)}
    print(f"oracle: {oracle['recovered']}/{oracle['answered']} recovered, median {oracle['per_takeover_median_s']} s, "
          f"p95 {oracle['per_takeover_p95_s']} s per takeover; claim p50 {oracle['claim_p50_ms']} ms, "
          f"answer p50 {oracle['answer_p50_ms']} ms", flush=True)
    session.close()
    srv.terminate()
    srv.wait(timeout=20)

    write(args, submits, oracle, n)


def write(args, submits: dict, oracle: dict, n: int) -> None:
    result = {"submits": submits, "oracle": oracle}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "takeover.json").write_text(json.dumps(result, indent=2) + "\n")
    fam_rows = ", ".join(f"{k} {v['recovered']}/{v['answered']}" for k, v in oracle["by_family"].items())
    md = ["| measure | result | target |", "|---|---|---|",
          f"| durable submits over zenoh, {args.threads} concurrent clients (n={n}) | {submits['per_s']}/s | ≥ 1,000/s |",
          f"| submit acknowledgement latency | p50 {submits['p50_ms']} ms, p99 {submits['p99_ms']} ms "
          f"(a lone submit: p50 {submits['sequential_p50_ms']} ms) | p99 < 20 ms |",
          f"| claim latency | p50 {oracle['claim_p50_ms']} ms, p99 {oracle['claim_p99_ms']} ms | |",
          f"| answer latency (includes the queue's re-simulation) | p50 {oracle['answer_p50_ms']} ms, "
          f"p99 {oracle['answer_p99_ms']} ms | |",
          f"| oracle time per answered takeover ({oracle['workers']} workers) | median {oracle['per_takeover_median_s']} s, "
          f"p95 {oracle['per_takeover_p95_s']} s | |",
          f"| oracle recovered, real idm failures on long-tail collection seeds | {oracle['recovered']}/{oracle['answered']} "
          f"({100 * oracle['recovered_share']:.0f}%): {fam_rows} | ≥ 90% |"]
    (args.out / "takeover.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()

"""Actor overhead and per-family throughput.

1. Overhead: on the same scenario and seeds, a bare loop (build the env, ``env.step(IDLE)``
   until the episode ends) against the full actor step (``run_episode``: policy-network
   inference, the five detectors, digest, MCAP recording through the writer process, as the
   actor service records), and once more with recording in the actor's own process. So that
   the loops drive the *same* trajectory, the actor's policy runs the real network forward
   pass on every observation and records its probabilities and attention, but executes IDLE.
   The variants run back to back on each seed, in an order that rotates, so that machine
   noise hits them alike; the median of the paired per-episode ratios is reported beside the
   aggregate ratio, which one slow moment can skew. The writer's CPU time is reported too.
2. Throughput: decision steps per second per family, bare loop and full actor with the
   ``idm`` demonstrator.

Results go to ``benchmarks/results/actor_overhead.json`` and ``.md``.

Usage:
    python benchmarks/actor_overhead.py [--scenario highway-dense] [--seeds 12] [--rounds 3] [--family-seeds 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch

from corevla.episode.rollout import run_episode
from corevla.episode.writer import RecordingWriter
from corevla.config import CorevlaConfig
from corevla.policy.builtin import IDLE, Decision, NetworkPolicy, make_policy
from corevla.policy.network import PolicySpec, build_policy
from corevla.scenarios import ScenarioSuite

RESULTS = Path(__file__).parent / "results"


class ShadowNetworkPolicy(NetworkPolicy):
    """The actor's network policy (same inference path, probabilities and attention), executing IDLE."""

    def __init__(self) -> None:
        super().__init__(build_policy(PolicySpec(), seed=0), "shadow-network", "benchmark")

    def act(self, obs, env) -> Decision:
        d = super().act(obs, env)
        return Decision(IDLE, probs=d.probs, attention=d.attention)


def bare(fam, seed: int, policy=None) -> tuple[int, float]:
    """Steps and seconds of a loop that builds the env and only steps it (IDLE, or a privileged
    policy). Env construction is timed, as it is inside ``run_episode``."""
    t = time.perf_counter()
    env, obs = fam.make_env(seed)
    steps, done = 0, False
    while not done:
        a = IDLE if policy is None else policy.act(obs, env).action
        obs, _, term, trunc, _ = env.step(a)
        steps += 1
        done = term or trunc
    env.close()
    return steps, time.perf_counter() - t


def actor(fam, seed: int, policy, record_dir: Path, writer=None) -> tuple[int, float]:
    t = time.perf_counter()
    res = run_episode(fam, seed, policy, CorevlaConfig().detectors, record_dir=record_dir, writer=writer)
    return res.steps, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="highway-dense")
    ap.add_argument("--seeds", type=int, default=12)
    ap.add_argument("--rounds", type=int, default=3, help="passes over the seeds (machine noise)")
    ap.add_argument("--family-seeds", type=int, default=5)
    ap.add_argument("--out", default=str(RESULTS / "actor_overhead"))
    ap.add_argument("--replot", action="store_true", help="only redraw the plot (and the .md) from --out's .json")
    args = ap.parse_args()
    out = Path(args.out)
    if args.replot:
        doc = json.loads(out.with_suffix(".json").read_text())
        out.with_suffix(".md").write_text(render(doc) + plot(doc, out))
        return
    torch.set_num_threads(1)
    suite = ScenarioSuite.default()
    fam = suite.get(args.scenario)
    shadow = ShadowNetworkPolicy()
    tot = {"bare": [0, 0.0], "actor": [0, 0.0], "in_process": [0, 0.0]}
    paired: dict[str, list[float]] = {"actor": [], "in_process": []}  # bare seconds / actor seconds, same steps
    writer = RecordingWriter()  # the actor service's default: recording in a writer process
    with tempfile.TemporaryDirectory() as tmp:
        bare(fam, fam.seeds.gate[0])  # warm-up
        actor(fam, fam.seeds.gate[0], shadow, Path(tmp), writer)
        actor(fam, fam.seeds.gate[0], shadow, Path(tmp))
        cpu0 = writer.cpu_seconds()
        runs = {"bare": lambda seed: bare(fam, seed),
                "actor": lambda seed: actor(fam, seed, shadow, Path(tmp), writer),
                "in_process": lambda seed: actor(fam, seed, shadow, Path(tmp))}
        order = list(runs)
        for r in range(args.rounds):
            for k, seed in enumerate(fam.seeds.gate[: args.seeds]):
                shift = (r * args.seeds + k) % len(order)  # rotate the order: no variant always runs first
                got = {name: runs[name](seed) for name in order[shift:] + order[:shift]}
                for name, (steps, dt) in got.items():
                    assert steps == got["bare"][0], f"seed {seed}: {name} drove a different episode"
                    tot[name][0] += steps
                    tot[name][1] += dt
                    if name != "bare":
                        paired[name].append(got["bare"][1] / dt)
        writer_ms = 1e3 * (writer.cpu_seconds() - cpu0) / tot["actor"][0]
        writer.close()
        rate = {k: v[0] / v[1] for k, v in tot.items()}
        overhead = {"scenario": fam.name, "seeds": args.seeds, "rounds": args.rounds,
                    "bare_steps_per_s": rate["bare"], "actor_steps_per_s": rate["actor"],
                    "ratio": rate["actor"] / rate["bare"], "ratio_median_paired": statistics.median(paired["actor"]),
                    "ratio_paired_quartiles": statistics.quantiles(paired["actor"], n=4),
                    "in_process_steps_per_s": rate["in_process"], "in_process_ratio": rate["in_process"] / rate["bare"],
                    "in_process_ratio_median_paired": statistics.median(paired["in_process"]),
                    "writer_cpu_ms_per_step": writer_ms, "steps": tot["bare"][0]}
        print(f"overhead on {fam.name}: bare {rate['bare']:.1f} steps/s, actor {rate['actor']:.1f} steps/s, "
              f"ratio {overhead['ratio']:.3f} (median of {len(paired['actor'])} paired episodes "
              f"{overhead['ratio_median_paired']:.3f}); recording in-process {rate['in_process']:.1f} steps/s, "
              f"ratio {overhead['in_process_ratio']:.3f}; writer process {writer_ms:.2f} ms CPU per step", flush=True)
        per_family = {}
        idm = make_policy("idm")
        fam_writer = RecordingWriter()
        for f in suite:
            b = [bare(f, s) for s in f.seeds.gate[: args.family_seeds]]
            a = [actor(f, s, idm, Path(tmp), fam_writer) for s in f.seeds.gate[: args.family_seeds]]
            per_family[f.name] = {"bare_idle_steps_per_s": sum(x[0] for x in b) / sum(x[1] for x in b),
                                  "actor_idm_steps_per_s": sum(x[0] for x in a) / sum(x[1] for x in a)}
            print(f"  {f.name}: bare {per_family[f.name]['bare_idle_steps_per_s']:.0f}, "
                  f"actor (idm) {per_family[f.name]['actor_idm_steps_per_s']:.0f} steps/s", flush=True)
        fam_writer.close()
    doc = {"overhead": overhead, "per_family": per_family,
           "note": "decision steps (2 Hz policy, 10 Hz simulation: 5 simulator frames per step); one process"}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    md = render(doc) + plot(doc, out)
    out.with_suffix(".md").write_text(md)
    print(md)


def render(doc: dict) -> str:
    o = doc["overhead"]
    q1, _, q3 = o["ratio_paired_quartiles"]
    lines = [f"Actor overhead on `{o['scenario']}`, {o['seeds']} gate seeds x {o['rounds']} rounds, same trajectories: "
             f"bare loop {o['bare_steps_per_s']:.1f} steps/s, full actor (network inference + detectors + digest + MCAP "
             f"through its writer process) {o['actor_steps_per_s']:.1f} steps/s, ratio **{o['ratio']:.3f}**; median of "
             f"the paired per-episode ratios {o['ratio_median_paired']:.3f} (quartiles {q1:.3f}-{q3:.3f}). "
             f"The writer process used {o['writer_cpu_ms_per_step']:.2f} ms of CPU per step on the other core. "
             f"Recording in the actor's own process instead: {o['in_process_steps_per_s']:.1f} steps/s, ratio "
             f"{o['in_process_ratio']:.3f} (paired median {o['in_process_ratio_median_paired']:.3f}).", "",
             "| family | bare loop, IDLE (steps/s) | actor, idm + detectors + MCAP (steps/s) |", "|---|---|---|"]
    lines += [f"| {k} | {v['bare_idle_steps_per_s']:.0f} | {v['actor_idm_steps_per_s']:.0f} |"
              for k, v in doc["per_family"].items()]
    return "\n".join(lines) + "\n"


def plot(doc: dict, out: Path) -> str:
    """Decision steps per second per family, the bare loop against the actor; the Markdown that embeds it."""
    from corevla.viz.plots import grouped_bars

    fams = list(doc["per_family"])
    path = out.with_name(out.name + ".png")
    grouped_bars(fams, {"bare loop (IDLE)": [doc["per_family"][f]["bare_idle_steps_per_s"] for f in fams],
                        "actor (idm, detectors, MCAP)": [doc["per_family"][f]["actor_idm_steps_per_s"] for f in fams]},
                 path, title="decision steps per second, one process", ylabel="steps/s")
    return f"\n![steps per second per family, bare loop against the actor]({path.name})\n"


if __name__ == "__main__":
    main()

"""Actor overhead and per-family throughput, one process.

1. Overhead: on the same scenario and seeds, a bare loop (``env.step(IDLE)`` until the
   episode ends) against the full actor step (``run_episode``: policy-network inference,
   the five detectors, digest, MCAP recording). So that both loops drive the *same*
   trajectory, the actor's policy runs the real network forward pass on every observation
   and records its probabilities and attention, but executes IDLE. Runs alternate
   bare/actor per seed so that machine noise hits both alike.
2. Throughput: decision steps per second per family, bare loop and full actor with the
   ``idm`` demonstrator.

Results go to ``benchmarks/results/actor_overhead.json`` and ``.md``.

Usage:
    python benchmarks/actor_overhead.py [--scenario highway-dense] [--seeds 12] [--family-seeds 5]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from corevla.episode.rollout import run_episode
from corevla.config import CorevlaConfig
from corevla.policy.builtin import IDLE, Decision, make_policy
from corevla.policy.network import PolicySpec, build_policy
from corevla.scenarios import ScenarioSuite

RESULTS = Path(__file__).parent / "results"


class ShadowNetworkPolicy:
    """The policy network's full forward pass on every step, executing IDLE."""

    name = version = "shadow-network"

    def __init__(self) -> None:
        self.net = build_policy(PolicySpec(), seed=0).eval()

    def reset(self, seed: int) -> None:
        pass

    def act(self, obs, env) -> Decision:
        with torch.inference_mode():
            logits, att = self.net.forward_with_attention(torch.as_tensor(obs))
            probs = torch.softmax(logits, -1).numpy()
        return Decision(IDLE, probs=probs, attention=att.mean(0).numpy())


def bare(fam, seed: int, policy=None) -> tuple[int, float]:
    """Steps and seconds of a loop that only steps the env (IDLE, or a privileged policy)."""
    env, obs = fam.make_env(seed)
    t, steps, done = time.perf_counter(), 0, False
    while not done:
        a = IDLE if policy is None else policy.act(obs, env).action
        obs, _, term, trunc, _ = env.step(a)
        steps += 1
        done = term or trunc
    dt = time.perf_counter() - t
    env.close()
    return steps, dt


def actor(fam, seed: int, policy, record_dir: Path) -> tuple[int, float]:
    t = time.perf_counter()
    res = run_episode(fam, seed, policy, CorevlaConfig().detectors, record_dir=record_dir)
    return res.steps, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="highway-dense")
    ap.add_argument("--seeds", type=int, default=12)
    ap.add_argument("--family-seeds", type=int, default=5)
    ap.add_argument("--out", default=str(RESULTS / "actor_overhead"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    suite = ScenarioSuite.default()
    fam = suite.get(args.scenario)
    shadow = ShadowNetworkPolicy()
    tot = {"bare": [0, 0.0], "actor": [0, 0.0]}
    with tempfile.TemporaryDirectory() as tmp:
        bare(fam, fam.seeds.gate[0])  # warm-up
        actor(fam, fam.seeds.gate[0], shadow, Path(tmp))
        for seed in fam.seeds.gate[: args.seeds]:
            for name, fn in (("bare", lambda: bare(fam, seed)), ("actor", lambda: actor(fam, seed, shadow, Path(tmp)))):
                s, dt = fn()
                tot[name][0] += s
                tot[name][1] += dt
        rate = {k: v[0] / v[1] for k, v in tot.items()}
        overhead = {"scenario": fam.name, "seeds": args.seeds, "bare_steps_per_s": rate["bare"],
                    "actor_steps_per_s": rate["actor"], "ratio": rate["actor"] / rate["bare"],
                    "steps": tot["bare"][0]}
        print(f"overhead on {fam.name}: bare {rate['bare']:.1f} steps/s, actor {rate['actor']:.1f} steps/s, "
              f"ratio {overhead['ratio']:.3f}", flush=True)
        per_family = {}
        idm = make_policy("idm")
        for f in suite:
            b = [bare(f, s) for s in f.seeds.gate[: args.family_seeds]]
            a = [actor(f, s, idm, Path(tmp)) for s in f.seeds.gate[: args.family_seeds]]
            per_family[f.name] = {"bare_idle_steps_per_s": sum(x[0] for x in b) / sum(x[1] for x in b),
                                  "actor_idm_steps_per_s": sum(x[0] for x in a) / sum(x[1] for x in a)}
            print(f"  {f.name}: bare {per_family[f.name]['bare_idle_steps_per_s']:.0f}, "
                  f"actor (idm) {per_family[f.name]['actor_idm_steps_per_s']:.0f} steps/s", flush=True)
    doc = {"overhead": overhead, "per_family": per_family,
           "note": "decision steps (2 Hz policy, 10 Hz simulation: 5 simulator frames per step); one process"}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    lines = [f"Actor overhead on `{fam.name}`, {args.seeds} gate seeds, same trajectories: bare loop "
             f"{rate['bare']:.1f} steps/s, full actor (network inference + detectors + digest + MCAP) "
             f"{rate['actor']:.1f} steps/s, ratio **{overhead['ratio']:.3f}**.", "",
             "| family | bare loop, IDLE (steps/s) | actor, idm + detectors + MCAP (steps/s) |", "|---|---|---|"]
    lines += [f"| {k} | {v['bare_idle_steps_per_s']:.0f} | {v['actor_idm_steps_per_s']:.0f} |" for k, v in per_family.items()]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Render the documentation's viewer screenshots headless: a failed episode of the pre-stage policy and
the oracle's takeover of it, each as an ``.rrd`` (``corevla view --save``), then Rerun's native
viewer under Xvfb on the CPU (Mesa's lavapipe Vulkan) with ``--screenshot-to``.

    python docs/screenshots.py --workdir WORKDIR   # WORKDIR holds the pre-stage (corevla pretrain)

Needs ``xvfb-run`` and a Vulkan driver (Debian: ``apt install xvfb mesa-vulkan-drivers``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, required=True, help="a workdir with the pre-stage v1 in its registry")
    ap.add_argument("--family", default="stalled-reveal")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=HERE / "images")
    args = ap.parse_args()

    from PIL import Image

    from corevla.config import CorevlaConfig
    from corevla.episode.rollout import run_episode
    from corevla.scenarios.suite import ScenarioSuite
    from corevla.takeover import Claim
    from orchestrator.bench import resolve_policy
    from registry.store import RegistryStore
    from takeover.oracle import oracle_answer

    detectors, suite = CorevlaConfig().detectors, ScenarioSuite.default()
    work = args.workdir / "screenshots"
    with RegistryStore(args.workdir / "registry", create=False) as reg:
        policy = resolve_policy("v1", reg).ref.build()
    res = run_episode(suite.get(args.family), args.seed, policy, detectors, record_dir=work)
    if res.failure_report is None:
        sys.exit(f"v1 does not fail {args.family} seed {args.seed}: pick another seed")
    report = res.failure_report
    claim = Claim(item_id=report.episode_id, lease_id="screenshot", lease_expires=0, attempts=1, report=report,
                  takeover_before_s=3.0)
    record = oracle_answer(claim, suite, detectors, worker_id="oracle-0")
    (work / "takeover.json").write_text(json.dumps({"report": report.model_dump(mode="json", by_alias=True),
                                                    "record": record.model_dump(mode="json", by_alias=True)}))
    rerun = str(Path(sys.executable).with_name("rerun"))
    corevla = str(Path(sys.executable).with_name("corevla"))
    for name, src in (("view-failure", res.mcap_path), ("view-takeover", work / "takeover.json")):
        rrd, png = work / f"{name}.rrd", work / f"{name}.png"
        subprocess.run([corevla, "view", str(src), "--save", str(rrd)], check=True)
        subprocess.run(["xvfb-run", "-a", "-s", "-screen 0 1600x1000x24", rerun, str(rrd), "--window-size",
                        "1600x1000", "--screenshot-to", str(png), "--renderer", "vulkan"], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        args.out.mkdir(parents=True, exist_ok=True)
        with Image.open(png) as im:
            im.convert("RGB").resize((1600, 1000), Image.LANCZOS).save(args.out / f"{name}.png", optimize=True)
        print(f"wrote {args.out / f'{name}.png'}")


if __name__ == "__main__":
    main()

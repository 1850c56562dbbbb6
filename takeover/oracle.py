"""The oracle worker's algorithm: take over before the failure with the lookahead planner.

From the takeover point (``before_s`` seconds before the failure step, as the paper's replay
mode does) the privileged :class:`~corevla.search.LookaheadPlanner` drives to the end of the
episode. The run is the re-simulation that verifies it. If the failure is not avoided, it
tries a point ``earlier_s`` earlier, up to ``max_tries`` points; otherwise it answers
"unrecoverable" with the reason.
"""

from __future__ import annotations

import time

from corevla.config import DetectorsSection
from corevla.episode.takeover import attention_target, run_takeover, takeover_start
from corevla.search import LookaheadPlanner
from corevla.takeover import Claim, TakeoverOutcome, TakeoverRecord, TakeoverTry, WorkerKind, report_sha256


def oracle_answer(claim: Claim, suite, detectors: DetectorsSection, *, worker_id: str, horizon: int = 16,
                  earlier_s: float = 2.0, max_tries: int = 4, heartbeat=None, reuse: bool = True) -> TakeoverRecord:
    """Answer one claimed report with the lookahead oracle.

    Args:
        claim: what the queue handed out (report, lease, how early to take over).
        horizon: the planner's lookahead [decision steps].
        earlier_s: how much earlier each further try starts [s].
        max_tries: takeover points tried before answering "unrecoverable".
        heartbeat: called between tries (e.g. to extend the lease).
        reuse: let the planner continue its kept rollout between decisions (the same answer,
            fewer simulated steps; off only to measure what it saves).
    """
    t0 = time.time()
    report = claim.report
    freq = float(report.replay_key.config.get("policy_frequency", 2))
    start = takeover_start(report, claim.takeover_before_s)
    involved = report.situation.get("other_uid")
    tries: list[TakeoverTry] = []
    best = None
    for _ in range(max_tries):
        seen = {}
        res = run_takeover(report, start, LookaheadPlanner(horizon=horizon, reuse=reuse), suite, detectors,
                           on_handover=lambda env: seen.setdefault("target", attention_target(env, involved)))
        reason = res.failure_reason.value if res.failure_reason else None
        tries.append(TakeoverTry(start_step=start, success=res.success, failure_reason=reason, steps=res.steps))
        best = (start, res, seen.get("target"))
        if heartbeat is not None:
            heartbeat()
        if res.success or start == 0:
            break
        start = max(0, start - int(round(earlier_s * freq)))
    start, res, target = best
    recovered = res.success
    key = report.replay_key
    actions = res.replay_key.actions[start:]
    policy_actions = [key.actions[start] if start < len(key.actions) else None] + [None] * (len(actions) - 1)
    return TakeoverRecord(
        episode_id=report.episode_id, report_sha256=report_sha256(report), worker_id=worker_id, worker_kind=WorkerKind.ORACLE,
        lease_id=claim.lease_id, start_step=start, takeover_actions=actions, policy_actions=policy_actions,
        outcome=TakeoverOutcome.RECOVERED if recovered else TakeoverOutcome.UNRECOVERABLE,
        outcome_reason=None if recovered else (
            f"the lookahead oracle could not avoid {res.failure_reason.value if res.failure_reason else 'failing'} "
            f"from any of {len(tries)} takeover point(s) (steps {', '.join(str(t.start_step) for t in tries)})"),
        success=res.success, failure_reason=res.failure_reason.value if res.failure_reason else None,
        digest=res.digest, steps=res.steps, attention_target=target, tries=tries,
        timings={"lease_expires": claim.lease_expires, "started_at": t0, "finished_at": time.time(),
                 "wall_s": time.time() - t0})

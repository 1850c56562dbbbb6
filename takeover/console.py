"""The human takeover console: a pygame window that replays a failure, then lets a person drive.

1. Replay: the episode re-simulates from its replay key up to the takeover point
   (``queue.takeover_before_s`` before the failure), with a countdown in the last seconds.
2. Takeover: the person drives with the arrow keys, read once per decision (the policy
   frequency, 2 Hz, stretched by ``slow_motion``): ↑ FASTER, ↓ SLOWER, ← LANE_LEFT,
   → LANE_RIGHT, nothing IDLE. A mouse click on a vehicle marks it as the attention target
   (the vehicle the person reacts to). S skips the report (released to the queue), B marks
   it as bad (rejected, dead-lettered), Esc quits (released).
3. The actions are re-simulated from the replay key exactly as the oracle's are, so the
   record's outcome is verified, not self-reported; the queue re-simulates it once more.

Headless: with ``SDL_VIDEODRIVER=dummy`` the window is a memory surface; tests feed key and
mouse events through ``feed`` (called before each decision) into pygame's real event queue.
"""

from __future__ import annotations

import os
import time
from typing import Callable

import numpy as np

from corevla.config import CorevlaConfig
from corevla.episode.takeover import ScriptedPolicy, attention_target, run_takeover, takeover_start
from corevla.policy.builtin import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER
from corevla.scenarios import ACTIONS
from corevla.scenarios.geometry import kind_of
from corevla.scenarios.suite import ScenarioSuite
from corevla.takeover import (
    AttentionTarget,
    Claim,
    RejectItem,
    SkipItem,
    TakeoverOutcome,
    TakeoverRecord,
    TakeoverTry,
    WorkerKind,
    report_sha256,
)

PANEL = 70  # [px] the text panel under the road view


class HumanConsole:
    """Answer claims by letting a person take over in a pygame window.

    Args:
        cfg: the run config (scenario families, detectors, takeover point).
        worker_id: this console's worker id.
        slow_motion: decision period multiplier (2.0: half speed).
        realtime: wait the decision period between decisions (off in tests).
        feed: called with (phase, step) before each frame is processed; tests post events here.
    """

    def __init__(self, cfg: CorevlaConfig, worker_id: str, *, slow_motion: float = 1.0, realtime: bool = True,
                 feed: Callable[[str, int], None] | None = None, countdown_s: float = 3.0) -> None:
        import pygame

        self.pg = pygame
        self.cfg, self.worker_id = cfg, worker_id
        self.suite = ScenarioSuite.default(cfg.scenarios.extra)
        self.slow_motion, self.realtime, self.feed = float(slow_motion), realtime, feed
        self.countdown_s = countdown_s
        self.screen = None
        self.frames = 0
        pygame.init()  # the event queue works before the first window opens

    # -- drawing ---------------------------------------------------------------------------
    def _window(self, frame: np.ndarray):
        pg = self.pg
        h, w = frame.shape[:2]
        if self.screen is None:
            pg.display.set_caption("corevla takeover console")
            self.screen = pg.display.set_mode((w, h + PANEL))
            self.font = pg.font.Font(None, 24)
        return self.screen

    def _draw(self, env, lines: list[str], highlight_uid: int | None = None) -> None:
        pg = self.pg
        frame = env.render()
        screen = self._window(frame)
        screen.blit(pg.surfarray.make_surface(np.ascontiguousarray(frame.swapaxes(0, 1))), (0, 0))
        if highlight_uid is not None:
            target = next((o for o in env.road.vehicles + env.road.objects if getattr(o, "uid", None) == highlight_uid), None)
            if target is not None:
                px, py = env.viewer.sim_surface.pos2pix(*target.position)
                pg.draw.circle(screen, (255, 200, 0), (px, py), 14, 3)
        pg.draw.rect(screen, (20, 20, 20), (0, frame.shape[0], frame.shape[1], PANEL))
        for i, text in enumerate(lines[:3]):
            screen.blit(self.font.render(text, True, (230, 230, 230)), (8, frame.shape[0] + 4 + 22 * i))
        pg.display.flip()
        self.frames += 1

    def _clicked_vehicle(self, env, pos: tuple[int, int]) -> AttentionTarget | None:
        """The road object nearest to a click (within 30 px)."""
        ego = env.vehicle
        best, best_d = None, 30.0
        for o in env.road.vehicles + env.road.objects:
            if o is ego:
                continue
            px, py = env.viewer.sim_surface.pos2pix(*o.position)
            d = float(np.hypot(px - pos[0], py - pos[1]))
            if d < best_d:
                best, best_d = o, d
        if best is None:
            return None
        return AttentionTarget(uid=getattr(best, "uid", None), kind=kind_of(best), ttc=None,
                               gap=float(np.linalg.norm(best.position - ego.position)), how="clicked")

    # -- one claim -------------------------------------------------------------------------
    def answer(self, claim: Claim) -> TakeoverRecord:
        """Replay, let the person drive, verify by re-simulation; raises SkipItem / RejectItem."""
        t0 = time.time()
        report = claim.report
        key = report.replay_key
        fam = self.suite.get(key.family)
        env, _ = fam.make_env(key.seed, config=key.config)
        env.render_mode = "rgb_array"
        freq = float(key.config.get("policy_frequency", 2))
        period = self.slow_motion / freq
        start = takeover_start(report, claim.takeover_before_s)
        involved = report.situation.get("other_uid")
        try:
            # 1. Replay to the takeover point, with a countdown.
            for k in range(start):
                left = (start - k) / freq
                self._tick("replay", k, period)
                self._handle_events(env, allow_drive=False)
                note = f"taking over in {left:.1f} s" if left <= self.countdown_s else "replaying the failure"
                self._draw(env, [f"{fam.name} seed {key.seed}: {report.reason.value} at step {report.step}",
                                 f"{note}   (S skip, B bad report, Esc quit)"], involved)
                env.step(int(key.actions[k]))
            # 2. The person drives.
            actions: list[int] = []
            target = attention_target(env, involved)
            clicked = None
            done, step = False, start
            while not done:
                self._tick("drive", step, period)
                action, click = self._handle_events(env, allow_drive=True)
                if click is not None:
                    clicked = click
                self._draw(env, [f"YOU DRIVE: {ACTIONS[action]}   step {step}   speed {env.vehicle.speed:.1f} m/s",
                                 "arrows: lane / speed, click: the vehicle you react to, S skip, B bad, Esc quit"],
                           (clicked or target).uid if (clicked or target) else None)
                _, _, terminated, truncated, _ = env.step(action)
                actions.append(action)
                step += 1
                done = terminated or truncated or env.vehicle.crashed or not env.vehicle.on_road
        finally:
            env.close()
        # 3. Verify by re-simulation from the replay key (the display is not trusted).
        res = run_takeover(report, start, ScriptedPolicy(actions), self.suite, self.cfg.detectors)
        reason = res.failure_reason.value if res.failure_reason else None
        return TakeoverRecord(
            episode_id=report.episode_id, report_sha256=report_sha256(report), worker_id=self.worker_id, worker_kind=WorkerKind.HUMAN,
            lease_id=claim.lease_id, start_step=start, takeover_actions=res.replay_key.actions[start:],
            policy_actions=[key.actions[start] if start < len(key.actions) else None]
            + [None] * (len(res.replay_key.actions) - start - 1),
            outcome=TakeoverOutcome.RECOVERED if res.success else TakeoverOutcome.UNRECOVERABLE,
            outcome_reason=None if res.success else f"the person's takeover ended in {reason}",
            success=res.success, failure_reason=reason, digest=res.digest, steps=res.steps,
            attention_target=clicked or target,
            tries=[TakeoverTry(start_step=start, success=res.success, failure_reason=reason, steps=res.steps)],
            timings={"lease_expires": claim.lease_expires, "started_at": t0, "finished_at": time.time(),
                     "wall_s": time.time() - t0, "slow_motion": self.slow_motion})

    def _tick(self, phase: str, step: int, period: float) -> None:
        if self.feed is not None:
            self.feed(phase, step)
        if self.realtime:
            time.sleep(period)

    def _handle_events(self, env, allow_drive: bool) -> tuple[int, AttentionTarget | None]:
        """Drain pygame's events: the decision (from the keys pressed since the last one), a click."""
        pg = self.pg
        action, click = IDLE, None
        keymap = {pg.K_UP: FASTER, pg.K_DOWN: SLOWER, pg.K_LEFT: LANE_LEFT, pg.K_RIGHT: LANE_RIGHT}
        for ev in pg.event.get():
            if ev.type == pg.QUIT or (ev.type == pg.KEYDOWN and ev.key == pg.K_ESCAPE):
                raise SkipItem("the person quit the console")
            if ev.type == pg.KEYDOWN and ev.key == pg.K_s:
                raise SkipItem("skipped by the person")
            if ev.type == pg.KEYDOWN and ev.key == pg.K_b:
                raise RejectItem("marked as a bad report by the person")
            if allow_drive and ev.type == pg.KEYDOWN and ev.key in keymap:
                action = keymap[ev.key]
            if allow_drive and ev.type == pg.MOUSEBUTTONDOWN and env.viewer is not None:
                click = self._clicked_vehicle(env, ev.pos) or click
        if allow_drive and action == IDLE:  # a key held down counts too
            pressed = pg.key.get_pressed()
            for k, a in keymap.items():
                if pressed[k]:
                    action = a
        return action, click

    def close(self) -> None:
        if self.screen is not None:
            self.pg.display.quit()


def headless() -> None:
    """Use SDL's dummy video driver (no screen needed), unless a driver was chosen."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

"""One recorded episode (the actors' MCAP) as a Rerun recording.

Entities (``ROOT`` is ``world`` for an episode; a takeover view adds ``world/policy`` and
``world/takeover`` for its two futures):

- ``world/lanes``: the lane markings, line strips (static; from the recording's ``/lanes``);
- ``ROOT/ego``: the ego's box; ``ROOT/observed``: the road objects in the policy's
  observation (coloured by kind, labelled with their uid); ``ROOT/unobserved``: the others
  (hidden behind another object, out of range or beyond the observation's slots), grey and
  faint; in recordings without the observed set every object is in ``ROOT/vehicles``;
- ``ROOT/failure_object``: the object the failure involved, outlined in red from the
  failure's step; ``ROOT/attention``: lines from the ego to the objects the policy attends to
  (width by weight, the strongest labelled) when the recording has the attention;
- ``ROOT/path``: the ego's whole path (static), coloured by speed;
- ``plots/ROOT_NAME/{speed,acceleration,jerk,ttc}``: time series (m/s, m/s², m/s³, s);
  time to collision is computed from the recorded scene (nearest object ahead whose box
  overlaps the ego's lane-wise), shown where finite and under 20 s;
- ``policy/probs/ACTION``: the action probabilities, ``policy/attention``: a bar chart over
  the observation's slots (0 is the ego);
- ``log``: the detections, the failure and the outcome as a text log.

Time is the ``sim_time`` timeline: seconds since the episode's start.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from corevla.episode.recording import RecordedEpisode, RecordingError, read_episode
from corevla.errors import BadInputError
from corevla.scenarios import ACTIONS

log = logging.getLogger(__name__)

__all__ = ["APP_ID", "Branch", "ViewError", "deliver", "episode_blueprint", "episode_bounds", "log_episode",
           "log_lanes", "speed_colors", "view_episode"]

APP_ID = "corevla"
TIMELINE = "sim_time"
SPEED_RANGE_MPS = (0.0, 35.0)  # the colour scale of paths
TTC_SHOWN_S = 20.0
KIND_COLORS = {"ego": (40, 200, 60), "obstacle": (230, 70, 30), "vehicle": (60, 120, 240)}
_UNOBSERVED = (150, 150, 150, 90)
_FAILURE = (255, 30, 30)
_ATTENTION = (255, 190, 0)
_LANE_COLORS = {"continuous": (230, 230, 230), "striped": (150, 150, 150)}


class ViewError(BadInputError):
    """A file or record that cannot be viewed: names it and says what was expected."""


@dataclass(frozen=True)
class Branch:
    """Where one run of the ego goes in the recording: entity root, plot root, a label, and
    a tint for its boxes (None keeps the kinds' colours)."""

    root: str = "world"
    plots: str = "plots/episode"
    label: str = "episode"
    tint: tuple[int, int, int] | None = None


def speed_colors(speeds: np.ndarray) -> np.ndarray:
    """(n, 3) uint8 colours for speeds [m/s] on matplotlib's ``turbo`` map over SPEED_RANGE_MPS."""
    from matplotlib import colormaps

    lo, hi = SPEED_RANGE_MPS
    x = np.clip((np.asarray(speeds, dtype=float) - lo) / (hi - lo), 0.0, 1.0)
    return (colormaps["turbo"](x)[:, :3] * 255).astype(np.uint8)


def _boxes(vehicles: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    centers = np.array([[v["x"], v["y"]] for v in vehicles], dtype=float).reshape(-1, 2)
    half = np.array([[v["length"] / 2, v["width"] / 2] for v in vehicles], dtype=float).reshape(-1, 2)
    return centers, half


def _ttc(ego_box: dict, vehicles: list[dict]) -> float:
    """Time to collision [s] with the nearest object ahead overlapping the ego's width (inf if none closes)."""
    best = math.inf
    for v in vehicles:
        dx = v["x"] - ego_box["x"]
        if dx <= 0 or abs(v["y"] - ego_box["y"]) > (v["width"] + ego_box["width"]) / 2 + 0.3:
            continue
        gap = dx - (v["length"] + ego_box["length"]) / 2
        closing = float(ego_box.get("speed", 0.0)) - float(v.get("speed", 0.0))
        if closing > 0:
            best = min(best, max(gap, 0.0) / closing)
    return best


def log_lanes(rec: rr.RecordingStream, lanes, root: str = "world") -> None:
    """The lane markings as static line strips (``ROOT/lanes``)."""
    if not lanes:
        return
    rec.log(f"{root}/lanes", rr.LineStrips2D([ln["points"] for ln in lanes], radii=0.12,
                                             colors=[_LANE_COLORS.get(ln.get("style"), (200, 200, 200))
                                                     for ln in lanes], draw_order=0.0), static=True)


def log_path(rec: rr.RecordingStream, entity: str, points: np.ndarray, speeds: np.ndarray,
             radius: float = 0.35) -> None:
    """A path as static two-point segments coloured by speed (Rerun colours per strip)."""
    if len(points) < 2:
        return
    segments = np.stack([points[:-1], points[1:]], axis=1)
    rec.log(entity, rr.LineStrips2D(segments, radii=radius, colors=speed_colors((speeds[:-1] + speeds[1:]) / 2),
                                    draw_order=5.0), static=True)


def _ego_box(step: dict) -> dict:
    for v in step["vehicles"]:
        if v.get("kind") == "ego":
            return v
    e = step["ego"]
    return {"x": e["x"], "y": e["y"], "length": 5.0, "width": 2.0, "speed": e.get("speed", 0.0), "id": "ego"}


def log_episode(rec: rr.RecordingStream, ep: RecordedEpisode, branch: Branch = Branch(), *,
                from_step: int = 0, time_offset_s: float = 0.0, failure_uid: str | None = None) -> dict:
    """Log ``ep``'s steps from ``from_step`` on under ``branch``; returns what was drawn
    (``steps``, ``path`` (n, 2), ``speeds``, ``failure_uid``)."""
    steps = [s for s in ep.steps if s["step"] >= from_step]
    fail_at, fail_uid = None, failure_uid
    for f in ep.failures:
        uid = (f.get("detail") or {}).get("other_uid")
        if fail_at is None or f["step"] < fail_at:
            fail_at = f["step"]
            if fail_uid is None and uid is not None:
                fail_uid = str(uid)
    all_steps = ep.steps
    path = np.array([[b["x"], b["y"]] for b in map(_ego_box, all_steps)], dtype=float).reshape(-1, 2)
    speeds = np.array([float(s["ego"].get("speed", 0.0)) for s in all_steps], dtype=float)
    first = next((i for i, s in enumerate(all_steps) if s["step"] >= from_step), len(all_steps))
    start = max(first - 1, 0)  # the path joins the prefix's last point
    log_path(rec, f"{branch.root}/path", path[start:], speeds[start:])
    prev_t, prev_acc = None, None
    for s in steps:
        t = float(s["time"]) + time_offset_s
        rec.set_time(TIMELINE, duration=t)
        vehicles = s["vehicles"]
        ego_b = _ego_box(s)
        others = [v for v in vehicles if v.get("kind") != "ego"]
        rec.log(f"{branch.root}/ego", rr.Boxes2D(centers=[[ego_b["x"], ego_b["y"]]],
                                                 half_sizes=[[ego_b["length"] / 2, ego_b["width"] / 2]],
                                                 colors=[branch.tint or KIND_COLORS["ego"]], radii=0.15,
                                                 labels=[f"{branch.label} ego {ego_b.get('id', '')}".strip()],
                                                 draw_order=20.0))
        observed = s["ego"].get("observed")
        if observed is None:
            groups = {"vehicles": others}
        else:
            seen = set(observed)
            groups = {"observed": [v for v in others if str(v["id"]) in seen],
                      "unobserved": [v for v in others if str(v["id"]) not in seen]}
        for name, vs in groups.items():
            c, h = _boxes(vs)
            if name == "unobserved":
                colors = [_UNOBSERVED] * len(vs)
                labels = [f"{v['id']} (not observed)" for v in vs]
            else:
                colors = [branch.tint or KIND_COLORS.get(v.get("kind"), KIND_COLORS["vehicle"]) for v in vs]
                labels = [str(v["id"]) for v in vs]
            rec.log(f"{branch.root}/{name}", rr.Boxes2D(centers=c, half_sizes=h, colors=colors, labels=labels,
                                                        show_labels=name != "unobserved", radii=0.1,
                                                        draw_order=10.0 if name == "observed" else 8.0))
        if fail_uid is not None and fail_at is not None and s["step"] >= fail_at:
            hit = [v for v in others if str(v["id"]) == fail_uid]
            c, h = _boxes(hit)
            rec.log(f"{branch.root}/failure_object", rr.Boxes2D(centers=c, half_sizes=h + 0.6, colors=[_FAILURE] * len(hit),
                                                                radii=0.25, labels=[f"failure: {fail_uid}"] * len(hit),
                                                                draw_order=30.0))
        act = s.get("action") or {}
        att = act.get("attention")
        if att:
            pos = {str(v["id"]): v for v in others}
            pairs = sorted(((str(u), float(w)) for u, w in att if str(u) in pos), key=lambda p: -p[1])
            if pairs:
                rec.log(f"{branch.root}/attention", rr.LineStrips2D(
                    [[[ego_b["x"], ego_b["y"]], [pos[u]["x"], pos[u]["y"]]] for u, _ in pairs],
                    radii=[0.1 + 0.9 * w for _, w in pairs], colors=[_ATTENTION] * len(pairs),
                    labels=[f"attention {w:.2f}" if i == 0 else "" for i, (_, w) in enumerate(pairs)],
                    draw_order=25.0))
            rec.log("policy/attention", rr.BarChart([float(w) for _, w in att]))
        probs = act.get("probs")
        if probs:
            for name, p in zip(ACTIONS, probs):
                rec.log(f"policy/probs/{name}", rr.Scalars(float(p)))
        speed, acc = float(s["ego"].get("speed", 0.0)), float(s["ego"].get("acceleration", 0.0))
        rec.log(f"{branch.plots}/speed", rr.Scalars(speed))
        rec.log(f"{branch.plots}/acceleration", rr.Scalars(acc))
        if prev_t is not None and t > prev_t:
            rec.log(f"{branch.plots}/jerk", rr.Scalars((acc - prev_acc) / (t - prev_t)))
        prev_t, prev_acc = t, acc
        ttc = _ttc(ego_b, others)
        if ttc < TTC_SHOWN_S:
            rec.log(f"{branch.plots}/ttc", rr.Scalars(ttc))
        if act.get("action"):
            rec.log("log", rr.TextLog(f"[{branch.label}] step {s['step']}: {act['action']}"
                                      + (f" (p={max(probs):.2f})" if probs else ""), level=rr.TextLogLevel.TRACE))
    for f in ep.failures:
        if f["step"] < from_step:
            continue
        rec.set_time(TIMELINE, duration=float(f["time"]) + time_offset_s)
        detail = f.get("detail") or {}
        rec.log("log", rr.TextLog(f"[{branch.label}] {f['reason']} at step {f['step']} (t={f['time']:.1f} s): "
                                  f"severity {f['severity']:.2f}, score {f['score']:.2f}"
                                  + (f", {detail}" if detail else ""), level=rr.TextLogLevel.WARN))
    if ep.summary is not None and steps:
        rec.set_time(TIMELINE, duration=float(steps[-1]["time"]) + time_offset_s)
        summ = ep.summary
        metrics = summ.get("metrics") or {}
        rec.log("log", rr.TextLog(f"[{branch.label}] {'success' if summ.get('success') else 'failure'}"
                                  + (f" ({summ['failure_reason']})" if summ.get("failure_reason") else "")
                                  + (f", driving score {metrics['driving_score']:.2f}" if "driving_score" in metrics else ""),
                                  level=rr.TextLogLevel.INFO if summ.get("success") else rr.TextLogLevel.ERROR))
    fail_x = next((float(_ego_box(s)["x"]) for s in all_steps if fail_at is not None and s["step"] >= fail_at), None)
    return {"steps": len(steps), "path": path, "speeds": speeds, "failure_uid": fail_uid, "failure_x": fail_x,
            "policy_outputs": any((s.get("action") or {}).get("probs") for s in steps)}


def episode_bounds(paths: list[np.ndarray], lanes, focus: tuple[float, float] | None = None,
                   margin_m: float = 40.0) -> rrb.VisualBounds2D | None:
    """The 2D view's initial bounds: along x the ego's paths with a margin, or ``focus`` (from,
    to) [m] when given (the takeover and the failure: a long path would shrink the cars to
    dots); across, the lanes."""
    pts = np.concatenate([p for p in paths if len(p)] or [np.zeros((0, 2))])
    if not len(pts):
        return None
    ys = [y for ln in lanes for _, y in ln["points"]] or list(pts[:, 1])
    lo, hi = (float(pts[:, 0].min()), float(pts[:, 0].max())) if focus is None else focus
    return rrb.VisualBounds2D(x_range=[lo - margin_m, hi + margin_m], y_range=[float(min(ys) - 6.0), float(max(ys) + 6.0)])


def episode_blueprint(bounds: rrb.VisualBounds2D | None, plots: list[str], title: str,
                      policy_outputs: bool = True) -> rrb.Blueprint:
    """The layout: the scene on top; kinematics, (a network's) action probabilities and
    attention, and the log below. The time cursor follows the data: it opens at the end."""
    series = [rrb.TimeSeriesView(origin=p, name=f"{p.rsplit('/', 1)[-1]}: speed, acceleration, jerk, TTC")
              for p in plots]
    policy = [rrb.TimeSeriesView(origin="policy/probs", name="action probabilities"),
              rrb.Vertical(rrb.BarChartView(origin="policy/attention", name="attention over slots (0: ego)"),
                           rrb.TextLogView(origin="log", name="log"))] if policy_outputs else \
        [rrb.TextLogView(origin="log", name="log")]
    return rrb.Blueprint(
        rrb.Vertical(rrb.Spatial2DView(origin="world", name=title, visual_bounds=bounds),
                     rrb.Horizontal(*series, *policy), row_shares=[3, 2]),
        rrb.TimePanel(timeline=TIMELINE, play_state="following", state="collapsed"),
        collapse_panels=True)


def read_viewable(path: Path) -> RecordedEpisode:
    """Read an episode file for viewing: what survived of a damaged one (with a warning), a
    :class:`ViewError` for a file that is not an episode recording."""
    try:
        ep = read_episode(path)
    except RecordingError as exc:
        raise ViewError(str(exc)) from None
    if not ep.steps:
        raise ViewError(f"{path}: no episode steps in this MCAP file (expected a corevla episode recording"
                        f" with /ego and /vehicles messages{'; ' + ep.problem if ep.problem else ''})")
    if ep.problem:
        log.warning("%s: %s; viewing what survived", path, ep.problem)
    return ep


def view_episode(path: str | Path) -> tuple[rr.RecordingStream, rrb.Blueprint, RecordedEpisode]:
    """An episode file as a Rerun recording and its blueprint (nothing sent anywhere yet)."""
    path = Path(path)
    ep = read_viewable(path)
    key = ep.replay_key or {}
    rec = rr.RecordingStream(APP_ID, recording_id=f"episode-{path.stem}")
    log_lanes(rec, ep.lanes)
    drawn = log_episode(rec, ep)
    rec.set_time(TIMELINE, duration=0.0)
    rec.log("log", rr.TextLog(f"{path.name}: {key.get('family', '?')} seed {key.get('seed', '?')}, policy "
                              f"{key.get('policy_version', '?')}, {len(ep.steps)} steps"
                              + (f" ({ep.problem})" if ep.problem else ""), level=rr.TextLogLevel.INFO))
    title = f"{key.get('family', path.stem)} seed {key.get('seed', '?')} ({key.get('policy_version', '?')})"
    focus = None
    if drawn["failure_x"] is not None:
        focus = (drawn["failure_x"] - 60.0, drawn["failure_x"] + 30.0)
    bp = episode_blueprint(episode_bounds([drawn["path"]], ep.lanes, focus), [Branch().plots], title,
                           drawn["policy_outputs"])
    return rec, bp, ep


def deliver(rec: rr.RecordingStream, blueprint: rrb.Blueprint, *, save: Path | None = None,
            serve: bool = False, web_port: int = 9090, grpc_port: int = 9876, say=print) -> None:
    """Send a built recording where it goes: an ``.rrd`` file, a browser (Rerun's web viewer,
    served until interrupted) or a spawned native viewer."""
    if save is not None:
        save.parent.mkdir(parents=True, exist_ok=True)
        rec.save(save, default_blueprint=blueprint)
        rec.disconnect()  # closes the file (its footer)
        say(f"wrote {save} (open it with: rerun {save})")
        return
    if serve:
        uri = rr.serve_grpc(grpc_port=grpc_port, default_blueprint=blueprint, recording=rec)
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=uri)
        say(f"serving: open http://localhost:{web_port}/?url={uri} (Ctrl-C stops)")
        import signal

        signal.signal(signal.SIGTERM, signal.default_int_handler)  # stop on SIGTERM as on Ctrl-C
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            return
    rr.spawn(recording=rec, default_blueprint=blueprint)
    rec.flush()

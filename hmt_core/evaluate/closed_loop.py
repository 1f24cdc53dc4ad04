"""Closed-loop evaluation: the drive loop in autonomous mode on the simulator, with any `Pilot`.

`run_closed_loop(pilot, track, laps, directions, out_dir, ...)` drives `laps` laps in each direction
and reports:

- laps completed, cones moved (a cone counts when the car's footprint touches it; it then stays where
  it was pushed), off-track events (the car's rear axle beyond a cone row), the closest cone;
- per lap and per zone: the steering's mean squared error against what the noise-free expert would
  have commanded at the same pose (the paper's MSE scale: > 20 means "refine the model"), the mean
  throttle, and how often the pilot's task matched the ground-truth zone (the frame's label, as a recording
  gives it: the zone `LABEL_LOOKAHEAD` ahead of the car, which the MCN learned to name);
- the paper's criterion, three consecutive laps in each direction without moving a cone (here also
  without leaving the lane), as pass or fail;
- an MP4 of one lap (left camera, zone, task and steering drawn on it), checked to read back;
- a PNG of steering over normalized distance, pilot against expert, one panel per direction (the
  paper's test-drive figure), with the zones shaded;
- ``closed_loop.json`` with all of it; the function returns the same dict;
- with `shadows` (name -> another `Pilot`), where the closed-loop error comes from (`attribution`):
  each shadow steps on the very frames the driving pilot saw, without driving, so its error against
  the expert is measured on the driving pilot's own trajectory: a hierarchy routed by the ground-truth
  zone (`ZoneRouted`: what a perfect MCN would have steered there), PilotNet, or the hierarchy on
  PilotNet's trajectory. Beside them the error is split by where it happens: the frames the MCN routed
  to another task than the zone's, the frames near a zone boundary, and the steering before the
  low-pass (the decision's ``raw``); and the task switches are counted against the zone changes.

Result keys: ``passed`` (the criterion, both directions), ``criterion``, ``frames_per_s``, ``plot``
(all directions), ``plots`` / ``videos`` (by direction), ``video_frames`` (read back), ``json``, and
per direction in ``directions[d]``: ``laps_completed``, ``cones_moved``, ``off_track`` (events),
``steering_mse_vs_expert``, ``zone_steering_mse``, ``throttle_by_zone``, ``task_accuracy``, ``attribution`` (with shadows),
``passed``, ``closest_cone_m``, ``cone_events`` and ``laps`` (the same per lap).

It is the very same loop (`hmt_core.drive.build_vehicle`) as recording and the car; the simulator
is only its source (which also gives the noise-free expert's steering at each pose) and actuator, plus an
observer part (the logger).
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import imageio_ffmpeg
import numpy as np

from hmt_core.drive.parts import CommandMap, PilotPart
from hmt_core.drive.simulator import SimActuator, SimCamera
from hmt_core.drive.vehicle import build_vehicle
from hmt_core.errors import HmtError
from hmt_core.sim.camera import check_frame_rate
from hmt_core.sim.expert import Expert
from hmt_core.decision import make_engine
from hmt_core.sim.setup import SimSetup
from hmt_core.tasks import DIRECTIONS
from hmt_core.train.plots import pyplot, save_figure

from .offline import NEAR_BOUNDARY

CRITERION_LAPS = 3
LOST_OFFSET = 2.0  # x lane width: the car is lost beyond this lateral offset ...
LOST_SECONDS = 2.0  # ... for this long
STUCK_SECONDS = 8.0  # no 0.5 m of progress along the track for this long: the run is over


class _Logger:
    """Observer part: one row per frame, the lap video, and the stop rule (laps done, lost, timeout)."""

    name = "logger"

    def __init__(self, world, laps: int, lap_limit_s: float, video_lap: int | None, video_path: Path | None,
                 frame_rate: float, tasks):
        self.world, self.laps, self.lap_limit = world, laps, lap_limit_s
        self.rows: list[tuple] = []
        self.video_lap, self.video_path, self.rate = video_lap, video_path, frame_rate
        self.writer = None
        self.video_frames = 0
        self.names = {t.id: t.name for t in tasks}
        self.colors = {t.id: _rgb(t.color) for t in tasks}
        self.lost_since: float | None = None
        self.lap_start_time = 0.0
        self.lap_seen = -1
        self.best_progress, self.best_time = -math.inf, 0.0
        self.stopped = "laps done"
        self.shadows: list[str] | None = None  # with an attribution: the shadow pilots' names (maybe none)
        self.more: list[tuple] = []  # then per row of `rows`: (the decision's raw steering, *each shadow's)

    def run(self, rec: dict) -> None:
        t = rec["telemetry"]
        w = self.world
        lap = t["lap"]
        if lap > self.lap_seen:
            self.lap_seen, self.lap_start_time = lap, t["time"]
        d = rec.get("pilot/decision")
        if lap < self.laps:  # the run-up before the start line counts as part of the first lap
            k = max(lap, 0)
            # the zone of a row is the label a recording gives the frame (``zone_ahead``, the task the camera
            # sees, which the MCN learned to name and each servant trained on), not the zone under the car
            self.rows.append((k, t["progress"] / w.track.length - k, t["s"], t["zone_ahead"], rec["act/steering"],
                              rec["expert/steering"],
                              rec["act/throttle"], -1 if d is None else int(d.task_id), t["cones_moved"],
                              t["off_track_events"], t["time"], t["speed"], t["offset"]))
            if self.shadows is not None:
                raw = (d.extra or {}).get("raw") if d is not None else None
                self.more.append((math.nan if raw is None else float(raw),
                                  *(float(rec.get(f"shadow/{n}/steering", math.nan)) for n in self.shadows)))
            if self.video_path is not None and lap == self.video_lap and rec.get("cam/left") is not None:
                self._video(rec, t, d)
        if self.writer is not None and lap != self.video_lap:
            self.writer.release()
            self.writer = None
        # stop rules
        far = abs(t["offset"]) > LOST_OFFSET * w.track.lane_width
        self.lost_since = (self.lost_since if self.lost_since is not None else t["time"]) if far else None
        if lap >= self.laps:
            rec["stop"], self.stopped = True, "laps done"
        elif self.lost_since is not None and t["time"] - self.lost_since > LOST_SECONDS:
            rec["stop"], self.stopped = True, "lost (left the track)"
        elif t["time"] - self.lap_start_time > self.lap_limit:
            rec["stop"], self.stopped = True, "timeout (lap too slow)"
        if t["progress"] > self.best_progress + 0.5:
            self.best_progress, self.best_time = t["progress"], t["time"]
        elif t["time"] - self.best_time > STUCK_SECONDS and not rec.get("stop"):
            rec["stop"], self.stopped = True, "stuck (no progress along the track)"

    def _video(self, rec, t, d) -> None:
        img = np.ascontiguousarray(rec["cam/left"][:, :, ::-1])  # RGB -> BGR for the writer
        if self.writer is None:
            self.video_path.parent.mkdir(parents=True, exist_ok=True)
            # H.264 (yuv420p, faststart) plays in browsers; the ffmpeg binary ships in imageio-ffmpeg's wheel
            gen = imageio_ffmpeg.write_frames(str(self.video_path), (img.shape[1], img.shape[0]), fps=self.rate,
                                              codec="libx264", pix_fmt_in="bgr24", macro_block_size=2,
                                              ffmpeg_log_level="error", output_params=["-movflags", "+faststart"])
            try:
                gen.send(None)
            except (OSError, RuntimeError) as e:
                raise HmtError(f"ffmpeg cannot start an H.264 video writer ({e})", path=self.video_path) from None
            self.writer = SimpleNamespace(write=gen.send, release=gen.close)
        draw_overlay(img, zone=t["zone_ahead"], zone_name=self.names.get(t["zone_ahead"], "?"),
                     task=None if d is None else self.names.get(int(d.task_id), str(d.task_id)),
                     steering=rec["act/steering"], expert=rec.get("expert/steering"), throttle=rec["act/throttle"],
                     lap=t["lap"], frac=t["lap_fraction"], cones=t["cones_moved"], color=self.colors.get(t["zone_ahead"]))
        self.writer.write(img)
        self.video_frames += 1

    def shutdown(self) -> None:
        if self.writer is not None:
            self.writer.release()
            self.writer = None


def _rgb(color) -> tuple[int, int, int]:
    try:
        from matplotlib.colors import to_rgb

        r, g, b = to_rgb(color)
        return int(r * 255), int(g * 255), int(b * 255)
    except (ValueError, ImportError):
        return (255, 255, 255)


def draw_overlay(img: np.ndarray, *, zone: int, zone_name: str, task: str | None, steering: float,
                 expert: float | None, throttle: float, lap: int, frac: float, cones: int,
                 color=None) -> None:
    """Zone, task, steering bar (pilot white, expert green tick), throttle, lap and cones on a BGR frame."""
    h, w = img.shape[:2]
    bgr = tuple(int(c) for c in (color or (255, 255, 255))[::-1])
    cv2.rectangle(img, (0, 0), (w, 44), (0, 0, 0), -1)
    cv2.rectangle(img, (6, 6), (26, 26), bgr, -1)
    cv2.putText(img, f"zone {zone} {zone_name}", (32, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    if task is not None:
        cv2.putText(img, f"pilot task: {task}", (32, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (200, 200, 200), 1, cv2.LINE_AA)
    cv2.putText(img, f"lap {lap} {100 * frac:4.0f}%  cones moved {cones}  throttle {throttle:.2f}", (300, 22),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    # steering bar at the bottom: centre = straight, ends = +-100
    y0, x0, x1 = h - 22, 40, w - 40
    cv2.rectangle(img, (x0, y0), (x1, y0 + 12), (40, 40, 40), -1)
    cx = (x0 + x1) // 2
    cv2.line(img, (cx, y0 - 3), (cx, y0 + 15), (120, 120, 120), 1)
    px = int(cx + np.clip(steering, -100, 100) / 100 * (x1 - x0) / 2)
    cv2.rectangle(img, (min(cx, px), y0 + 2), (max(cx, px), y0 + 10), (255, 255, 255), -1)
    if expert is not None:
        ex = int(cx + np.clip(expert, -100, 100) / 100 * (x1 - x0) / 2)
        cv2.line(img, (ex, y0 - 4), (ex, y0 + 16), (0, 220, 0), 2)
    cv2.putText(img, f"steering {steering:+6.1f}" + ("" if expert is None else f"  expert {expert:+6.1f}"),
                (x0, y0 - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)


def check_video(path: Path) -> int:
    """Frames OpenCV reads back from a video file (0 if it cannot be opened)."""
    cap = cv2.VideoCapture(str(path))
    n = 0
    if cap.isOpened():
        while True:
            ok, _ = cap.read()
            if not ok:
                break
            n += 1
    cap.release()
    return n


def _mse(a: np.ndarray) -> float | None:
    return float(np.mean(a ** 2)) if a.size else None


def _by_zone(zones: np.ndarray, values: np.ndarray, fn) -> dict[str, float]:
    return {str(int(z)): fn(values[zones == z]) for z in np.unique(zones)}


def _lap_metrics(rows: np.ndarray, laps_completed: int, world_events, off_log, lap: int, tasks) -> dict:
    m = rows[:, 0] == lap
    r = rows[m]
    zone, steer, exp, thr, task = r[:, 3].astype(int), r[:, 4], r[:, 5], r[:, 6], r[:, 7].astype(int)
    err = steer - exp
    # what happens on the run-up before the start line counts against the first lap
    cones = sum(1 for e in world_events if max(e.lap, 0) == lap)
    off = sum(1 for (_, lp, _) in off_log if max(lp, 0) == lap)
    completed = lap < laps_completed
    has_task = task >= 0
    return {
        "lap": lap, "completed": bool(completed), "frames": int(m.sum()),
        "seconds": float(r[-1, 10] - r[0, 10]) if len(r) > 1 else 0.0,
        "cones_moved": cones, "off_track_events": off, "clean": bool(completed and cones == 0 and off == 0),
        "steering_mse": _mse(err), "zone_steering_mse": _by_zone(zone, err, _mse),
        "throttle_by_zone": _by_zone(zone, thr, lambda v: float(v.mean())),
        "task_accuracy": float(np.mean(task[has_task] == zone[has_task])) if has_task.any() else None,
        "max_offset_m": float(np.abs(r[:, 12]).max()) if len(r) else None,
    }


def _max_run(flags: list[bool]) -> int:
    best = cur = 0
    for f in flags:
        cur = cur + 1 if f else 0
        best = max(best, cur)
    return best


def plot_steering(curves: dict, spans: dict, path: Path, title: str) -> Path:
    """Steering over normalized lap distance, pilot vs expert, one panel per direction."""
    plt = pyplot()
    fig, axes = plt.subplots(len(curves), 1, figsize=(10, 3.2 * len(curves)), squeeze=False, sharex=True)
    for ax, (direction, c) in zip(axes[:, 0], curves.items()):
        for a, b, color, label in spans[direction]:
            ax.axvspan(a, b, color=color, alpha=0.12, lw=0, label=label)
        ax.plot(c["x"], c["expert"], color="black", lw=1.4, label="expert (same pose)")
        ax.plot(c["x"], c["pilot"], color="tab:red", lw=1.0, label="pilot")
        ax.set_ylim(-105, 105)
        ax.set_ylabel("steering")
        ax.set_title(f"{direction}: lap {c['lap']}, steering MSE {c['mse']:.1f}" if c["mse"] is not None else direction,
                     fontsize=10)
        ax.grid(alpha=0.3)
        handles, labels = ax.get_legend_handles_labels()
        uniq = dict(zip(labels, handles))
        ax.legend(uniq.values(), uniq.keys(), fontsize=7, ncol=4, loc="upper right")
    axes[-1, 0].set_xlabel("normalized distance (lap fraction)")
    fig.suptitle(title, fontsize=11)
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_figure(fig, path)


def _json_ready(o):
    """`o` as JSON can hold it: string keys, numpy scalars as Python numbers, NaN and infinities as
    null, paths as strings."""
    if isinstance(o, dict):
        return {str(k): _json_ready(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json_ready(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, Path):
        return str(o)
    return o


def fork_passages(world, engine=None, ended_early: bool = False) -> dict:
    """Each fork passage of a run: fork, lap, the route taken and (with an intent engine) the intended one,
    paired in order; with the share of intended passages whose route was the intended one. A passage the
    engine decided that the car never completed because the run ended there early (`ended_early`: it left
    the lane or hit cones and fewer laps than asked were driven) has no route taken (``taken`` None) and
    counts as not followed; a run that drove all its laps ends on the start line, where a fork just ahead
    may already be decided: that passage is not one of the run's."""
    log = engine.log if engine is not None else []
    intended = {e["passage"]: e["intended"] for e in log}
    rows = [{"fork": p.fork, "lap": p.lap, "taken": p.route, "intended": intended.get(k)}
            for k, p in enumerate(world.passages)]
    if ended_early:  # the passage under way when the run ended; a lost car's later decisions are not passages
        rows += [{"fork": e["fork"], "lap": world.lap, "taken": None, "intended": e["intended"]}
                 for e in log if e["passage"] >= len(world.passages)][:1]
    with_intent = [r for r in rows if r["intended"]]
    return {"passages": rows, "with_intent": len(with_intent),
            "followed": sum(r["taken"] == r["intended"] for r in with_intent),
            "followed_share": (sum(r["taken"] == r["intended"] for r in with_intent) / len(with_intent)
                               if with_intent else None),
            "taken": {r: sum(x["taken"] == r for x in rows) for r in sorted({x["taken"] for x in rows} - {None})},
            "unfinished": sum(r["taken"] is None for r in rows)}


def twin(dispatcher, decide=None):
    """A second dispatcher over the same models and settings, with its own live state (a shadow pilot's);
    `decide`: its decision hook (None: the original's)."""
    d = dispatcher
    return type(d)(d.classifier, d.servants, d.tasks, device=str(d.device), decide=decide or d.decide,
                   eager=d.eager, handover=d.handover, warm=d.warm, fuse=d.stem is not None, task_filter=d.task_filter)


class ZoneRouted:
    """A hierarchy routed by the ground-truth zone (``telemetry["zone_ahead"]``, the label a recording gives
    the frame) instead of its MCN's choice:
    the steering a perfect MCN would give, with the same servants, handover and low-pass (a frame whose
    zone is not a task falls back to the MCN). A shadow of `attribution`; its own dispatcher state."""

    def __init__(self, dispatcher):
        self.index = {t.id: i for i, t in enumerate(dispatcher.tasks)}
        self.zone = -1
        self.dispatcher = twin(dispatcher, decide=self._decide)

    def _decide(self, probs) -> int:
        return self.index.get(self.zone, int(np.argmax(probs)))

    def reset(self) -> None:
        self.dispatcher.reset()

    def step(self, frame, **telemetry):
        self.zone = int(telemetry.get("zone_ahead", telemetry.get("zone", -1)))
        return self.dispatcher.step(frame, **telemetry)


FLICKER_FRAMES = 5  # a task switch undone within this many frames is a flicker


def _switches(seq: np.ndarray) -> np.ndarray:
    """Indices i where seq[i] != seq[i - 1]."""
    return np.flatnonzero(seq[1:] != seq[:-1]) + 1 if len(seq) > 1 else np.zeros(0, np.int64)


MAX_LAG = 3  # frames: the attribution's lag search (`lag_mse`)


def attribution(rows: np.ndarray, more: np.ndarray, shadows: list[str], laps: int, routes: bool = True) -> dict:
    """Where one direction's closed-loop steering error lies (rows and more as `_Logger` keeps them):
    the whole MSE against the expert; the MSE before the low-pass (the decision's raw output); on the
    frames routed to another task than the zone's and on the others; within `NEAR_BOUNDARY` of a
    zone change and farther; task switches and flickers (a switch undone within `FLICKER_FRAMES`) per
    lap against the zone changes per lap; and each shadow pilot's MSE on the same frames. `routes`: False
    for a pilot that does not choose tasks (PilotNet), whose routing figures are then None."""
    zone, steer, exp, task = rows[:, 3].astype(int), rows[:, 4], rows[:, 5], rows[:, 7].astype(int)
    err = steer - exp
    out: dict = {"frames": int(len(rows)), "steering_mse": _mse(err)}
    raw = more[:, 0] if len(more) else np.zeros(0)
    out["raw_mse"] = _mse(raw - exp) if len(raw) and np.isfinite(raw).all() else None
    routed = (task >= 0) if routes else np.zeros(len(rows), bool)
    wrong = routed & (task != zone)
    out["misrouted_share"] = float(wrong.mean()) if routes and len(rows) else None
    out["misrouted_mse"], out["routed_mse"] = _mse(err[wrong]), _mse(err[routed & ~wrong])
    near = np.zeros(len(rows), bool)
    for i in _switches(zone):
        near[max(0, i - NEAR_BOUNDARY):i + NEAR_BOUNDARY] = True
    out["near_boundary_share"] = float(near.mean()) if len(rows) else None
    out["near_boundary_mse"], out["elsewhere_mse"] = _mse(err[near]), _mse(err[~near])
    sw = _switches(task[routed]) if routed.any() else np.zeros(0, np.int64)
    flicker = int(np.sum(np.diff(sw) <= FLICKER_FRAMES)) if len(sw) > 1 else 0
    n = max(1, laps)
    out.update(task_switches_per_lap=len(sw) / n if routes else None,
               flickers_per_lap=flicker / n if routes else None, zone_changes_per_lap=len(_switches(zone)) / n)
    out["shadows"] = {name: _mse(more[:, 1 + k] - exp) for k, name in enumerate(shadows)} if len(more) else {}
    out["mse_by_lag"] = lag_mse(rows[:, 0], steer, exp)
    out["lag_frames"] = min(out["mse_by_lag"], key=out["mse_by_lag"].get) if out["mse_by_lag"] else None
    out["phase_by_zone"] = phase_by_zone(rows[:, 0], zone, steer, exp)
    return out


def phase_by_zone(lap: np.ndarray, zone: np.ndarray, steer: np.ndarray, exp: np.ndarray) -> dict[str, dict]:
    """Per zone: how far ahead of the expert the pilot steers, in fractions of a frame, and what is left.

    With d the expert's change per frame (central differences within each lap), the error against the
    expert is fitted as ``lead * d + c`` (least squares): a pilot that steers what the expert steers a
    fraction f of a frame later has lead = f (f < 0: late). ``mse`` is the zone's MSE, ``mse_without_lead``
    what remains once that phase is taken out (the error that no low-pass or label lead can remove:
    the servant's shape of the steering), ``bias`` the mean error. Integer lags over the whole lap are
    `lag_mse`'s; this one is per zone, where each servant steers."""
    d = np.zeros(len(exp))
    for v in np.unique(lap):
        m = np.flatnonzero(lap == v)
        if len(m) > 1:
            d[m] = np.gradient(exp[m])
    out = {}
    for z in np.unique(zone):
        m = zone == z
        e, g = steer[m] - exp[m], d[m]
        gc = g - g.mean()
        gg = float(gc @ gc)
        lead = float((e - e.mean()) @ gc) / gg if gg > 0 else 0.0  # with an intercept: a bias is not a phase
        out[str(int(z))] = {"frames": int(m.sum()), "mse": _mse(e), "lead_frames": lead,
                            # the phase taken out about its mean: the bias stays, so this is never above mse
                            "mse_without_lead": _mse(e - lead * gc), "bias": float(e.mean())}
    return out


def lag_mse(lap: np.ndarray, steer: np.ndarray, exp: np.ndarray, most: int = MAX_LAG) -> dict[int, float]:
    """The pilot's steering at frame i against the expert's at frame i - k, for k = 0..`most`, within each
    lap: a pilot that steers like the expert a frame late scores best at k = 1. A network trained on
    steering recorded with a driver's lag drives that lag (`trainer.label_lead` takes it out)."""
    out = {}
    for k in range(most + 1):
        e = [steer[m][k:] - exp[m][:m.sum() - k] for m in (lap == v for v in np.unique(lap)) if m.sum() > k]
        if e:
            out[k] = _mse(np.concatenate(e))
    return out


def run_closed_loop(pilot, track="five_zone", laps: int = 3, directions=DIRECTIONS, out_dir="runs/closed_loop",
                    seed: int = 0, video: bool = True, vehicle="xmaxx", camera="zed", frame_rate: float | None = None,
                    randomize: bool = False, video_lap: int = 0, tasks=None, name: str | None = None,
                    progress: bool = False, intents=None, destination: str | None = None,
                    thresholds=None, shadows: dict | None = None) -> dict:
    """Drive `pilot` (a `hmt_core.interfaces.Pilot`) `laps` laps each way; report, plot, video, JSON.

    On a track with forks each direction's report lists every fork passage: the route the car took and,
    when `intents` (a queue, or ``random``: a seeded draw per passage) or a `destination` is given and the
    pilot has a decision hook (``pilot.decide``: the hierarchy), the intended route, handed to an
    ``intent`` decision engine (`hmt_core.decision`) with the track's route map for that direction."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    setup = SimSetup.create(track, vehicle, camera, seed=seed, randomize=randomize, tasks=tasks)
    rate = float(setup.camera.frame_rate) if frame_rate is None else check_frame_rate(frame_rate)
    pname = name or type(pilot).__name__
    lap_limit = 3.0 * setup.expected_lap_seconds() + 10.0
    color = {t.id: t.color for t in setup.tasks}
    tname = {t.id: t.name for t in setup.tasks}
    result: dict = {"pilot": pname, "track": setup.track.name, "track_file": setup.track.source,
                    "vehicle": setup.vehicle.name, "camera": setup.camera.name, "seed": seed, "frame_rate": rate,
                    "randomize": randomize, "laps_requested": laps, "directions": {}}
    curves, spans, profiles = {}, {}, {}
    video_path = out / "lap.mp4" if video else None
    frames_total, wall_total = 0, 0.0
    for i, direction in enumerate(directions):
        run = setup.run(direction)
        world = run.world
        shadow = Expert(run.track, setup.vehicle, setup.tasks, noise=False, drift=False)
        engine = None
        if (intents is not None or destination is not None) and hasattr(pilot, "decide"):
            engine = make_engine("intent", [t.id for t in pilot.tasks], run.track.route_map(), intents=intents,
                                 destination=destination, seed=seed * 2 + i, thresholds=thresholds,
                                 segments=run.track.named_segments())
        logger = _Logger(world, laps, lap_limit, video_lap if (video and i == 0) else None,
                         video_path if i == 0 else None, rate, setup.tasks)
        logger.shadows = None if shadows is None else list(shadows)
        watchers = [PilotPart(p, prefix=f"shadow/{n}", name=f"shadow:{n}") for n, p in (shadows or {}).items()]
        loop = build_vehicle(SimCamera(world, run.renderer, frame_rate=rate, reference=shadow), SimActuator(world),
                             mode="autonomous", pilot=pilot, extra=[*watchers, logger],
                             commands=CommandMap.of(setup.vehicle))
        t0 = time.perf_counter()
        decide = getattr(pilot, "decide", None)
        try:
            if engine is not None:
                pilot.decide = engine
            loop.run()
        finally:
            if engine is not None:
                pilot.decide = decide
        wall = time.perf_counter() - t0
        frames = loop.profiler.stats().get("loop", {}).get("calls", 0)
        frames_total += frames
        wall_total += wall
        profiles[direction] = loop.profiler
        rows = np.array(logger.rows, dtype=np.float64).reshape(-1, 13)
        done = max(0, min(world.lap, laps))
        per_lap = [_lap_metrics(rows, done, world.events, world.off_track_log, k, setup.tasks)
                   for k in sorted({int(v) for v in rows[:, 0]})]
        zone, err = rows[:, 3].astype(int), rows[:, 4] - rows[:, 5]
        clean = [lp["clean"] for lp in per_lap]
        task = rows[:, 7].astype(int)
        result["directions"][direction] = {
            "laps_completed": done, "stopped": logger.stopped,
            "cones_moved": world.cones_moved, "off_track_events": world.off_track_events,
            "clean_laps": int(sum(clean)), "max_consecutive_clean": _max_run(clean),
            "pass": _max_run(clean) >= CRITERION_LAPS,
            "steering_mse": _mse(err), "zone_steering_mse": _by_zone(zone, err, _mse),
            "throttle_by_zone": _by_zone(zone, rows[:, 6], lambda v: float(v.mean())),
            "task_accuracy": float(np.mean(task[task >= 0] == zone[task >= 0])) if (task >= 0).any() else None,
            "closest_cone_m": world.closest if math.isfinite(world.closest) else None,
            "cone_events": [{"cone": e.cone, "lap": e.lap, "s": round(e.s, 2), "zone": e.zone,
                             "time": round(e.time, 2)} for e in world.events],
            "frames": frames, "seconds": wall, "frames_per_s": frames / max(wall, 1e-9),
            "laps": per_lap,
        }
        if shadows is not None:
            more = np.array(logger.more, dtype=np.float64).reshape(-1, 1 + len(logger.shadows))
            result["directions"][direction]["attribution"] = attribution(rows, more, logger.shadows, max(done, 1),
                                                                         routes=hasattr(pilot, "decide"))
        if run.track.forks:
            result["directions"][direction]["fork_passages"] = fork_passages(world, engine, ended_early=done < laps)
        dr = result["directions"][direction]
        dr.update(passed=dr["pass"], off_track=dr["off_track_events"], steering_mse_vs_expert=dr["steering_mse"])
        k = video_lap if any(lp["lap"] == video_lap for lp in per_lap) else (per_lap[0]["lap"] if per_lap else None)
        if k is not None:
            m = rows[:, 0] == k
            curves[direction] = {"x": rows[m, 1], "pilot": rows[m, 4], "expert": rows[m, 5], "lap": k,
                                 "mse": _mse(err[m])}
            spans[direction] = [(a / run.track.length, b / run.track.length, color.get(z, "grey"),
                                 f"{z} {tname.get(z, '')}") for a, b, z in run.track.zone_spans()]
        if progress:
            d = result["directions"][direction]
            print(f"{direction}: {d['laps_completed']}/{laps} laps, {d['cones_moved']} cones moved, "
                  f"{d['off_track_events']} off track, steering MSE {d['steering_mse'] or float('nan'):.2f}, "
                  f"{d['frames_per_s']:.0f} frames/s ({d['stopped']})")
    if laps < CRITERION_LAPS:
        crit = False
        note = f"needs at least {CRITERION_LAPS} laps per direction (ran {laps})"
    else:
        crit = all(result["directions"][d]["pass"] for d in directions)
        note = ""
    result["criterion"] = {"rule": f"{CRITERION_LAPS} consecutive laps in each direction without moving a cone "
                                   "(or leaving the lane)", "pass": bool(crit), "note": note}
    result["passed"] = bool(crit)
    result["frames_per_s"] = frames_total / max(wall_total, 1e-9)
    result["profile"] = {d: p.stats() for d, p in profiles.items()}
    title = f"{pname} on {setup.track.name}: steering over the lap vs the expert"
    if curves:
        result["plot"] = str(plot_steering(curves, spans, out / "steering.png", title))
        result["plots"] = {d: str(plot_steering({d: c}, spans, out / f"steering_{d}.png", title))
                           for d, c in curves.items()}
    if video_path is not None:
        ok = video_path.exists()
        result["video"] = str(video_path) if ok else None
        result["video_frames"] = check_video(video_path) if ok else 0
        result["videos"] = {directions[0]: str(video_path)} if ok and result["video_frames"] else {}
    result["json"] = str(out / "closed_loop.json")
    Path(result["json"]).write_text(json.dumps(_json_ready(result), indent=2))
    result["profile_report"] = {d: p.report(f"drive loop, autonomous {d} (ms)") for d, p in profiles.items()}
    return result

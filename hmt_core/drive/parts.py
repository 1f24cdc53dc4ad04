"""Platform-neutral drive-loop parts: the pilot, the mode switch, the lap recorder.

Nothing here knows whether the frames come from the simulator or the ZED, or whether the command goes
to the simulated car or the Arduino.
"""
from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hmt_core.data.calibration import PwmCalibration
from hmt_core.data.laplog import LapRecorder
from hmt_core.errors import HmtError


@dataclass(frozen=True)
class CommandMap:
    """Normalized command <-> receiver pulse widths for one car (steering calibration, throttle range)."""

    calibration: PwmCalibration
    throttle_neutral_us: float = 1500.0
    throttle_full_us: float = 2000.0

    @classmethod
    def of(cls, vehicle) -> CommandMap:
        """From a `hmt_core.sim.vehicle.VehicleModel` (or anything with the same three attributes)."""
        return cls(vehicle.calibration, float(vehicle.throttle_neutral_us), float(vehicle.throttle_full_us))

    def steering_pwm(self, steering: float) -> int:
        return round(float(self.calibration.to_pwm(steering)))

    def steering(self, pwm: float) -> float:
        return float(self.calibration.to_steering(pwm))

    def throttle_pwm(self, throttle: float) -> int:
        t = float(np.clip(throttle, 0.0, 1.0))
        return round(self.throttle_neutral_us + t * (self.throttle_full_us - self.throttle_neutral_us))

    def throttle(self, pwm: float) -> float:
        span = self.throttle_full_us - self.throttle_neutral_us
        return float(np.clip((float(pwm) - self.throttle_neutral_us) / span, 0.0, 1.0))


class PilotPart:
    """Runs a `Pilot` on ``cam/frame`` (+ ``telemetry`` as keyword arguments) in the given modes and
    writes ``<prefix>/steering``, ``<prefix>/throttle``, ``<prefix>/task_id`` and ``<prefix>/decision``."""

    def __init__(self, pilot, prefix: str = "pilot", modes=("autonomous",), name: str | None = None):
        self.pilot = pilot
        self.prefix = prefix
        self.modes = tuple(modes)
        self.name = name or f"{prefix}:{type(pilot).__name__}"
        self._reset = False

    def run(self, record: dict) -> None:
        if record.get("mode") not in self.modes:
            return
        if not self._reset:
            self.pilot.reset()
            self._reset = True
        d = self.pilot.step(record.get("cam/frame"), **(record.get("telemetry") or {}))
        p = self.prefix
        record[f"{p}/steering"] = float(np.clip(d.steering, -100.0, 100.0))
        record[f"{p}/throttle"] = float(np.clip(d.throttle, 0.0, 1.0))
        record[f"{p}/task_id"] = int(d.task_id)
        record[f"{p}/decision"] = d


class ModeSwitch:
    """Picks who drives: ``user/*`` in manual and recording mode, ``pilot/*`` in autonomous mode, into
    ``act/steering``, ``act/throttle`` and their pulse widths ``act/steering_pwm``, ``act/throttle_pwm``.
    A user input that arrives as pulse widths (the RC receiver) passes through unchanged, so the lap
    log stores exactly what the receiver reported."""

    name = "mode"

    def __init__(self, commands: CommandMap | None = None):
        self.commands = commands

    def run(self, record: dict) -> None:
        src = "pilot" if record.get("mode") == "autonomous" else "user"
        cm = self.commands or record.get("commands")
        steer_pwm = record.get(f"{src}/steering_pwm") if src == "user" else None
        thr_pwm = record.get(f"{src}/throttle_pwm") if src == "user" else None
        steer = record.get(f"{src}/steering")
        thr = record.get(f"{src}/throttle")
        if steer is None and steer_pwm is not None and cm is not None:
            steer = cm.steering(steer_pwm)
        if thr is None and thr_pwm is not None and cm is not None:
            thr = cm.throttle(thr_pwm)
        steer = 0.0 if steer is None else float(steer)
        thr = 0.0 if thr is None else float(thr)
        record["act/steering"], record["act/throttle"] = steer, thr
        if cm is not None:
            record["act/steering_pwm"] = int(steer_pwm) if steer_pwm is not None else cm.steering_pwm(steer)
            record["act/throttle_pwm"] = int(thr_pwm) if thr_pwm is not None else cm.throttle_pwm(thr)


class LapRecorderPart:
    """In recording mode, writes every frame through `hmt_core.data.laplog.LapRecorder`, one file per lap.

    `path_for(lap)` names the file of lap ``record["lap"]`` (None: do not record that lap, e.g. it exists
    already or the frame is from a run-up before the start line). A file is written under a
    ``.partial`` name and renamed when its lap is complete, so a crash never leaves a file that looks
    finished; an existing file is never overwritten. At shutdown the open lap is kept when
    `keep_partial_lap` (the car: a session is one file) and deleted otherwise (the simulator: reruns
    re-record it). `frames` counts the frames in kept files."""

    name = "recorder"

    def __init__(self, path_for: Callable[[int], Path | None], *, direction: str, track: str, vehicle: str,
                 camera: str, calibration: PwmCalibration, modes=("recording",), keep_partial_lap: bool = False,
                 frame_shape=(376, 672, 3), on_lap: Callable[[int, Path], None] | None = None):
        self.path_for = path_for
        self.meta = {"direction": direction, "track": track, "vehicle": vehicle, "camera": camera, "calibration": calibration}
        self.modes = tuple(modes)
        self.keep_partial = keep_partial_lap
        self.frame_shape = tuple(frame_shape)
        self.on_lap = on_lap
        self.written: list[Path] = []
        self._lap_frames = 0
        self._lap = None
        self._rec = None
        self._tmp: Path | None = None
        self._path: Path | None = None
        self.frames = 0

    @staticmethod
    def partial_name(path: Path) -> Path:
        return path.with_name(path.stem + ".partial" + path.suffix)

    def _open(self, lap: int) -> None:
        path = self.path_for(lap)
        self._lap = lap
        if path is None:
            return
        path = Path(path)
        if path.exists():
            raise HmtError("lap log exists already; refusing to overwrite it", path=path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.partial_name(path)
        if tmp.exists():  # our own leftover from an interrupted run
            tmp.unlink()
        self._rec = LapRecorder(tmp, frame_shape=self.frame_shape, **self.meta)
        self._rec.__enter__()
        self._tmp, self._path = tmp, path
        self._lap_frames = 0

    def _close(self, complete: bool) -> None:
        if self._rec is None:
            return
        self._rec.close()
        tmp, path = self._tmp, self._path
        self._rec = self._tmp = self._path = None
        if complete:
            if path.exists():
                raise HmtError("lap log appeared while recording; refusing to overwrite it", path=path)
            os.replace(tmp, path)
            self.written.append(path)
            if self.on_lap:
                self.on_lap(self._lap, path)
        else:
            tmp.unlink(missing_ok=True)
            self.frames -= self._lap_frames

    def run(self, record: dict) -> None:
        if record.get("mode") not in self.modes:
            return
        lap = int(record.get("lap", 0))
        if lap != self._lap:
            self._close(complete=True)
            self._open(lap)
        if self._rec is None or record.get("cam/left") is None:
            return
        self._rec.append(record["cam/left"], record["cam/right"], int(record["act/steering_pwm"]),
                         int(record["act/throttle_pwm"]), float(record.get("cam/frame_rate", 0.0)),
                         float(record.get("time", 0.0)), int(record.get("zone", -1)))
        self.frames += 1
        self._lap_frames += 1

    def shutdown(self) -> None:
        self._close(complete=self.keep_partial)

"""Platform-neutral drive-loop parts: the pilot, the mode switch, the lap recorder, and the loop's faults.

Nothing here knows whether the frames come from the simulator or the ZED, or whether the command goes
to the simulated car or the Arduino.

Faults (docs/deploy.md#faults): a part that meets a fault the loop rides through (a failed camera read,
a stale receiver reading) counts it with `count_fault` in ``record["faults"]`` and says so once per
episode with `warn`; a fault that ends the run (a lost camera, a dead serial port) raises `DriveFault`,
and the loop shuts every part down (the actuator sends neutral) before the one line is printed.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hmt_core.data.calibration import PwmCalibration
from hmt_core.data.laplog import LapRecorder, publish, unique_name, writer_alive
from hmt_core.errors import HmtError


class DriveFault(HmtError):
    """A fault of the car that ends the drive loop (a lost camera, a dead serial port): one line naming the
    device, exit 2. Raised by a part; `Vehicle.run` shuts every part down (neutral) before it propagates."""


def count_fault(record: dict, kind: str, n: int = 1) -> int:
    """Count one fault of `kind` in ``record["faults"]``; returns the new count."""
    faults = record.setdefault("faults", {})
    faults[kind] = faults.get(kind, 0) + n
    return faults[kind]


def warn(message: str) -> None:
    """One line on stdout while the loop runs (stderr is kept for the one error line)."""
    print(f"warning: {message}", flush=True)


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
    writes ``<prefix>/steering``, ``<prefix>/throttle``, ``<prefix>/task_id`` and ``<prefix>/decision``.
    A tick whose source failed (``cam/ok`` False: a failed camera read) is skipped without calling the
    pilot: the steering is held, the throttle is neutral, ``<prefix>/skipped`` is True."""

    def __init__(self, pilot, prefix: str = "pilot", modes=("autonomous",), name: str | None = None):
        self.pilot = pilot
        self.prefix = prefix
        self.modes = tuple(modes)
        self.name = name or f"{prefix}:{type(pilot).__name__}"
        self._reset = False
        self._bad = False

    def run(self, record: dict) -> None:
        if record.get("mode") not in self.modes:
            return
        p = self.prefix
        if record.get("cam/ok") is False:  # the source failed this tick: no frame, no decision
            record[f"{p}/steering"] = float(record.get(f"{p}/steering", 0.0))  # held, like the board's fail-safe
            record[f"{p}/throttle"] = 0.0  # neutral for this tick
            record[f"{p}/skipped"] = True
            return
        if not self._reset:
            self.pilot.reset()
            self._reset = True
        try:
            d = self.pilot.step(record.get("cam/frame"), **(record.get("telemetry") or {}))
        except (KeyboardInterrupt, HmtError):
            raise
        except Exception as e:  # a pilot that raises ends the run: the loop's shutdown sends neutral
            raise DriveFault(f"the pilot raised {type(e).__name__}: {e}; stopped with neutral throttle",
                             path=self.name) from e
        if not (np.isfinite(d.steering) and np.isfinite(d.throttle)):  # NaN / inf: neutral, steering held
            count_fault(record, f"{p}_nonfinite")
            if not self._bad:
                self._bad = True
                warn(f"{self.name}: returned steering {d.steering}, throttle {d.throttle}: not used, neutral "
                     "throttle, steering held")
            record[f"{p}/steering"] = float(record.get(f"{p}/steering", 0.0))
            record[f"{p}/throttle"] = 0.0
            record[f"{p}/skipped"] = True
            return
        self._bad = False
        record[f"{p}/skipped"] = False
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
    ``.partial`` name and published under its name when its lap is complete (never over an existing
    file), so a crash never leaves a file that looks finished. At shutdown the open lap is kept when
    `keep_partial_lap` (the car: a session is one file) and deleted otherwise (the simulator: reruns
    re-record it). `frames` counts the frames in kept files.

    Names: with `unique_names` (default: `keep_partial_lap`, the car) each file gets a random suffix
    (``car_<stamp>-3fa2c1.h5``) and is created exclusively, so two sessions started within the same
    second never share a file. Without it (the simulator, whose names are deterministic) a leftover
    ``.partial`` file of a dead run is replaced, and a live one (another recorder writing it now) is an
    error. A write that fails (a full disk, a file-size limit: `LapLogFull`) stops recording: on the car
    the committed frames are published (a crashed lap log: it reads, and ``hmt laplog check
    repair=true`` cleans it), on the simulator the incomplete lap is removed; then the error is raised
    (the loop shuts down, the actuator goes to neutral)."""

    name = "recorder"

    def __init__(self, path_for: Callable[[int], Path | None], *, direction: str, track: str, vehicle: str,
                 camera: str, calibration: PwmCalibration, modes=("recording",), keep_partial_lap: bool = False,
                 frame_shape=(376, 672, 3), on_lap: Callable[[int, Path], None] | None = None,
                 unique_names: bool | None = None, min_free_bytes: int | None = None):
        self.path_for = path_for
        self.meta = {"direction": direction, "track": track, "vehicle": vehicle, "camera": camera, "calibration": calibration}
        self.modes = tuple(modes)
        self.keep_partial = keep_partial_lap
        self.unique = keep_partial_lap if unique_names is None else bool(unique_names)
        self.min_free_bytes = min_free_bytes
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
        path.parent.mkdir(parents=True, exist_ok=True)
        for attempt in range(8):
            final = unique_name(path) if self.unique else path
            tmp = self.partial_name(final)
            if final.exists() or final.is_symlink():
                if self.unique:
                    continue
                raise HmtError("lap log exists already; refusing to overwrite it", path=final)
            if tmp.exists() or tmp.is_symlink():
                if self.unique:
                    continue
                if writer_alive(tmp):
                    raise HmtError("another recorder is writing this lap now; refusing to touch its file",
                                   path=tmp)
                tmp.unlink()  # a dead run's leftover of this deterministic lap: it is recorded again now
            try:
                self._rec = LapRecorder(tmp, frame_shape=self.frame_shape, min_free_bytes=self.min_free_bytes,
                                        **self.meta)
            except HmtError as e:
                if self.unique and attempt < 7 and tmp.exists():  # another session took the name first
                    continue
                if e.path == str(tmp) and not tmp.exists():  # name the lap, not a file that is not there
                    raise type(e)(e.message, final) from None
                raise
            break
        self._rec.__enter__()
        self._tmp, self._path = tmp, final
        self._lap_frames = 0

    def _close(self, complete: bool) -> None:
        if self._rec is None:
            return
        rec, tmp, path = self._rec, self._tmp, self._path
        self._rec = self._tmp = self._path = None
        try:
            rec.close()
        except HmtError as e:
            if not getattr(rec, "failed", False):
                raise
            e.committed = rec.n_committed
            self._failed(e, tmp, path)
        if complete:
            publish(tmp, path)
            self.written.append(path)
            if self.on_lap:
                self.on_lap(self._lap, path)
        else:
            tmp.unlink(missing_ok=True)
            self.frames -= self._lap_frames

    def _failed(self, e: HmtError, tmp: Path, path: Path):
        """A write failed (the recorder has already abandoned the file): keep or remove the lap, raise."""
        if self.keep_partial:
            self.frames -= max(self._lap_frames - e.committed, 0)
            try:
                publish(tmp, path)
            except HmtError:
                raise type(e)(e.message, tmp) from None
            self.written.append(path)
            raise type(e)(e.message, path) from None
        tmp.unlink(missing_ok=True)
        self.frames -= self._lap_frames
        raise type(e)(e.message.split(";")[0] + "; the incomplete lap was removed (a rerun records it again)",
                      path) from None

    def run(self, record: dict) -> None:
        if record.get("mode") not in self.modes:
            return
        lap = int(record.get("lap", 0))
        if lap != self._lap:
            self._close(complete=True)
            self._open(lap)
        if self._rec is None or record.get("cam/left") is None:
            return
        try:
            self._rec.append(record["cam/left"], record["cam/right"], int(record["act/steering_pwm"]),
                             int(record["act/throttle_pwm"]), float(record.get("cam/frame_rate", 0.0)),
                             float(record.get("time", 0.0)), int(record.get("zone", -1)), record.get("options"),
                             record.get("expert/steering"))
        except HmtError as e:
            if not getattr(self._rec, "failed", False):
                raise
            rec, tmp, path = self._rec, self._tmp, self._path
            self._rec = self._tmp = self._path = None
            e.committed = rec.n_committed
            self._failed(e, tmp, path)
        self.frames += 1
        self._lap_frames += 1

    def shutdown(self) -> None:
        self._close(complete=self.keep_partial)

"""The car's hardware as drive-loop parts: the ZED over OpenCV, the Arduino over a serial line.

`ZedCamera` opens the ZED as a UVC camera with OpenCV: one side-by-side frame of 1344x376 (left eye
on the left half), split into left and right 672x376 RGB frames. Any OpenCV source works (a device
index, a device path, or a recorded side-by-side video file, which is how it is tested).

`ArduinoSerial` talks to the Arduino Mega with a line protocol (docs/deploy.md), ASCII, ``\\n``
terminated, 115200 baud by default:

- Arduino -> host, about 50 times a second: ``RC <steering_us> <throttle_us>``, the pulse widths
  the RC receiver reports (what the driver does with the transmitter); ``# ...`` lines are log text.
- host -> Arduino: ``MODE manual|recording|autonomous`` on every mode change (in manual and recording
  mode the Arduino passes the receiver's pulses through to the steering servo and the speed
  controller; in autonomous mode it outputs the host's commands); ``CMD <steering_us> <throttle_us>``
  once per loop in autonomous mode. The Arduino's watchdog returns the throttle to neutral when no
  ``CMD`` arrived for 300 ms in autonomous mode.

The receiver part (`ArduinoSerial.receiver()`) runs early in the loop and writes ``user/steering_pwm``,
``user/throttle_pwm`` (and their normalized values); the `ArduinoSerial` object itself is the loop's
actuator and sends the mode and ``act/*`` commands.

Faults (docs/deploy.md#faults): a failed camera read is skipped (``cam/ok`` False: the pilot is not
called, neutral throttle for that tick) and counted; `max_failed_reads` in a row end the run with a
`DriveFault`, and the end of a video file ends it cleanly (``stop_reason``). Every receiver reading
carries its time, and one older than `max_age` is not used (manual and recording mode: no user
command, so neutral throttle is recorded and forwarded; counted as ``receiver_stale``). A serial port
that fails a read or a write is a `DriveFault` naming the port; the loop's shutdown then tries to send
neutral and the board's own fail-safe covers the rest.
"""
from __future__ import annotations

import contextlib
import os
import time

import cv2
import numpy as np
import serial

from hmt_core.errors import ConfigError, HmtError
from hmt_core.data.preprocess import stereo_to_input
from .parts import CommandMap, DriveFault, count_fault, warn


class ZedCamera:
    name = "zed_camera"

    def __init__(self, device: int | str = 0, width: int = 1344, height: int = 376, frame_rate: float = 15.0,
                 network_input: bool = True, max_failed_reads: int = 5):
        if int(max_failed_reads) < 1:
            raise ConfigError(f"deploy.camera.max_failed_reads must be at least 1, got {max_failed_reads}")
        self.device = device
        # FFmpeg's own decode messages would be extra lines on stderr: the loop counts and reports failed reads
        # itself, and stderr is for the one error line (OPENCV_FFMPEG_LOGLEVEL=24 shows them again)
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
        self.cap = cv2.VideoCapture(device)
        if not self.cap.isOpened():
            raise HmtError(f"cannot open camera {device!r} with OpenCV")
        if isinstance(device, int):
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
            self.cap.set(cv2.CAP_PROP_FPS, frame_rate)
        self.nominal_rate = float(frame_rate)
        self.network_input = network_input
        self.max_failed_reads = int(max_failed_reads)
        self.is_file = isinstance(device, str) and os.path.isfile(device)
        self.frame_count = max(int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0) if self.is_file else 0
        self.t_last: float | None = None
        self.frames = 0  # frames delivered
        self.failed_reads = 0  # reads that failed (skipped ticks), in all
        self.failed_in_a_row = 0

    def _at_end(self) -> bool:
        """A failed read that is a video file's end (every frame of its header read or failed), not a fault."""
        return self.is_file and self.frame_count > 0 and self.frames + self.failed_reads >= self.frame_count

    @staticmethod
    def split(frame_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A side-by-side BGR frame -> (left, right) RGB halves."""
        if frame_bgr.ndim != 3 or frame_bgr.shape[1] % 2:
            raise HmtError(f"camera frame {frame_bgr.shape} is not a side-by-side stereo pair")
        half = frame_bgr.shape[1] // 2
        rgb = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2RGB)
        return np.ascontiguousarray(rgb[:, :half]), np.ascontiguousarray(rgb[:, half:])

    def run(self, record: dict) -> None:
        ok, frame = self.cap.read()
        now = time.time()
        if not ok or frame is None:
            record["cam/left"] = record["cam/right"] = record["cam/frame"] = None
            record["cam/ok"] = False
            if self._at_end():
                record["stop"] = True
                record["stop_reason"] = f"camera {self.device}: end of stream after {self.frames} frames"
                return
            self.failed_reads += 1
            self.failed_in_a_row += 1
            count_fault(record, "camera_read")
            if self.failed_in_a_row >= self.max_failed_reads:
                raise DriveFault(f"camera: {self.failed_in_a_row} reads in a row failed after {self.frames} frames "
                                 "(lost or ended early); stopped with neutral throttle", path=str(self.device))
            if self.failed_in_a_row == 1:
                warn(f"camera {self.device}: a read failed after {self.frames} frames: tick skipped, neutral throttle")
            return
        self.failed_in_a_row = 0
        record["cam/ok"] = True
        left, right = self.split(frame)
        rate = self.nominal_rate if self.t_last is None or now <= self.t_last else 1.0 / (now - self.t_last)
        self.t_last = now
        self.frames += 1
        record["time"] = now
        record["cam/left"], record["cam/right"] = left, right
        record["cam/frame"] = stereo_to_input(left, right) if self.network_input else None
        record["cam/frame_rate"] = float(rate)
        record["cam/dt"] = 1.0 / self.nominal_rate

    def shutdown(self) -> None:
        self.cap.release()


class _Receiver:
    """The receiver side of the Arduino link as a part (user input).

    Writes ``user/rc_age`` (seconds, an upper bound; None before the first reading). A reading older than
    the link's `max_age` is not used: no ``user/*`` command this tick (the mode switch records and
    forwards neutral throttle and centred steering), ``user/stale`` True, and in manual and recording
    mode the tick is counted (``receiver_stale``, or ``receiver_none`` before any reading) and the
    episode's start is one warning line."""

    name = "arduino_rc"

    def __init__(self, link: ArduinoSerial):
        self.link = link
        self.stale = False

    def run(self, record: dict) -> None:
        link = self.link
        link.poll()
        age = link.receiver_age()
        record["user/rc_age"] = age
        if age is None or age > link.max_age:  # no (recent) receiver reading: no user command
            for k in ("user/steering_pwm", "user/throttle_pwm", "user/steering", "user/throttle"):
                record.pop(k, None)
            record["user/stale"] = True
            if record.get("mode") in ("manual", "recording"):  # autonomous: the pilot drives, only the age is kept
                count_fault(record, "receiver_none" if age is None else "receiver_stale")
                if not self.stale:
                    self.stale = True
                    what = "no receiver reading yet" if age is None else \
                        f"receiver reading {age:.2f} s old (limit {link.max_age * 1e3:.0f} ms)"
                    warn(f"{link.port}: {what}: not used, neutral throttle until a fresh one")
            return
        self.stale = False
        record["user/stale"] = False
        s, t = link.rc
        record["user/steering_pwm"], record["user/throttle_pwm"] = s, t
        record["user/steering"] = link.commands.steering(s)
        record["user/throttle"] = link.commands.throttle(t)


class ArduinoSerial:
    """The Arduino line protocol over pyserial (see the module docstring and docs/deploy.md)."""

    name = "arduino"

    def __init__(self, port: str, commands: CommandMap, baudrate: int = 115200, max_age: float = 0.1,
                 serial_kwargs: dict | None = None):
        if not max_age > 0:
            raise ConfigError(f"deploy.arduino.max_age_ms must be positive, got {max_age * 1e3:g}")
        try:
            self.ser = serial.Serial(port, baudrate=baudrate, timeout=0, write_timeout=0.1, **(serial_kwargs or {}))
        except (serial.SerialException, OSError) as e:
            raise HmtError(f"cannot open the Arduino's serial port ({e})", path=port) from None
        self.port = port
        self.commands = commands
        self.max_age = float(max_age)
        self.buf = b""
        self.rc: tuple[int, int] | None = None
        self.rc_time = 0.0  # time.monotonic() of the reading: its age is now - rc_time (an upper bound)
        self.polled = time.monotonic()
        self.log: list[str] = []
        self.bad_lines = 0
        self.mode_sent: str | None = None
        self.sent = 0
        self.lost: str | None = None  # why the port failed, once it did
        self.neutral_sent = False  # whether the shutdown's neutral command went out

    def _lost(self, e: Exception) -> DriveFault:
        self.lost = str(e)
        return DriveFault(f"serial port lost ({e}); the loop stopped and tried to send neutral; the board's "
                          "fail-safe sets neutral throttle 300 ms after the last CMD", path=self.port)

    # --- protocol ------------------------------------------------------------------------------
    def poll(self) -> int:
        """Read what has arrived, parse complete lines; returns the number of ``RC`` lines parsed.

        The host cannot see when a byte arrived, only that it came after the previous poll read everything
        there was: the readings parsed now are stamped with the previous poll's time, so their age is an
        upper bound. After a host stall (a poll seconds after the last one) the buffered readings are
        seconds old by that bound, and not used; the next poll's are fresh again."""
        now = time.monotonic()
        since, self.polled = self.polled, now
        try:
            while True:
                chunk = self.ser.read(4096)
                self.buf += chunk
                if len(chunk) < 4096:
                    break
        except OSError as e:  # serial.SerialException is an OSError: the cable is out, the board gone
            raise self._lost(e) from None
        parsed = 0
        while b"\n" in self.buf:
            line, self.buf = self.buf.split(b"\n", 1)
            parsed += self._parse(line.decode("ascii", "replace").strip(), since)
        if len(self.buf) > 4096:  # garbage without newlines
            self.buf, self.bad_lines = b"", self.bad_lines + 1
        return parsed

    def _parse(self, line: str, stamp: float) -> int:
        if not line:
            return 0
        if line.startswith("#"):
            self.log.append(line[1:].strip())
            del self.log[:-100]
            return 0
        parts = line.split()
        if parts[0] == "RC" and len(parts) == 3:
            try:
                s, t = int(parts[1]), int(parts[2])
            except ValueError:
                self.bad_lines += 1
                return 0
            if 500 <= s <= 2500 and 500 <= t <= 2500:
                self.rc, self.rc_time = (s, t), stamp
                return 1
        self.bad_lines += 1
        return 0

    def receiver_age(self, now: float | None = None) -> float | None:
        """Seconds since the latest receiver reading (an upper bound, see `poll`), None if there is none."""
        if self.rc is None:
            return None
        return (time.monotonic() if now is None else now) - self.rc_time

    def receiver_pwm(self) -> tuple[int, int] | None:
        """The latest receiver pulse widths, None if there is none within `max_age` seconds."""
        age = self.receiver_age()
        return None if age is None or age > self.max_age else self.rc

    def _write(self, line: str) -> None:
        try:
            self.ser.write((line + "\n").encode("ascii"))
        except OSError as e:  # a write error or a write timeout (serial.SerialTimeoutException)
            raise self._lost(e) from None
        self.sent += 1

    def set_mode(self, mode: str) -> None:
        self._write(f"MODE {mode}")
        self.mode_sent = mode

    def send(self, steering_pwm: int, throttle_pwm: int) -> None:
        self._write(f"CMD {int(steering_pwm)} {int(throttle_pwm)}")

    # --- parts ---------------------------------------------------------------------------------
    def receiver(self) -> _Receiver:
        return _Receiver(self)

    def run(self, record: dict) -> None:
        mode = record.get("mode", "manual")
        if mode != self.mode_sent:
            self.set_mode(mode)
        if mode == "autonomous":
            s = record.get("act/steering_pwm")
            t = record.get("act/throttle_pwm")
            if s is None:
                s = self.commands.steering_pwm(record.get("act/steering", 0.0))
            if t is None:
                t = self.commands.throttle_pwm(record.get("act/throttle", 0.0))
            self.send(s, t)

    def shutdown(self) -> None:
        """Neutral (in autonomous mode: the board outputs the host's pulses), then back to manual; every
        exit path comes here, a dead port too (then the writes fail quietly: the board's fail-safe acts)."""
        if self.ser is None:
            return
        with contextlib.suppress(Exception):  # the port may be gone already
            if self.mode_sent == "autonomous":
                self.send(self.commands.steering_pwm(0.0), self.commands.throttle_pwm(0.0))
                self.neutral_sent = True
            self.set_mode("manual")
            self.ser.flush()
        with contextlib.suppress(Exception):
            self.ser.close()
        self.ser = None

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
"""
from __future__ import annotations

import contextlib
import time

import cv2
import numpy as np

from hmt_core.errors import HmtError
from hmt_core.data.preprocess import stereo_to_input
from .parts import CommandMap


class ZedCamera:
    name = "zed_camera"

    def __init__(self, device: int | str = 0, width: int = 1344, height: int = 376, frame_rate: float = 15.0,
                 network_input: bool = True):
        self.device = device
        self.cap = cv2.VideoCapture(device)
        if not self.cap.isOpened():
            raise HmtError(f"cannot open camera {device!r} with OpenCV")
        if isinstance(device, int):
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
            self.cap.set(cv2.CAP_PROP_FPS, frame_rate)
        self.nominal_rate = float(frame_rate)
        self.network_input = network_input
        self.t_last: float | None = None
        self.frames = 0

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
        if not ok:
            record["stop"] = True
            record["cam/left"] = record["cam/right"] = record["cam/frame"] = None
            return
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
    """The receiver side of the Arduino link as a part (user input)."""

    name = "arduino_rc"

    def __init__(self, link: ArduinoSerial):
        self.link = link

    def run(self, record: dict) -> None:
        self.link.poll()
        rc = self.link.receiver_pwm()
        if rc is None:  # no (recent) receiver reading: no user command
            for k in ("user/steering_pwm", "user/throttle_pwm", "user/steering", "user/throttle"):
                record.pop(k, None)
            return
        s, t = rc
        record["user/steering_pwm"], record["user/throttle_pwm"] = s, t
        record["user/steering"] = self.link.commands.steering(s)
        record["user/throttle"] = self.link.commands.throttle(t)


class ArduinoSerial:
    """The Arduino line protocol over pyserial (see the module docstring and docs/deploy.md)."""

    name = "arduino"

    def __init__(self, port: str, commands: CommandMap, baudrate: int = 115200, stale_after: float = 0.5,
                 serial_kwargs: dict | None = None):
        import serial

        try:
            self.ser = serial.Serial(port, baudrate=baudrate, timeout=0, write_timeout=0.1, **(serial_kwargs or {}))
        except (serial.SerialException, OSError) as e:
            raise HmtError(f"cannot open the Arduino's serial port ({e})", path=port) from None
        self.commands = commands
        self.stale_after = stale_after
        self.buf = b""
        self.rc: tuple[int, int] | None = None
        self.rc_time = 0.0
        self.log: list[str] = []
        self.bad_lines = 0
        self.mode_sent: str | None = None
        self.sent = 0

    # --- protocol ------------------------------------------------------------------------------
    def poll(self) -> int:
        """Read what has arrived, parse complete lines; returns the number of ``RC`` lines parsed."""
        n = self.ser.in_waiting
        if n:
            self.buf += self.ser.read(n)
        parsed = 0
        while b"\n" in self.buf:
            line, self.buf = self.buf.split(b"\n", 1)
            parsed += self._parse(line.decode("ascii", "replace").strip())
        if len(self.buf) > 4096:  # garbage without newlines
            self.buf, self.bad_lines = b"", self.bad_lines + 1
        return parsed

    def _parse(self, line: str) -> int:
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
                self.rc, self.rc_time = (s, t), time.monotonic()
                return 1
        self.bad_lines += 1
        return 0

    def receiver_pwm(self) -> tuple[int, int] | None:
        """The latest receiver pulse widths, None if none arrived within `stale_after` seconds."""
        if self.rc is None or time.monotonic() - self.rc_time > self.stale_after:
            return None
        return self.rc

    def _write(self, line: str) -> None:
        self.ser.write((line + "\n").encode("ascii"))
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
        with contextlib.suppress(Exception):  # the port may be gone already
            if self.mode_sent == "autonomous":
                self.send(self.commands.steering_pwm(0.0), self.commands.throttle_pwm(0.0))
            self.set_mode("manual")
            self.ser.flush()
        self.ser.close()

"""The car's hardware as drive-loop parts: the ZED over OpenCV, the board (an Arduino Mega) over serial.

`ZedCamera` opens the ZED as a UVC camera with OpenCV: one side-by-side frame of 1344x376 (left eye
on the left half), split into left and right 672x376 RGB frames. Any OpenCV source works (a device
index, a device path, or a recorded side-by-side video file, which is how it is tested).

`BoardLink` (also exported under its old name `ArduinoSerial`) speaks the framed protocol of
docs/protocol.md (`hmt_core.drive.protocol`: COBS, CRC-16, sequence numbers) with the firmware in
firmware/, 115200 baud:

- at open, a handshake: ``HELLO`` until the board's ``HELLO_ACK`` (protocol version, firmware version,
  board id); a protocol version other than this host's, or another board id than the configured one,
  is one error line before anything is sent that could move the car;
- the board streams ``STATUS`` every 20 ms (its heartbeat: mode, fault flags, the receiver's pulse
  widths, what it outputs, its packet counters); the host sends a ``COMMAND`` every loop (its
  heartbeat; the mode is in every command, and the board ignores one for another mode than its own);
- the mode is the board's: the host asks with ``MODE_REQUEST`` and takes the mode the board
  acknowledges (``MODE_ACK``); the car starts in manual (the board after every reset too), and the
  mode changes only on an explicit request (`SwitchRequest`: the transmitter's aux channel;
  `KeyRequest`: the keyboard; `FixedRequest`: a fixed mode, for tests and recording sessions);
- the transmitter's intent channel (``rc_intent_us`` in STATUS) queues ``left`` / ``right`` intents for
  the next fork (`IntentSwitch`, a loop part);
- a board that resets mid-run (its ``BOOT`` packet) is handshaken again and stays in manual (it is in
  manual after a reset): the loop never drives a board it has not handshaken, and goes on only where
  the driver has the transmitter (one warning line, counted as ``board_reset``).

The receiver part (`BoardLink.receiver()`) runs early in the loop: it reads the board's packets, makes
the mode requests, sets ``record["mode"]`` to the board's mode and writes ``user/steering_pwm``,
``user/throttle_pwm`` (and their normalized values); the `BoardLink` itself is the loop's actuator.

Faults (docs/deploy.md#faults): a failed camera read is skipped (``cam/ok`` False: the pilot is not
called, neutral throttle for that tick) and counted; `max_failed_reads` in a row end the run with a
`DriveFault`, and the end of a video file ends it cleanly (``stop_reason``). Every receiver reading
carries its time, and one older than `max_age` is not used (manual and recording mode: no user
command, so neutral throttle is recorded and forwarded; counted as ``receiver_stale``). In autonomous
mode a command computed from a frame older than `max_frame_age` goes out with neutral throttle
(``frame_old``), and a watchdog thread sends neutral throttle when the loop has sent no command for
`stall_ms` (a camera or a pilot that hangs: ``host_stall``). A serial port that fails a read or a
write, or a board silent for `silent_s`, is a `DriveFault` naming the port; the loop's shutdown then
tries to send neutral and manual, and the board's own fail-safe covers the rest (250 ms).
"""
from __future__ import annotations

import contextlib
import os
import random
import select
import sys
import threading
import time

import cv2
import numpy as np
import serial

from hmt_core.errors import ConfigError, HmtError
from hmt_core.data.preprocess import stereo_to_input
from . import protocol as P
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


# --- where mode requests come from ------------------------------------------------------------------------


class FixedRequest:
    """Requests one mode, always (a recording session's ``start_mode: recording``; tests)."""

    def __init__(self, mode: str):
        self.mode = mode

    def desired(self, link: BoardLink) -> str | None:
        return self.mode


class SwitchRequest:
    """The transmitter's aux channel (a two-position switch) requests `engaged` above `engage_above_us` and
    manual below `release_below_us` (between: no change). Autonomous engages only on a move of the switch
    into the engaged position (it must have been seen released first), so a switch left engaged never
    starts the pilot by itself; recording engages on the position."""

    def __init__(self, engaged: str, engage_above_us: int = 1700, release_below_us: int = 1300):
        if not release_below_us < engage_above_us:
            raise ConfigError(f"deploy.mode_request: release_below_us ({release_below_us}) must be below "
                              f"engage_above_us ({engage_above_us})")
        self.engaged, self.hi, self.lo = engaged, int(engage_above_us), int(release_below_us)
        self.armed = engaged != "autonomous"

    def desired(self, link: BoardLink) -> str | None:
        st = link.status
        aux = 0 if st is None else st.rc_aux_us
        if not aux:
            return None  # no aux channel: no request
        if aux <= self.lo:
            self.armed = True
            return "manual"
        if aux >= self.hi and self.armed:
            return self.engaged
        return None


class KeyRequest:
    """The keyboard (stdin): a line ``e`` requests `engaged`, ``m`` (or any other line) manual; with
    `on_intent` (a decision engine's ``push``), ``i <route>`` (``i left``, ``i swerve``) queues an intent
    for the next fork and leaves the mode as it is (a bad one is printed, not driven)."""

    def __init__(self, engaged: str, stream=None, on_intent=None):
        self.engaged = engaged
        self.stream = stream or sys.stdin
        self.want: str | None = None
        self.on_intent = on_intent

    def desired(self, link: BoardLink) -> str | None:
        with contextlib.suppress(OSError, ValueError):
            while select.select([self.stream], [], [], 0)[0]:
                line = self.stream.readline()
                if not line:
                    break
                words = line.strip().split()
                if self.on_intent is not None and len(words) == 2 and words[0].lower() == "i":
                    try:
                        self.on_intent(words[1])
                        print(f"intent queued: {words[1]}")
                    except HmtError as e:
                        print(f"warning: {e.message}")
                    continue
                self.want = self.engaged if line.strip().lower() == "e" else "manual"
        return self.want


class IntentSwitch:
    """The transmitter's intent channel (the board's D3: a three-position switch or a momentary lever) as a
    loop part: the channel moving into the low position (at or below `left_below_us`) queues ``left``, into
    the high one (at or above `right_above_us`) ``right``, through `on_intent` (a decision engine's
    ``push``); the middle queues nothing. One intent per move: a switch held off the middle queues one, and
    it must come back to the middle before the next. A switch already off the middle when the host starts
    queues nothing until it has been seen in the middle (as `SwitchRequest`'s autonomous). No intent
    channel (``rc_intent_us`` 0: no pulse ever came, or no STATUS yet) does nothing. An intent the engine
    refuses is one warning line, not a fault."""

    name = "intent_switch"

    def __init__(self, on_intent, left_below_us: int = 1300, right_above_us: int = 1700,
                 link: BoardLink | None = None):
        if not left_below_us < right_above_us:
            raise ConfigError(f"deploy.intent_channel: left_below_us ({left_below_us}) must be below "
                              f"right_above_us ({right_above_us})")
        self.on_intent, self.lo, self.hi, self.link = on_intent, int(left_below_us), int(right_above_us), link
        self.armed = False  # seen in the middle since the last intent (or the start)
        self.queued: list[str] = []  # the intents it queued, in order

    def read(self, link) -> str | None:
        """Take the board's latest reading of the channel; returns the intent it queued, if any."""
        st = link.status
        us = 0 if st is None else st.rc_intent_us
        if not us:
            return None  # no intent channel: nothing (and a channel that comes back keeps its state)
        if self.lo < us < self.hi:
            self.armed = True
            return None
        if not self.armed:
            return None  # still held since the last intent (or since the start)
        self.armed = False
        intent = "left" if us <= self.lo else "right"
        try:
            self.on_intent(intent)
        except HmtError as e:
            warn(f"the transmitter's intent channel: {e.message}")
            return None
        self.queued.append(intent)
        print(f"intent queued: {intent} (the transmitter's intent channel)", flush=True)
        return intent

    def run(self, record: dict) -> None:
        self.read(self.link)


# --- the receiver part ------------------------------------------------------------------------------------


class _Receiver:
    """The board's side of the loop's input (the receiver's pulses, the mode).

    Reads the board's packets, handles a reset of the board, makes the mode requests and sets
    ``record["mode"]`` to the mode the board acknowledged. Writes ``user/rc_age`` (seconds, an upper
    bound; None before the first reading). A reading older than the link's `max_age` is not used: no
    ``user/*`` command this tick (the mode switch records and forwards neutral throttle and centred
    steering), ``user/stale`` True, and in manual and recording mode the tick is counted
    (``receiver_stale``, or ``receiver_none`` before any reading) and the episode's start is one warning."""

    name = "board_rc"

    def __init__(self, link: BoardLink):
        self.link = link
        self.stale = False

    def run(self, record: dict) -> None:
        link = self.link
        link.poll()
        if link.reset_seen:
            link.reset_seen = False
            count_fault(record, "board_reset")
            warn(f"{link.port}: the board reset mid-run (it is in manual now): handshaking again; the mode "
                 "changes only on a new request")
            link.handshake()
            link.hold_autonomous = True  # autonomous again only on a new request (the source back to manual first)
        if link.stalls > link.stalls_counted:
            count_fault(record, "host_stall", link.stalls - link.stalls_counted)
            link.stalls_counted = link.stalls
        link.update_mode()
        record["mode"] = link.board_mode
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


# --- the link ---------------------------------------------------------------------------------------------


WRITE_TIMEOUT_S = 0.1  # a port that takes no byte for this long is lost


class BoardLink:
    """The board protocol over pyserial (see the module docstring and docs/protocol.md)."""

    name = "board"

    def __init__(self, port: str, commands: CommandMap, baudrate: int = 115200, max_age: float = 0.1, *,
                 request=None, board_id: int | None = None, handshake_timeout: float = 3.0,
                 stall_ms: float = 100.0, max_frame_age: float = 0.15, silent_s: float = 1.0,
                 ack_timeout: float = 0.3, serial_kwargs: dict | None = None):
        if not max_age > 0:
            raise ConfigError(f"deploy.arduino.max_age_ms must be positive, got {max_age * 1e3:g}")
        try:
            self.ser = serial.Serial(port, baudrate=baudrate, timeout=0, write_timeout=0, **(serial_kwargs or {}))
        except (serial.SerialException, OSError) as e:
            raise HmtError(f"cannot open the Arduino's serial port ({e})", path=port) from None
        self.port = port
        self.write_timeout_s = WRITE_TIMEOUT_S  # `_write`: no byte taken for this long is a lost port
        self.commands = commands
        self.max_age = float(max_age)
        self.request = request
        self.board_id = board_id
        self.handshake_timeout = float(handshake_timeout)
        self.stall_s = float(stall_ms) / 1e3
        self.max_frame_age = float(max_frame_age)
        self.silent_s = float(silent_s)
        self.ack_timeout = float(ack_timeout)
        self.lock = threading.RLock()  # writes (the loop and the watchdog thread) and the sequence number
        self.decoder = P.Decoder()
        self.seq = random.randrange(1 << 16)
        self.board_seq: int | None = None
        self.info: P.Packet | None = None  # the board's HELLO_ACK
        self.status: P.Packet | None = None  # its latest STATUS
        self.board_mode = "manual"
        self.acks: list[P.Packet] = []
        self.rc: tuple[int, int] | None = None
        self.rc_time = 0.0  # time.monotonic() of the reading: its age is now - rc_time (an upper bound)
        self.polled = self.heard = time.monotonic()
        self.sent = 0
        self.lost: str | None = None  # why the port failed, once it did
        self.neutral_sent = False  # whether the shutdown's neutral command went out
        self.reset_seen = False
        self.resets = 0
        self.hold_autonomous = False  # after a reset of the board: no autonomous until a fresh request
        self.dropped_stale = 0  # board packets dropped as replayed / out of order
        self.refused: tuple[str, int] | None = None  # the last refusal warned about
        self.last_request = 0.0
        self.last_cmd = (commands.steering_pwm(0.0), commands.throttle_pwm(0.0))
        self.last_cmd_time = time.monotonic()
        self.stalls = self.stalls_counted = 0
        self.frame_old = False
        self._stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        try:
            self.handshake()
        except BaseException:
            self.close()
            raise
        if self.stall_s > 0:  # 0: no watchdog (a test that plays a host going silent)
            self._watchdog = threading.Thread(target=self._watch, name="board-watchdog", daemon=True)
            self._watchdog.start()

    # --- wire ----------------------------------------------------------------------------------
    def _lost(self, e: Exception) -> DriveFault:
        self.lost = str(e)
        return DriveFault(f"serial port lost ({e}); the loop stopped and tried to send neutral; the board's "
                          "fail-safe sets neutral throttle 250 ms after the last command", path=self.port)

    def _send(self, ptype: int, **values) -> int:
        with self.lock:
            if self.ser is None:
                raise DriveFault("serial port closed", path=self.port)
            seq = self.seq
            self.seq = (self.seq + 1) & 0xFFFF
            try:
                self._write(P.encode(ptype, seq, **values))
            except OSError as e:  # a write error or a write timeout (serial.SerialTimeoutException)
                raise self._lost(e) from None
            self.sent += 1
            return seq

    def _write(self, data: bytes) -> None:
        """All of `data` to the port, or a write timeout once the port has taken nothing for `write_timeout_s` of
        waiting. Not pyserial's own write timeout: that one is wall time from the call's start, checked even after
        the last byte went out, so a host paused for a moment in the middle of a write (a stall, a page fault,
        SIGSTOP) reported a complete write as a timeout and stopped the car."""
        view = memoryview(data)
        fd = self.ser.fileno()
        while view:
            try:
                view = view[os.write(fd, view):]
            except BlockingIOError:
                pass
            except InterruptedError:
                continue
            if view and not select.select([], [fd], [], self.write_timeout_s)[1]:
                raise serial.SerialTimeoutException("Write timeout")

    def _read(self) -> list[P.Packet]:
        data = b""
        try:
            while True:
                chunk = self.ser.read(4096)
                data += chunk
                if len(chunk) < 4096:
                    break
        except OSError as e:  # serial.SerialException is an OSError: the cable is out, the board gone
            raise self._lost(e) from None
        return self.decoder.feed(data)

    # --- the handshake -------------------------------------------------------------------------
    def handshake(self) -> P.Packet:
        """HELLO until the board answers; checks its protocol version and id; waits for its first STATUS.
        The board is in manual after it (a HELLO starts a session in manual)."""
        with contextlib.suppress(OSError):
            self.ser.reset_input_buffer()  # what the board said before we listened (its boot) is old
        self.decoder = P.Decoder()
        self.board_seq, self.info, self.status, self.rc = None, None, None, None
        self.board_mode = "manual"
        end = time.monotonic() + self.handshake_timeout
        next_hello = 0.0
        hellos = 0
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= next_hello:  # the Mega resets when the port opens: its bootloader takes ~1 s
                hellos += 1
                self._send(P.HELLO, version=P.PROTOCOL_VERSION,
                                       neutral_us=int(round(self.commands.throttle_neutral_us)),
                                       center_us=self.commands.steering_pwm(0.0))
                next_hello = now + 0.1
            for pk in self._read():
                if pk.type == P.HELLO_ACK:
                    self.info = pk
                elif pk.type == P.STATUS and self.info is not None and pk.mode == P.MODE_CODE["manual"]:
                    self._take(pk, time.monotonic())
            if self.info is not None:
                self._check_info(self.info)
                if self.status is not None:
                    self.heard = self.polled = time.monotonic()
                    self.board_seq = self.status.seq
                    self.last_cmd_time = time.monotonic()
                    return self.info
            time.sleep(0.005)
        what = "no STATUS after its HELLO_ACK" if self.info is not None else "no answer to HELLO"
        raise HmtError(f"no handshake with the board in {self.handshake_timeout:g} s ({what}, {hellos} sent): is the "
                       "hmt firmware flashed (docs/deploy.md#flashing) and the port right?", path=self.port)

    def _check_info(self, info: P.Packet) -> None:
        fw = f"{info.fw_major}.{info.fw_minor}.{info.fw_patch}"
        if info.version != P.PROTOCOL_VERSION:
            raise HmtError(f"protocol version mismatch: the board's firmware {fw} speaks version {info.version}, "
                           f"this host version {P.PROTOCOL_VERSION}; nothing was sent that moves the car: flash "
                           "the firmware of this checkout (docs/deploy.md#flashing)", path=self.port)
        if self.board_id is not None and info.board_id != int(self.board_id):
            raise HmtError(f"board id mismatch: the board is {info.board_id}, deploy.arduino.board_id is "
                           f"{self.board_id}; nothing was sent that moves the car", path=self.port)

    @property
    def firmware(self) -> str:
        i = self.info
        return f"{i.fw_major}.{i.fw_minor}.{i.fw_patch}" if i is not None else "?"

    # --- reading -------------------------------------------------------------------------------
    def _take(self, pk: P.Packet, stamp: float) -> None:
        self.status = pk
        self.board_mode = P.mode_name(pk.mode)
        if pk.flags & P.FLAG_RC_LOST or not (pk.rc_steering_us and pk.rc_throttle_us):
            return
        if 500 <= pk.rc_steering_us <= 2500 and 500 <= pk.rc_throttle_us <= 2500:
            self.rc, self.rc_time = (pk.rc_steering_us, pk.rc_throttle_us), stamp

    def poll(self) -> int:
        """Read what has arrived and take the board's packets; returns the number of STATUS packets taken.

        The host cannot see when a byte arrived, only that it came after the previous poll read everything
        there was: the readings taken now are stamped with the previous poll's time, so their age is an
        upper bound. After a host stall (a poll seconds after the last one) the buffered readings are
        seconds old by that bound, and not used; the next poll's are fresh again."""
        now = time.monotonic()
        since, self.polled = self.polled, now
        taken = 0
        for pk in self._read():
            if pk.type == P.HELLO_ACK and P.newer(pk.seq, self.board_seq):
                # a late answer to one of the handshake's HELLOs (the board was slow to boot): that HELLO
                # put the board in manual again, nothing else
                self.board_seq, self.heard = pk.seq, now
                self.board_mode = P.mode_name(pk.mode)
                continue
            if pk.type in (P.BOOT, P.HELLO_ACK):  # a reset: BOOT, or a HELLO_ACK whose seq started again
                self.reset_seen = True
                self.resets += 1
                self.board_mode = "manual"
                self.board_seq = pk.seq
                continue
            if not P.newer(pk.seq, self.board_seq):
                self.dropped_stale += 1
                continue
            self.board_seq = pk.seq
            self.heard = now
            if pk.type == P.STATUS:
                self._take(pk, since)
                taken += 1
            elif pk.type == P.MODE_ACK:
                self.acks.append(pk)
                del self.acks[:-16]
        if now - self.heard > self.silent_s and not self.reset_seen:
            raise DriveFault(f"the board stopped reporting ({now - self.heard:.1f} s without a packet); stopped, "
                             "the board's fail-safe sets neutral throttle 250 ms after the last command",
                             path=self.port)
        return taken

    def receiver_age(self, now: float | None = None) -> float | None:
        """Seconds since the latest receiver reading (an upper bound, see `poll`), None if there is none."""
        if self.rc is None:
            return None
        return (time.monotonic() if now is None else now) - self.rc_time

    def receiver_pwm(self) -> tuple[int, int] | None:
        """The latest receiver pulse widths, None if there is none within `max_age` seconds."""
        age = self.receiver_age()
        return None if age is None or age > self.max_age else self.rc

    # --- modes ---------------------------------------------------------------------------------
    def request_mode(self, mode: str) -> bool:
        """Ask the board for `mode` and wait for its MODE_ACK (at most `ack_timeout`); True if it took it.
        Until the board acknowledges, the host keeps the board's mode."""
        self.last_request = time.monotonic()
        seq = self._send(P.MODE_REQUEST, mode=P.MODE_CODE[mode])
        end = time.monotonic() + self.ack_timeout
        while time.monotonic() < end:
            self.poll()
            for ack in self.acks:
                if ack.request_seq == seq:
                    self.acks.remove(ack)
                    self.board_mode = P.mode_name(ack.mode)
                    if ack.accepted:
                        self.refused = None
                        print(f"mode: {self.board_mode} (board acknowledged)", flush=True)
                        return True
                    if self.refused != (mode, ack.reason):
                        self.refused = (mode, ack.reason)
                        warn(f"{self.port}: the board refused {mode} ({P.REASONS.get(ack.reason, ack.reason)}); "
                             f"staying in {self.board_mode}")
                    return False
            if self.reset_seen:
                return False
            time.sleep(0.002)
        if self.refused != (mode, -1):
            self.refused = (mode, -1)
            warn(f"{self.port}: the board did not acknowledge {mode} within {self.ack_timeout * 1e3:.0f} ms; "
                 f"staying in {self.board_mode}")
        return False

    def update_mode(self) -> None:
        """Ask for the mode the request source wants, if the board is not in it (retries every 0.5 s)."""
        want = self.request.desired(self) if self.request is not None else None
        if want is not None and want != "autonomous":
            self.hold_autonomous = False
        if want is None or want == self.board_mode or (want == "autonomous" and self.hold_autonomous):
            return
        if self.refused is not None and time.monotonic() - self.last_request < 0.5:
            return
        self.request_mode(want)

    # --- writing -------------------------------------------------------------------------------
    def send(self, steering_pwm: int, throttle_pwm: int, mode: str | None = None, flags: int = 0) -> None:
        mode = self.board_mode if mode is None else mode
        with self.lock:
            self._send(P.COMMAND, mode=P.MODE_CODE[mode], flags=flags, steering_us=int(steering_pwm),
                       throttle_us=int(throttle_pwm))
            self.last_cmd = (int(steering_pwm), int(throttle_pwm))
            self.last_cmd_time = time.monotonic()

    def _watch(self) -> None:
        """The host's stall watchdog: in autonomous mode, when the loop sent no command for `stall_s`
        (a camera read or a pilot that hangs), send neutral throttle with the steering held, every 10 ms,
        until the loop sends again."""
        stalled = False
        while not self._stop.wait(0.01):
            with self.lock:
                if self.ser is None or self.lost is not None:
                    return
                quiet = time.monotonic() - self.last_cmd_time
                if self.board_mode != "autonomous" or quiet < self.stall_s:
                    stalled = False
                    continue
                try:
                    self._send(P.COMMAND, mode=P.MODE_CODE["autonomous"], flags=P.CMD_HOST_FAILSAFE,
                               steering_us=self.last_cmd[0], throttle_us=self.commands.throttle_pwm(0.0))
                except DriveFault:
                    return
                if not stalled:
                    stalled = True
                    self.stalls += 1
                    warn(f"{self.port}: the loop sent no command for {quiet * 1e3:.0f} ms (a stalled camera or "
                         "pilot): neutral throttle sent, steering held")

    # --- parts ---------------------------------------------------------------------------------
    def receiver(self) -> _Receiver:
        return _Receiver(self)

    def run(self, record: dict) -> None:
        mode = record.get("mode", self.board_mode)
        if mode == "autonomous":
            s = record.get("act/steering_pwm")
            t = record.get("act/throttle_pwm")
            if s is None:
                s = self.commands.steering_pwm(record.get("act/steering", 0.0))
            if t is None:
                t = self.commands.throttle_pwm(record.get("act/throttle", 0.0))
            stamp = record.get("time")
            age = None if stamp is None else time.time() - float(stamp)
            if age is not None and age > self.max_frame_age:  # a command from an old frame: neutral throttle
                t = self.commands.throttle_pwm(0.0)
                count_fault(record, "frame_old")
                if not self.frame_old:
                    warn(f"{self.port}: the frame is {age * 1e3:.0f} ms old (limit {self.max_frame_age * 1e3:.0f} "
                         "ms): neutral throttle until a fresh one")
                self.frame_old = True
            else:
                self.frame_old = False
        else:  # manual, recording: the board passes the receiver through; neutral here is only the heartbeat
            s, t = self.commands.steering_pwm(0.0), self.commands.throttle_pwm(0.0)
        self.send(s, t, mode=mode)

    def shutdown(self) -> None:
        """Neutral (steering centred), then manual; every exit path comes here, a dead port too (then the
        writes fail quietly: the board's fail-safe acts)."""
        self._stop.set()
        if self.ser is None:
            return
        with contextlib.suppress(Exception):  # the port may be gone already
            if self.lost is None:
                self.send(self.commands.steering_pwm(0.0), self.commands.throttle_pwm(0.0))
                self.neutral_sent = True
                if self.board_mode != "manual":
                    self.request_mode("manual")
                else:
                    self._send(P.MODE_REQUEST, mode=P.MODE_CODE["manual"])
                self.ser.flush()
        self.close()

    def close(self) -> None:
        self._stop.set()
        with self.lock:
            if self.ser is not None:
                with contextlib.suppress(Exception):
                    self.ser.close()
            self.ser = None
        if self._watchdog is not None and self._watchdog is not threading.current_thread():
            self._watchdog.join(1.0)


ArduinoSerial = BoardLink  # the old name

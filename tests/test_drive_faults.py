"""The drive loop's faults with the real parts (docs/deploy.md#faults): the ZED read by OpenCV from a
recorded side-by-side video (a corrupt frame, a truncated file, the end of the file), the Arduino over
a real pty with pyserial (the test plays the board on the master end; closing it is the pulled USB
cable), the simulator platform for the pilot path, and a real host stall (SIGSTOP) for the receiver's
age. Every fault ends in neutral on the wire and one line, never a traceback."""
import os
import select
import signal
import subprocess
import sys
import threading
import time
import tty

import cv2
import numpy as np
import pytest

from hmt_core.data.calibration import PwmCalibration
from hmt_core.data.laplog import LapReader
from hmt_core.drive import ArduinoSerial, CommandMap, ModeSwitch, SimActuator, SimCamera, ZedCamera, build_vehicle
from hmt_core.drive.parts import DriveFault
from hmt_core.interfaces import Decision, Pilot
from hmt_core.sim.setup import SimSetup

CAL = PwmCalibration(1100.0, 1520.0, 1940.0)
CM = CommandMap(CAL, 1500.0, 2000.0)
NEUTRAL = "CMD 1520 1500"


# --- helpers: a video file as the ZED, a pty as the Arduino -----------------------------------------------


def write_video(path, n, corrupt=(), truncate_after=None):
    """A side-by-side 1344x376 MJPG AVI of `n` frames; frames in `corrupt` get their JPEG data overwritten
    (OpenCV fails that one read and goes on), `truncate_after` cuts the file after that many frames."""
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15, (1344, 376))
    assert w.isOpened()
    for i in range(n):
        w.write(np.full((376, 1344, 3), (i * 10) % 250, np.uint8))
    w.release()
    data = bytearray(path.read_bytes())
    soi = [i for i in range(len(data) - 1) if data[i] == 0xFF and data[i + 1] == 0xD8]
    assert len(soi) == n
    for k in corrupt:
        data[soi[k]:soi[k] + 400] = bytes(400)
    if truncate_after is not None:
        data = data[:soi[truncate_after] + 100]
    path.write_bytes(bytes(data))
    return path


class Board:
    """Plays the Arduino on the pty's master end in a thread: streams ``RC`` lines every 20 ms while
    `streaming`, collects the host's lines, and `pull()` closes the master (the USB cable pulled)."""

    def __init__(self, rc=b"RC 1733 1650\n", streaming=True):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo before pyserial configures the port
        self.port = os.ttyname(self.slave)
        self.rc, self.streaming = rc, threading.Event()
        if streaming:
            self.streaming.set()
        self.buf, self.stop, self.pulled = b"", threading.Event(), threading.Event()
        self.pull_after_cmds: int | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.is_set() and not self.pulled.is_set():
            if self.streaming.is_set():
                os.write(self.master, self.rc)
            r, _, _ = select.select([self.master], [], [], 0.02)
            if r:
                try:
                    self.buf += os.read(self.master, 4096)
                except OSError:
                    pass
            if self.pull_after_cmds is not None and self.buf.count(b"CMD") >= self.pull_after_cmds:
                self.pull()
        if not self.pulled.is_set():  # drain what the host wrote last
            end = time.monotonic() + 0.3
            while time.monotonic() < end:
                r, _, _ = select.select([self.master], [], [], 0.02)
                if r:
                    self.buf += os.read(self.master, 4096)

    def pull(self):
        if not self.pulled.is_set():
            self.pulled.set()
            os.close(self.master)

    def lines(self):
        return self.buf.decode().splitlines()

    def close(self):
        if self.stop.is_set():
            return
        self.stop.set()
        self.thread.join(5)
        if not self.pulled.is_set():
            os.close(self.master)
        os.close(self.slave)


@pytest.fixture
def board():
    b = Board(streaming=False)
    yield b
    b.close()


class FramePilot(Pilot):
    """Steers 30 at throttle 0.6; fails (like a network would) if it is ever called without a frame."""

    def __init__(self):
        self.calls = 0

    def reset(self):
        pass

    def step(self, frame, **telemetry):
        assert frame is not None and frame.shape == (6, 94, 168)
        self.calls += 1
        return Decision(1, "straightaway", np.ones(1), 30.0, 0.6)


DRIVE = f"CMD {CM.steering_pwm(30.0)} 1800"  # the pilot's command on the wire
HELD = f"CMD {CM.steering_pwm(30.0)} 1500"  # a skipped tick: steering held, neutral throttle


def car_loop(video, link, mode="autonomous", **cam):
    cam = ZedCamera(str(video), **cam)
    pilot = FramePilot() if mode == "autonomous" else None
    return build_vehicle(cam, link, mode=mode, pilot=pilot, user=link.receiver(), commands=CM), cam, pilot


def drive(*args, cwd, timeout=120):
    cmd = [sys.executable, "-m", "hmt_core.drive", "platform=car", *args]
    return subprocess.run(cmd, check=False, capture_output=True, text=True, cwd=cwd, timeout=timeout)


def one_error_line(r, *needles):
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stdout[-2000:], r.stderr)
    assert len(err) == 1 and err[0].startswith("error: ") and "Traceback" not in r.stdout + r.stderr, r.stderr
    for n in needles:
        assert n in err[0], err[0]
    return err[0]


# --- the camera --------------------------------------------------------------------------------------------


def test_a_failed_read_is_skipped_with_neutral_and_the_end_of_the_video_stops_cleanly(tmp_path, board, capsys):
    video = write_video(tmp_path / "zed.avi", 10, corrupt=[4])
    link = ArduinoSerial(board.port, CM)
    loop, cam, pilot = car_loop(video, link)
    loop.run()
    board.close()
    # 9 frames, 1 failed read (skipped), 1 tick that found the end of the file
    assert cam.frames == pilot.calls == 9 and cam.failed_reads == 1 and loop.record["loop"] == 10
    assert loop.faults == {"camera_read": 1}
    assert loop.stop_reason == f"camera {video}: end of stream after 9 frames"
    assert board.lines() == ["MODE autonomous", *[DRIVE] * 4, HELD, *[DRIVE] * 5, HELD, NEUTRAL, "MODE manual"]
    out = capsys.readouterr().out.splitlines()
    assert [o for o in out if o.startswith("warning:")] == [
        f"warning: camera {video}: a read failed after 4 frames: tick skipped, neutral throttle"]


def test_reads_failing_in_a_row_end_the_run_with_neutral_and_one_line(tmp_path, board):
    video = write_video(tmp_path / "zed.avi", 10, truncate_after=6)  # the file ends early: every read fails
    link = ArduinoSerial(board.port, CM)
    loop, cam, pilot = car_loop(video, link, max_failed_reads=3)
    with pytest.raises(DriveFault) as e:
        loop.run()
    board.close()
    assert str(e.value) == (f"{video}: camera: 3 reads in a row failed after 6 frames (lost or ended early); "
                            "stopped with neutral throttle")
    assert cam.frames == pilot.calls == 6 and loop.faults == {"camera_read": 3} and cam.cap is not None
    # the two skipped ticks sent neutral, the third raised in the camera, the shutdown sent neutral
    assert board.lines() == ["MODE autonomous", *[DRIVE] * 6, HELD, HELD, NEUTRAL, "MODE manual"]


class DroppingSimCamera(SimCamera):
    """The simulator's camera with the reads of some loops failing the way the ZED's do."""

    def __init__(self, *a, drop=(), **k):
        super().__init__(*a, **k)
        self.drop = set(drop)

    def run(self, record):
        super().run(record)
        if record["loop"] in self.drop:
            record["cam/left"] = record["cam/right"] = record["cam/frame"] = None
            record["cam/ok"] = False


class Probe:
    name = "probe"

    def __init__(self):
        self.seen = []

    def run(self, record):
        self.seen.append((record["act/steering"], record["act/throttle"], record.get("pilot/skipped")))


def test_the_pilot_path_on_the_simulator_skips_a_dropped_frame():
    setup = SimSetup.create()
    run = setup.run("ccw")
    pilot, probe = FramePilot(), Probe()
    loop = build_vehicle(DroppingSimCamera(run.world, run.renderer, frame_rate=5.0, drop={3, 4}),
                         SimActuator(run.world), mode="autonomous", pilot=pilot, extra=[probe],
                         commands=CommandMap.of(setup.vehicle))
    loop.run(max_loops=8)
    assert pilot.calls == 6
    assert probe.seen[2] == (30.0, 0.6, False)
    assert probe.seen[3] == probe.seen[4] == (30.0, 0.0, True)  # steering held, neutral throttle
    assert probe.seen[5] == (30.0, 0.6, False)


# --- the serial port ---------------------------------------------------------------------------------------


def test_a_pulled_cable_ends_the_run_with_one_line_after_trying_neutral(tmp_path):
    video = write_video(tmp_path / "zed.avi", 200)
    b = Board(streaming=True)
    b.pull_after_cmds = 5
    try:
        link = ArduinoSerial(b.port, CM)
        loop, cam, pilot = car_loop(video, link)
        loop.rate_hz = 50
        with pytest.raises(DriveFault) as e:
            loop.run()
    finally:
        b.close()
    msg = str(e.value)
    assert msg.startswith(f"{b.port}: serial port lost (") and "fail-safe" in msg and "\n" not in msg
    assert 5 <= cam.frames < 20 and link.lost and link.ser is None  # stopped at once, the port closed
    assert not link.neutral_sent  # it was tried (the port was gone): the board's fail-safe acts
    assert b.lines()[0] == "MODE autonomous" and set(b.lines()[1:]) == {DRIVE}


def test_drive_cli_a_pulled_cable_while_recording_is_one_line_exit_2_and_the_frames_are_kept(tmp_path):
    video = write_video(tmp_path / "zed.avi", 300)
    b = Board(streaming=True)

    def pull_once_running():
        end = time.monotonic() + 60
        while b"MODE recording" not in b.buf and time.monotonic() < end:
            time.sleep(0.02)
        time.sleep(0.5)
        b.pull()

    timer = threading.Thread(target=pull_once_running, daemon=True)
    timer.start()
    try:
        r = drive("mode=recording", f"deploy.camera.device={video}", f"deploy.arduino.port={b.port}",
                  f"out_dir={tmp_path / 'logs'}", "deploy.rate_hz=30", cwd=tmp_path)
    finally:
        timer.join(5)
        b.close()
    line = one_error_line(r, f"error: {b.port}: serial port lost (")
    assert "fail-safe" in line
    (log,) = list((tmp_path / "logs").iterdir())
    with LapReader(log) as lap:  # what was recorded before the cable went stays
        assert 5 <= len(lap) < 300 and f"wrote {log}" in r.stdout


# --- the receiver's age ------------------------------------------------------------------------------------


def test_receiver_readings_carry_their_age_and_a_stall_makes_them_stale(capsys):
    b = Board(streaming=True)
    try:
        link = ArduinoSerial(b.port, CM, max_age=0.1)
        part, ms = link.receiver(), ModeSwitch(CM)
        rec = {"mode": "recording"}
        end = time.monotonic() + 2
        while rec.get("user/steering_pwm") is None and time.monotonic() < end:
            time.sleep(0.02)
            part.run(rec)
        part.run(rec)
        assert rec["user/steering_pwm"] == 1733 and 0 <= rec["user/rc_age"] < 0.1 and rec["user/stale"] is False
        time.sleep(0.25)  # the host stalls; the board goes on writing, the lines wait in the buffer
        part.run(rec)
        ms.run(rec)
        assert rec["user/stale"] is True and rec["user/rc_age"] >= 0.25  # read now, but up to 0.25 s old
        assert "user/steering_pwm" not in rec and rec["act/throttle_pwm"] == 1500  # recorded/forwarded: neutral
        assert rec["faults"] == {"receiver_stale": 1}
        time.sleep(0.03)
        part.run(rec)  # the next poll's readings arrived within 30 ms: fresh again
        ms.run(rec)
        assert rec["user/stale"] is False and rec["act/throttle_pwm"] == 1650 and rec["user/rc_age"] < 0.1
        b.streaming.clear()  # the board goes quiet: the last reading ages
        time.sleep(0.05)
        part.run(rec)
        time.sleep(0.2)
        part.run(rec)
        part.run(rec)
        assert rec["user/stale"] is True and rec["user/rc_age"] >= 0.2 and rec["faults"] == {"receiver_stale": 3}
        rec["mode"] = "autonomous"  # the pilot drives: the age is kept, not counted
        part.run(rec)
        assert rec["faults"] == {"receiver_stale": 3} and rec["user/rc_age"] >= 0.2
        link.shutdown()
    finally:
        b.close()
    warnings = [o for o in capsys.readouterr().out.splitlines() if o.startswith("warning:")]
    assert len(warnings) == 2 and all("not used, neutral throttle until a fresh one" in w for w in warnings)


def test_drive_cli_a_host_stall_records_neutral_not_the_old_reading(tmp_path):
    """SIGSTOP the host for 0.5 s while it records at 30 Hz and the board streams: the readings that waited
    in the buffer are not used (the frame after the stall records neutral throttle), the fault is one
    warning, and the run ends at the video's end with exit 0."""
    video = write_video(tmp_path / "zed.avi", 45)
    b = Board(streaming=True)
    cmd = [sys.executable, "-m", "hmt_core.drive", "platform=car", "mode=recording", f"deploy.camera.device={video}",
           f"deploy.arduino.port={b.port}", f"out_dir={tmp_path / 'logs'}", "deploy.rate_hz=30"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        end = time.monotonic() + 60
        while b"MODE recording" not in b.buf and time.monotonic() < end:
            time.sleep(0.01)
        time.sleep(0.4)
        os.kill(p.pid, signal.SIGSTOP)
        time.sleep(0.5)
        os.kill(p.pid, signal.SIGCONT)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
        b.close()
    assert p.returncode == 0 and "Traceback" not in err and "error" not in err, err
    # one warning per stale episode: the stall's (a loaded host may add a short one of its own)
    warnings = [o for o in out.splitlines() if o.startswith("warning:") and " s old (limit" in o]
    assert warnings and "s old (limit 100 ms)" in warnings[0], out
    assert float(warnings[0].split("receiver reading ")[1].split(" s old")[0]) >= 0.4
    assert "receiver_stale" in out and f"stopped: camera {video}: end of stream after 45 frames" in out
    (log,) = list((tmp_path / "logs").iterdir())
    with LapReader(log) as lap:
        thr = lap.array("throttle_pwm")
        assert len(lap) == 45 and (thr == 1650).sum() >= 30  # the last frames may be stale on a loaded host
        stale = np.flatnonzero((thr[1:] == 1500) & (thr[:-1] == 1650)) + 1
        assert 1 <= len(stale) <= len(warnings)  # neutral recorded after the stall, not the old reading


def test_drive_cli_camera_faults(tmp_path):
    b = Board(streaming=True)
    try:
        video = write_video(tmp_path / "zed.avi", 20, corrupt=[7])
        r = drive("mode=recording", f"deploy.camera.device={video}", f"deploy.arduino.port={b.port}",
                  f"out_dir={tmp_path / 'logs'}", "deploy.rate_hz=30", cwd=tmp_path)
        assert r.returncode == 0 and "Traceback" not in r.stderr and "error" not in r.stderr, r.stderr
        assert f"stopped: camera {video}: end of stream after 19 frames" in r.stdout
        assert "camera_read 1" in r.stdout
        (log,) = list((tmp_path / "logs").iterdir())
        with LapReader(log) as lap:
            assert len(lap) == 19
        short = write_video(tmp_path / "short.avi", 20, truncate_after=8)
        r = drive("mode=manual", f"deploy.camera.device={short}", f"deploy.arduino.port={b.port}",
                  "deploy.rate_hz=30", "deploy.camera.max_failed_reads=4", cwd=tmp_path)
        one_error_line(r, f"error: {short}: camera: 4 reads in a row failed after 8 frames")
        assert "camera_read 4" in r.stdout
        r = drive(f"deploy.arduino.port={b.port}", f"deploy.camera.device={short}", "deploy.rate_hz=5", cwd=tmp_path)
        one_error_line(r, "deploy.arduino.max_age_ms (100) must exceed the loop period")
    finally:
        b.close()

"""The drive loop's faults with the real parts (docs/deploy.md#faults): the ZED read by OpenCV from a
recorded side-by-side video (a corrupt frame, a truncated file, the end of the file), the board over
a real pty with pyserial (tests/board_emulator.py plays it on the master end with the real packets of
hmt_core.drive.protocol; closing it is the pulled USB cable; the firmware itself is tested in simavr,
tests/test_firmware.py), the simulator platform for the pilot path, and a real host stall (SIGSTOP)
for the receiver's age. Every fault ends in neutral on the wire and one line, never a traceback."""
import os
import signal
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest
from omegaconf import OmegaConf

from hmt_core.apps import drive as drive_app
from hmt_core.data.calibration import PwmCalibration
from hmt_core.data.laplog import LapReader
from hmt_core.drive import ArduinoSerial, CommandMap, ModeSwitch, SimActuator, SimCamera, ZedCamera, build_vehicle
from hmt_core.drive import protocol as P
from hmt_core.decision import ENGAGE, IntentEngine
from hmt_core.drive.hardware import WRITE_TIMEOUT_S, FixedRequest, IntentSwitch, KeyRequest, SwitchRequest
from hmt_core.drive.parts import DriveFault
from hmt_core.errors import ConfigError, HmtError
from hmt_core.interfaces import Decision, Pilot
from hmt_core.sim.setup import SimSetup
from hmt_core.tasks import get_tasks

from board_emulator import Board

CAL = PwmCalibration(1100.0, 1520.0, 1940.0)
CM = CommandMap(CAL, 1500.0, 2000.0)
NEUTRAL = "CMD autonomous 1520 1500"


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


@pytest.fixture
def board():
    b = Board(rc=None)  # no receiver: the autonomous tests need none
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


DRIVE = f"CMD autonomous {CM.steering_pwm(30.0)} 1800"  # the pilot's command on the wire
HELD = f"CMD autonomous {CM.steering_pwm(30.0)} 1500"  # a skipped tick: steering held, neutral throttle


def car_loop(video, link, mode="autonomous", pilot=None, extra=None, **cam):
    """The car's loop as build_car makes it: it starts in manual, `mode` is requested (and acknowledged)."""
    cam = ZedCamera(str(video), **cam)
    pilot = pilot or (FramePilot() if mode == "autonomous" else None)
    link.request = FixedRequest(mode)
    return build_vehicle(cam, link, mode="manual", pilot=pilot, user=link.receiver(), commands=CM,
                         extra=extra), cam, pilot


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
    assert board.all_lines()[0] == "HELLO" and board.mode == "manual"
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
    b = Board()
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
    assert not link.neutral_sent  # the port was gone: the board's fail-safe acts
    assert b.lines()[0] == "MODE autonomous" and set(b.lines()[1:]) == {DRIVE}


def test_a_host_paused_in_the_middle_of_a_write_is_not_a_lost_port(monkeypatch):
    """The host stops for 0.3 s inside the write of a command (a stall, SIGSTOP: the bytes are out, the process
    is not running). pyserial's own write timeout counted that pause and reported the complete write as a
    timeout, which stopped the car (seen in CI); the link only calls a port lost when it takes no byte."""
    b = Board()
    try:
        link = ArduinoSerial(b.port, CM, stall_ms=0)
        fd, real_write = link.ser.fileno(), os.write

        def paused_write(f, data):
            n = real_write(f, data)
            if f == fd:
                time.sleep(0.3)
            return n

        monkeypatch.setattr(os, "write", paused_write)
        link.send(CM.steering_pwm(30.0), 1800, mode="autonomous")
        monkeypatch.undo()
        assert link.lost is None
        assert b.wait(lambda: DRIVE in b.lines(), 5), b.lines()
    finally:
        b.close()


def test_a_port_that_takes_nothing_is_lost_and_a_slow_one_is_not():
    """A board that reads nothing for 0.05 s while the host writes more than the pty holds: the write waits and
    completes. One that reads nothing at all: one line, serial port lost (Write timeout), after 0.1 s with
    no byte taken."""
    b = Board()
    try:
        link = ArduinoSerial(b.port, CM, stall_ms=0)
        burst = P.encode(P.COMMAND, 0, mode=P.MODE_CODE["manual"], flags=0, steering_us=1520, throttle_us=1500) * 20000
        b.deaf.set()
        threading.Timer(0.05, b.deaf.clear).start()
        link.write_timeout_s = 5.0  # room for the board's thread on a loaded machine: the wait is what is tested
        link._write(burst)  # more than the pty's buffer: it had to wait for the board
        assert link.lost is None
        link.write_timeout_s = WRITE_TIMEOUT_S
        b.deaf.set()
        with pytest.raises(DriveFault) as e:
            for _ in range(len(burst)):  # fills the port, then one write waits 0.1 s for room and fails
                link.send(1520, 1500)
        msg = str(e.value)
        assert msg.startswith(f"{b.port}: serial port lost (Write timeout)") and "\n" not in msg
    finally:
        b.deaf.clear()
        b.close()


def test_drive_cli_a_pulled_cable_while_recording_is_one_line_exit_2_and_the_frames_are_kept(tmp_path):
    video = write_video(tmp_path / "zed.avi", 300)
    b = Board(aux=2000)  # the transmitter's mode switch is at "engaged": the host requests recording

    def pull_once_running():
        b.wait(lambda: b.mode == "recording", 60)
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
    b = Board()
    try:
        link = ArduinoSerial(b.port, CM, max_age=0.1, request=FixedRequest("recording"))
        part, ms = link.receiver(), ModeSwitch(CM)
        rec = {"mode": "manual"}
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
        link.request = FixedRequest("autonomous")  # the pilot drives: the age is kept, not counted
        part.run(rec)
        assert rec["mode"] == "autonomous" and b.mode == "autonomous"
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
    b = Board(aux=2000)
    cmd = [sys.executable, "-m", "hmt_core.drive", "platform=car", "mode=recording", f"deploy.camera.device={video}",
           f"deploy.arduino.port={b.port}", f"out_dir={tmp_path / 'logs'}", "deploy.rate_hz=30"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        b.wait(lambda: b.mode == "recording", 60)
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
    b = Board(aux=2000)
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
        r = drive(f"deploy.arduino.port={b.port}", f"deploy.camera.device={short}", "deploy.start_mode=autonomous",
                  cwd=tmp_path)
        one_error_line(r, "error: deploy.start_mode must be manual or recording (autonomous needs an explicit request")
    finally:
        b.close()


# --- the pilot, the loop, the board (the framed protocol's host side) ----------------------------------------


class ScriptedPilot(FramePilot):
    """FramePilot, with some calls returning NaN / inf, sleeping, or raising."""

    def __init__(self, nan=(), sleep=None, boom=None):
        super().__init__()
        self.nan, self.sleep, self.boom = set(nan), sleep or {}, boom

    def step(self, frame, **telemetry):
        d = super().step(frame, **telemetry)
        if self.calls == self.boom:
            raise RuntimeError("boom")
        if self.calls in self.sleep:
            time.sleep(self.sleep[self.calls])
        if self.calls in self.nan:
            return Decision(1, "straightaway", np.ones(1), float("nan") if self.calls % 2 else 30.0, float("inf"))
        return d


def test_a_pilot_returning_nan_or_inf_is_not_used(tmp_path, board, capsys):
    video = write_video(tmp_path / "zed.avi", 8)
    link = ArduinoSerial(board.port, CM)
    loop, cam, pilot = car_loop(video, link, pilot=ScriptedPilot(nan=(3, 4, 6)))
    loop.run()
    board.close()
    assert loop.faults == {"pilot_nonfinite": 3}
    assert board.lines() == ["MODE autonomous", DRIVE, DRIVE, HELD, HELD, DRIVE, HELD, DRIVE, DRIVE, HELD, NEUTRAL,
                             "MODE manual"]
    warnings = [o for o in capsys.readouterr().out.splitlines() if o.startswith("warning:")]
    assert len(warnings) == 2 and all("not used, neutral throttle, steering held" in w for w in warnings)


def test_a_pilot_that_raises_ends_the_run_with_neutral_and_one_line(tmp_path, board):
    video = write_video(tmp_path / "zed.avi", 10)
    link = ArduinoSerial(board.port, CM)
    loop, cam, pilot = car_loop(video, link, pilot=ScriptedPilot(boom=4))
    with pytest.raises(DriveFault) as e:
        loop.run()
    board.close()
    assert str(e.value) == "pilot:ScriptedPilot: the pilot raised RuntimeError: boom; stopped with neutral throttle"
    assert board.lines() == ["MODE autonomous", DRIVE, DRIVE, DRIVE, NEUTRAL, "MODE manual"]


def test_a_stalled_loop_gets_neutral_from_the_watchdog_and_an_old_frame_is_not_driven(tmp_path, board, capsys):
    """The pilot hangs for 0.4 s on its 4th frame: while it hangs the host's watchdog sends neutral throttle
    with the steering held (the loop is not there to do it), and the command from that (now old) frame goes
    out with neutral throttle."""
    video = write_video(tmp_path / "zed.avi", 8)
    link = ArduinoSerial(board.port, CM)
    loop, cam, pilot = car_loop(video, link, pilot=ScriptedPilot(sleep={4: 0.4}))
    loop.run()
    board.close()
    lines = board.all_lines()
    fs = [i for i, x in enumerate(lines) if x.startswith("FS ")]
    assert fs and set(lines[i] for i in fs) == {f"FS autonomous {CM.steering_pwm(30.0)} 1500"}
    # the watchdog's commands come between the third frame's and the (old) fourth frame's
    assert board.lines() == ["MODE autonomous", *[DRIVE] * 3, HELD, *[DRIVE] * 4, HELD, NEUTRAL, "MODE manual"]
    held = lines.index(HELD)
    assert lines[held - 1].startswith("FS ") and lines[held - 2].startswith("FS ")
    assert loop.faults["host_stall"] == 1 and loop.faults["frame_old"] == 1
    out = capsys.readouterr().out
    assert "the loop sent no command for" in out and "ms old (limit 150 ms): neutral throttle" in out


def test_ctrl_c_sends_neutral_and_manual(tmp_path, board):
    video = write_video(tmp_path / "zed.avi", 20)

    class CtrlC:
        name = "ctrl_c"

        def run(self, record):
            if record["loop"] == 4:
                raise KeyboardInterrupt

    link = ArduinoSerial(board.port, CM)
    loop, cam, pilot = car_loop(video, link, extra=[CtrlC()])
    with pytest.raises(KeyboardInterrupt):
        loop.run()
    board.close()
    assert board.lines() == ["MODE autonomous", *[DRIVE] * 4, NEUTRAL, "MODE manual"] and board.mode == "manual"


def test_a_board_reset_mid_run_is_handshaken_again_and_not_driven(tmp_path, capsys):
    video = write_video(tmp_path / "zed.avi", 40)
    b = Board(rc=(1500, 1500))

    class Reset:
        name = "reset"

        def run(self, record):
            if record["loop"] == 5:
                b.reset()
                time.sleep(0.05)

    try:
        link = ArduinoSerial(b.port, CM)
        loop, cam, pilot = car_loop(video, link, extra=[Reset()])
        loop.run()
    finally:
        b.close()
    lines = b.all_lines()
    assert lines.count("HELLO") >= 2 and loop.faults["board_reset"] == 1 and link.resets == 1
    second = len(lines) - 1 - lines[::-1].index("HELLO")
    after = lines[second + 1:]
    # after the new handshake: manual commands only (the driver has the transmitter), never autonomous again
    assert after[:-2] and all(x.startswith("CMD manual") for x in after[:-1]) and after[-1] == "MODE manual"
    assert "MODE autonomous" not in after and loop.mode == "manual"
    assert capsys.readouterr().out.count("the board reset mid-run") == 1


def test_protocol_mismatch_and_another_board_are_one_line_before_any_command():
    b = Board(version=P.PROTOCOL_VERSION + 1)
    try:
        with pytest.raises(HmtError) as e:
            ArduinoSerial(b.port, CM)
        assert str(e.value).startswith(f"{b.port}: protocol version mismatch: the board's firmware 1.0.0 speaks "
                                       f"version {P.PROTOCOL_VERSION + 1}, this host version {P.PROTOCOL_VERSION}")
        assert set(b.all_lines()) == {"HELLO"}
    finally:
        b.close()
    b = Board(board_id=7)
    try:
        with pytest.raises(HmtError, match="board id mismatch: the board is 7, deploy.arduino.board_id is 3"):
            ArduinoSerial(b.port, CM, board_id=3)
        assert set(b.all_lines()) == {"HELLO"}
    finally:
        b.close()
    master, slave = os.openpty()  # a port that nobody answers: the handshake times out
    try:
        with pytest.raises(HmtError, match="no handshake with the board in 0.3 s"):
            ArduinoSerial(os.ttyname(slave), CM, handshake_timeout=0.3)
    finally:
        os.close(master)
        os.close(slave)


def test_the_mode_changes_only_on_a_request_the_board_acknowledges(capsys):
    b = Board(aux=2000)  # the switch is already at "engaged" when the host starts
    try:
        link = ArduinoSerial(b.port, CM, request=SwitchRequest("autonomous"))
        part, rec = link.receiver(), {"mode": "manual"}

        def tick(aux=None):
            if aux is not None:
                b.aux = aux
                time.sleep(0.06)
            part.run(rec)
            return rec["mode"], b.mode

        assert tick() == ("manual", "manual")  # a switch left engaged does not start the pilot
        assert tick(1500) == ("manual", "manual")  # between the thresholds: no request
        assert tick(1000) == ("manual", "manual")  # released: armed
        assert tick(2000) == ("autonomous", "autonomous")
        assert tick(1000) == ("manual", "manual")
        b.accept = False  # a board that refuses (e.g. the transmitter's throttle off neutral)
        assert tick(2000) == ("manual", "manual") and tick() == ("manual", "manual")
        link.shutdown()
    finally:
        b.close()
    out = capsys.readouterr().out.splitlines()
    assert [o for o in out if o.startswith("warning:") and "refused" in o] == [
        f"warning: {b.port}: the board refused autonomous (the transmitter's throttle is off neutral); staying in manual"]
    assert out.count("mode: autonomous (board acknowledged)") == 1


def test_a_silent_board_ends_the_run(tmp_path):
    video = write_video(tmp_path / "zed.avi", 200)
    b = Board()

    class Quiet:
        name = "quiet"

        def run(self, record):
            if record["loop"] == 3:
                b.streaming.clear()

    try:
        link = ArduinoSerial(b.port, CM)
        loop, cam, pilot = car_loop(video, link, extra=[Quiet()])
        loop.rate_hz = 50
        with pytest.raises(DriveFault, match=r"the board stopped reporting \(1\.\d s without a packet\)"):
            loop.run()
    finally:
        b.close()
    assert b.lines()[-2:] == [NEUTRAL, "MODE manual"]


def test_key_requests_from_a_stream():
    r, w = os.pipe()
    b = Board(rc=(1500, 1500))
    try:
        with os.fdopen(r) as keys:
            link = ArduinoSerial(b.port, CM, request=KeyRequest("autonomous", stream=keys))
            part, rec = link.receiver(), {"mode": "manual"}
            part.run(rec)
            assert rec["mode"] == "manual"  # no key: no request
            os.write(w, b"e\n")
            part.run(rec)
            assert rec["mode"] == b.mode == "autonomous"
            os.write(w, b"m\n")
            part.run(rec)
            assert rec["mode"] == b.mode == "manual"
            link.shutdown()
    finally:
        os.close(w)
        b.close()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "kill"])
def test_drive_cli_ctrl_c_sends_neutral_and_manual(tmp_path, sig):
    """Ctrl-C or ``kill`` ends a car run through the shutdown: neutral, then manual. The child starts with
    SIGINT ignored, as a process launched in the background by a non-interactive shell does (nohup,
    ``&``, CI): the drive app installs its own handlers."""
    video = write_video(tmp_path / "zed.avi", 1800)  # 60 s at 30 Hz: the Ctrl-C comes long before its end
    b = Board(aux=2000)
    logs = tmp_path / "logs"
    cmd = [sys.executable, "-m", "hmt_core.drive", "platform=car", "mode=recording", f"deploy.camera.device={video}",
           f"deploy.arduino.port={b.port}", f"out_dir={logs}", "deploy.rate_hz=30"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        # the loop is recording (its lap log exists and the board got the loop's commands), not still starting
        assert b.wait(lambda: b.count("CMD recording") >= 5 and logs.is_dir() and any(logs.iterdir()), 60)
        os.kill(p.pid, sig)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
        b.close()
    assert p.returncode == 0 and "Traceback" not in err and "stopped (Ctrl-C)" in out, out + err
    assert b.lines()[-2:] == ["CMD recording 1520 1500", "MODE manual"] and b.mode == "manual"
    (log,) = list((tmp_path / "logs").iterdir())
    with LapReader(log) as lap:
        assert len(lap) >= 5


# --- the transmitter's intent channel ---------------------------------------------------------------------
ISLAND = [{"name": "island", "routes": {"straight": {"task": 1, "side": "right"}, "swerve": {"task": 2, "side": "left"}}}]


def _intent_ticks(b, link, switch):
    """tick(us): the emulated board's intent channel at `us` for a few STATUS packets, then one loop tick (the
    receiver part reads the board, the switch its latest reading); returns what the switch queued."""
    part, rec = link.receiver(), {"mode": "manual"}

    def tick(us):
        b.intent = us
        time.sleep(0.06)
        part.run(rec)
        n = len(switch.queued)
        switch.run(rec)
        return switch.queued[n:]
    return tick


def test_the_intent_channel_queues_one_intent_per_move_of_the_switch(capsys):
    b = Board(intent=1100)  # the switch is already at "left" when the host starts
    got = []
    try:
        link = ArduinoSerial(b.port, CM)
        tick = _intent_ticks(b, link, IntentSwitch(got.append, link=link))
        assert tick(1100) == [] and tick(1100) == []  # held since the start: nothing until seen in the middle
        assert tick(1500) == []  # the middle: nothing
        assert tick(1100) == ["left"] and tick(1100) == [] and tick(1250) == []  # held low: one left
        assert tick(1500) == [] and tick(1500) == []
        assert tick(1900) == ["right"] and tick(1900) == [] and tick(2000) == []  # moved high: one right
        assert tick(0) == [] and tick(0) == [] and tick(1900) == []  # no channel: nothing, and no new move after it
        assert tick(1699) == [] and tick(1300) == ["left"]  # the thresholds: at or below 1300, at or above 1700
        assert tick(1301) == [] and tick(1700) == ["right"]
        link.shutdown()
    finally:
        b.close()
    assert got == ["left", "right", "left", "right"]
    out = capsys.readouterr().out
    assert out.count("intent queued: left (the transmitter's intent channel)") == 2

    b = Board()  # no intent channel at all (rc_intent_us 0): nothing, ever
    got = []
    try:
        link = ArduinoSerial(b.port, CM)
        tick = _intent_ticks(b, link, IntentSwitch(got.append, link=link))
        assert [tick(0) for _ in range(4)] == [[]] * 4 and got == []
        link.shutdown()
    finally:
        b.close()

    with pytest.raises(ConfigError, match=r"deploy.intent_channel: left_below_us \(1700\) must be below "
                                          r"right_above_us \(1300\)"):
        IntentSwitch(got.append, 1700, 1300)


def test_an_intent_from_the_transmitter_reaches_the_decision_engine(capsys):
    engine = IntentEngine([1, 2], ISLAND, intents=[])
    b = Board(intent=1500)
    try:
        link = ArduinoSerial(b.port, CM)
        tick = _intent_ticks(b, link, IntentSwitch(engine.push, link=link))
        for us in (1500, 1000, 1000, 1500, 2000, 2000, 1500, 1000):
            tick(us)
        link.shutdown()
    finally:
        b.close()
    assert engine.queue == ["left", "right", "left"]
    assert [engine(np.array([0.6, 0.4])) for _ in range(ENGAGE)][-1] == 1  # the first fork: left is the swerve (task 2)

    def refuse(intent):  # an engine that does not take it: one warning line, nothing queued, no fault
        raise ConfigError(f"intent: {intent!r} is not a route of this track")
    sw = IntentSwitch(refuse)
    status = type("Link", (), {"status": type("S", (), {"rc_intent_us": 1500})()})()
    sw.read(status)
    status.status.rc_intent_us = 1900
    assert sw.read(status) is None and sw.queued == []
    assert "warning: the transmitter's intent channel: intent: 'right' is not a route of this track" in \
        capsys.readouterr().out


class _ForkPilot(FramePilot):
    """A hierarchy (the registry's tasks) with a decision hook: the drive app hands it an intent engine."""

    def __init__(self):
        super().__init__()
        self.tasks = list(get_tasks())
        self.decide = lambda p: int(np.argmax(p))


def _car_cfg(tmp_path, track):
    return OmegaConf.create({"mode": "autonomous", "pilot": str(tmp_path), "classifier": "mcn", "pilot_throttle": 0.5,
                             "max_seconds": 0, "intents": None, "destination": None,
                             "deploy": {"name": "xmaxx", "track": track, "direction": "ccw"}})


def test_the_car_loop_wires_the_intent_channel_into_the_engine_on_a_track_with_forks(tmp_path, monkeypatch, capsys):
    video = write_video(tmp_path / "zed.avi", 5)
    b = Board(intent=1500)
    channel = {"left_below_us": 1300, "right_above_us": 1700}
    try:
        link = ArduinoSerial(b.port, CM)
        pilot = _ForkPilot()
        monkeypatch.setattr(drive_app, "load_pilot", lambda *a, **k: pilot)
        cam = ZedCamera(str(video))
        loop, _, _ = drive_app._car_loop(_car_cfg(tmp_path, "fork"), cam, link, CAL, CM, 15.0, channel=channel)
        (switch,) = [p for p in loop.parts if isinstance(p, IntentSwitch)]
        engine = pilot.decide
        assert isinstance(engine, IntentEngine) and switch.on_intent == engine.push and switch.link is link
        assert "intents from the transmitter: the intent channel (D3)" in capsys.readouterr().out
        tick = _intent_ticks(b, link, switch)
        for us in (1500, 1100, 1100, 1500, 1900):
            tick(us)
        assert engine.queue == ["left", "right"]
        # no intent channel configured, or a track without forks: no switch in the loop
        for track, ch in (("fork", None), ("five_zone", channel)):
            pilot = _ForkPilot()
            loop, _, _ = drive_app._car_loop(_car_cfg(tmp_path, track), cam, link, CAL, CM, 15.0, channel=ch)
            assert not [p for p in loop.parts if isinstance(p, IntentSwitch)]
        cam.shutdown()
        link.shutdown()
    finally:
        b.close()


def test_intent_channel_settings_are_checked_in_one_line():
    check = drive_app._intent_channel
    assert check(OmegaConf.create({"intent_channel": None})) is None
    assert check(OmegaConf.create({"intent_channel": {"left_below_us": 1200}})) == \
        {"left_below_us": 1200, "right_above_us": 1700}
    for value, problem in (({"left_below_us": 1800}, "left_below_us (1800) must be below right_above_us (1700)"),
                           ({"left_below_us": "low"}, "left_below_us must be a pulse width in whole us, 800..2200, "
                                                      "got 'low'"),
                           ({"right_above_us": 2500}, "right_above_us must be a pulse width in whole us"),
                           ({"left_below": 1300}, "unknown key 'left_below'"),
                           (1300, "must be {left_below_us, right_above_us} or null, got 1300")):
        with pytest.raises(ConfigError) as e:
            check(OmegaConf.create({"intent_channel": value}))
        assert str(e.value).startswith("deploy.intent_channel: ") and problem in str(e.value), str(e.value)


def test_drive_cli_a_bad_intent_channel_is_one_line(tmp_path):
    r = drive("mode=autonomous", "deploy.intent_channel.right_above_us=1200", cwd=tmp_path)
    one_error_line(r, "error: deploy.intent_channel: left_below_us (1300) must be below right_above_us (1200)")

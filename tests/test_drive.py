"""The drive loop: parts over a shared record, modes, timing, the simulator pair, and the car's hardware
parts over real channels (a pty with a board emulator speaking docs/protocol.md for the Arduino, a
side-by-side video file for the ZED)."""
import os
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from board_emulator import Board
from hmt_core.data.calibration import PwmCalibration
from hmt_core.drive import ArduinoSerial, CommandMap, LapRecorderPart, ModeSwitch, SimActuator, SimCamera, Vehicle, ZedCamera, build_vehicle
from hmt_core.drive.hardware import FixedRequest
from hmt_core.errors import ConfigError, HmtError
from hmt_core.interfaces import Decision, Pilot
from hmt_core.data.laplog import LapReader
from hmt_core.sim.expert import ExpertPilot
from hmt_core.sim.setup import SimSetup

CAL = PwmCalibration(1100.0, 1520.0, 1940.0)
CM = CommandMap(CAL, 1500.0, 2000.0)


class Counter:
    def __init__(self, name, stop_at=None):
        self.name, self.stop_at, self.calls = name, stop_at, 0
        self.down = False

    def run(self, record):
        self.calls += 1
        record.setdefault("order", []).append(self.name)
        if self.stop_at is not None and self.calls >= self.stop_at:
            record["stop"] = True

    def shutdown(self):
        self.down = True


def test_parts_run_in_order_over_one_record_and_are_timed():
    a, b = Counter("a"), Counter("b", stop_at=5)
    v = Vehicle([a, b], mode="manual")
    prof = v.run(max_loops=100)
    assert a.calls == b.calls == 5 and a.down and b.down
    assert v.record["order"][:4] == ["a", "b", "a", "b"] and v.record["loop"] == 4
    st = prof.stats()
    assert set(st) == {"a", "b", "loop"} and st["a"]["calls"] == 5
    rep = prof.report()
    assert "p50" in rep and "p99" in rep and "| a " in rep and "loop rate" in rep
    with pytest.raises(ConfigError, match="drive mode"):
        Vehicle([a], mode="flying")


def test_loop_rate():
    v = Vehicle([Counter("a")], rate_hz=100)
    t0 = time.perf_counter()
    v.run(max_loops=10)
    assert time.perf_counter() - t0 >= 0.085


def test_mode_switch_picks_the_driver_and_passes_receiver_pwm_through():
    ms = ModeSwitch(CM)
    rec = {"mode": "recording", "user/steering_pwm": 1733, "user/throttle_pwm": 1650, "pilot/steering": -80.0,
           "pilot/throttle": 0.9}
    ms.run(rec)
    assert rec["act/steering_pwm"] == 1733 and rec["act/throttle_pwm"] == 1650  # exactly what the receiver said
    assert rec["act/steering"] == pytest.approx(float(CAL.to_steering(1733)))
    assert rec["act/throttle"] == pytest.approx(0.3)
    rec["mode"] = "autonomous"
    ms.run(rec)
    assert rec["act/steering"] == -80.0 and rec["act/steering_pwm"] == round(float(CAL.to_pwm(-80)))
    assert rec["act/throttle_pwm"] == 1950


class Straight(Pilot):
    def __init__(self):
        self.calls, self.resets = 0, 0

    def reset(self):
        self.resets += 1

    def step(self, frame, **telemetry):
        assert frame.shape == (6, 94, 168) and "s" in telemetry  # the network input and the sim's telemetry
        self.calls += 1
        return Decision(1, "straightaway", np.ones(1), 0.0, 0.5)


@pytest.fixture(scope="module")
def setup():
    return SimSetup.create()


def sim_loop(setup, mode, pilot=None, recorder_dir=None, laps=1, rate=5.0, max_loops=None):
    run = setup.run("ccw")
    world = run.world
    recorder = None
    if recorder_dir is not None:
        recorder = LapRecorderPart(lambda lap: recorder_dir / f"lap{lap}.h5" if lap >= 0 else None, direction="ccw",
                                   track="five_zone", vehicle="xmaxx", camera="zed", calibration=setup.vehicle.calibration)
    loop = build_vehicle(SimCamera(world, run.renderer, frame_rate=rate),
                         SimActuator(world, stop_when=lambda w: w.lap >= laps), mode=mode, pilot=pilot,
                         user=ExpertPilot(run.expert), recorder=recorder, commands=CommandMap.of(setup.vehicle))
    loop.run(max_loops=max_loops)
    return loop, world, recorder


def test_manual_mode_the_user_drives_nothing_is_recorded(setup, tmp_path):
    pilot = Straight()
    loop, world, rec = sim_loop(setup, "manual", pilot=pilot, recorder_dir=tmp_path, max_loops=60)
    assert world.progress > 5.0 and pilot.calls == 0
    assert rec.frames == 0 and not list(tmp_path.iterdir())
    assert "user:ExpertPilot" in loop.profiler.stats()


def test_recording_mode_writes_one_lap_log_per_lap(setup, tmp_path):
    _loop, world, rec = sim_loop(setup, "recording", recorder_dir=tmp_path, laps=1)
    assert world.lap == 1 and world.cones_moved == 0
    assert [p.name for p in rec.written] == ["lap0.h5"] and sorted(os.listdir(tmp_path)) == ["lap0.h5"]
    with LapReader(tmp_path / "lap0.h5") as lap:
        assert len(lap) == rec.frames > 100 and set(np.unique(lap.array("zone"))) == {1, 2, 3, 4, 5}
        assert lap.calibration == setup.vehicle.calibration


def test_autonomous_mode_the_pilot_drives(setup):
    pilot = Straight()
    loop, _world, _ = sim_loop(setup, "autonomous", pilot=pilot, max_loops=30)
    assert pilot.calls == 30 and pilot.resets == 1
    assert "pilot:Straight" in loop.profiler.stats() and "user:ExpertPilot" not in loop.profiler.stats()
    assert loop.record["act/steering"] == 0.0
    with pytest.raises(ConfigError, match="needs a pilot"):
        build_vehicle(None, None, mode="autonomous")


def test_recorder_never_overwrites(tmp_path):
    (tmp_path / "lap0.h5").write_bytes(b"precious")
    part = LapRecorderPart(lambda lap: tmp_path / "lap0.h5", direction="cw", track="t", vehicle="v", camera="c",
                           calibration=CAL)
    with pytest.raises(HmtError, match="refusing to overwrite"):
        part.run({"mode": "recording", "lap": 0})
    assert (tmp_path / "lap0.h5").read_bytes() == b"precious"


# --- the car's hardware parts, over real channels ---------------------------------------------------------


def wait_rc(link, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        link.poll()
        if link.receiver_pwm() is not None:
            return link.receiver_pwm()
        time.sleep(0.01)
    return None


def test_board_receiver_readings_over_a_pty():
    b = Board(rc=(1733, 1600))
    try:
        link = ArduinoSerial(b.port, CM, request=FixedRequest("recording"))
        assert wait_rc(link) == (1733, 1600) and link.firmware == "1.0.0"
        rec = {"mode": "manual"}
        part = link.receiver()
        part.run(rec)
        assert rec["mode"] == "recording" and rec["user/steering_pwm"] == 1733
        b.rc = (1300, 1550)
        end = time.monotonic() + 2
        while rec["user/steering_pwm"] != 1300 and time.monotonic() < end:
            time.sleep(0.01)
            part.run(rec)
        assert (rec["user/steering_pwm"], rec["user/throttle_pwm"]) == (1300, 1550)
        assert rec["user/steering"] == pytest.approx(float(CAL.to_steering(1300)))
        b.rc = None  # the board reports the receiver lost: the last reading is not renewed, it ages out
        time.sleep(0.15)
        part.run(rec)
        assert "user/steering_pwm" not in rec
        link.shutdown()
    finally:
        b.close()


def test_board_commands_over_a_pty():
    b = Board()
    try:
        link = ArduinoSerial(b.port, CM)
        rec = {"mode": "manual", "act/steering_pwm": 1600, "act/throttle_pwm": 1700}
        link.run(rec)  # manual: the heartbeat command, neutral
        assert link.request_mode("autonomous")
        rec["mode"] = "autonomous"
        link.run(rec)
        rec.update({"act/steering_pwm": 1200, "act/throttle_pwm": 1750})
        link.run(rec)
        link.shutdown()  # neutral command, back to manual
        assert b.wait(lambda: b.lines()[-1:] == ["MODE manual"], 2)
    finally:
        b.close()
    assert b.lines() == ["CMD manual 1520 1500", "MODE autonomous", "CMD autonomous 1600 1700",
                         "CMD autonomous 1200 1750", "CMD autonomous 1520 1500", "MODE manual"]


def test_arduino_open_error_is_one_line():
    with pytest.raises(HmtError, match="cannot open the Arduino's serial port") as e:
        ArduinoSerial("/dev/no-such-tty", CM)
    assert "\n" not in str(e.value)


def test_zed_camera_splits_side_by_side_frames(tmp_path):
    path = tmp_path / "zed.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15, (1344, 376))
    assert w.isOpened()
    for _ in range(3):
        f = np.zeros((376, 1344, 3), np.uint8)
        f[:, :672] = (0, 0, 200)  # BGR red on the left eye
        f[:, 672:] = (200, 0, 0)  # BGR blue on the right eye
        w.write(f)
    w.release()
    cam = ZedCamera(str(path))
    rec = {}
    cam.run(rec)
    left, right = rec["cam/left"], rec["cam/right"]
    assert left.shape == right.shape == (376, 672, 3)
    assert left[..., 0].mean() > 150 and left[..., 2].mean() < 50  # RGB: red
    assert right[..., 2].mean() > 150 and right[..., 0].mean() < 50  # RGB: blue
    assert rec["cam/frame"].shape == (6, 94, 168) and rec["cam/frame_rate"] > 0
    cam.run(rec)
    cam.run(rec)
    cam.run(rec)  # past the end of the file: the loop is told to stop
    assert rec["stop"] is True and rec["cam/left"] is None
    cam.shutdown()


# --- the command line ---------------------------------------------------------------------------------------


def test_drive_cli_on_the_simulator(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hmt_core.drive", "sim.laps=1", "sim.frame_rate=5", "mode=autonomous",
                        "pilot=expert"], check=False, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "laps 1, cones moved 0, off-track events 0" in r.stdout and "p99" in r.stdout


def test_drive_cli_errors_are_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hmt_core.drive", "platform=car", "mode=manual",
                        f"deploy.camera.device={tmp_path / 'missing.avi'}"],
                       check=False, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "cannot open camera" in r.stderr
    r = subprocess.run([sys.executable, "-m", "hmt_core.drive", "pilot=/no/such/checkpoints"],
                       check=False, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "pilot must be" in r.stderr


def test_drive_cli_on_the_car_records_from_the_zed_and_the_board(tmp_path):
    video = tmp_path / "zed.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 15, (1344, 376))
    rng = np.random.default_rng(0)
    for _ in range(20):
        w.write(rng.integers(0, 255, (376, 1344, 3), dtype=np.uint8))
    w.release()
    b = Board(rc=(1733, 1650), aux=2000)  # the mode switch engaged: recording is requested
    try:
        r = subprocess.run([sys.executable, "-m", "hmt_core.drive", "platform=car", "mode=recording",
                            f"deploy.camera.device={video}", f"deploy.arduino.port={b.port}",
                            f"out_dir={tmp_path / 'logs'}", "deploy.rate_hz=30", "deploy.direction=cw"],
                           check=False, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    finally:
        b.close()
    assert r.returncode == 0, r.stderr
    got = b.lines()
    assert got[0].startswith("CMD manual") or got[0] == "MODE recording"
    assert "MODE recording" in got and got[-1] == "MODE manual" and not any(g.startswith("CMD autonomous") for g in got)
    (log,) = list((tmp_path / "logs").iterdir())
    with LapReader(log) as lap:
        assert len(lap) == 20 and lap.direction == "cw" and lap.calibration == CAL
        pwm = lap.array("steering_pwm")
        assert (pwm == 1733).sum() >= 15
        assert set(lap.array("throttle_pwm")[pwm == 1733]) == {1650}
        assert set(lap.array("zone")) == {-1}


def test_pilot_keeps_the_checkpoints_low_pass_unless_told(tmp_path):
    from hmt_core.models.builder import build_model
    from hmt_core.models.checkpoint import save_checkpoint
    from hmt_core.drive import load_pilot
    from hmt_core.tasks import get_tasks

    names = ["mcn", *[t.servant for t in get_tasks()]]
    for n in names:
        m = build_model(n, input_shape=(6, 47, 84))
        if m.role == "servant":
            m.smoothing = m.cfg["smoothing"] = 0.4
        save_checkpoint(m, tmp_path / f"{n}.safetensors")
    assert {s.smoothing for s in load_pilot(tmp_path).servants.values()} == {0.4}
    assert {s.smoothing for s in load_pilot(tmp_path, smoothing=0).servants.values()} == {0.0}
    single = load_pilot(tmp_path / "srn_zone1.safetensors", smoothing=0.25)
    assert [s.smoothing for s in single.inner.servants.values()] == [0.25]
    with pytest.raises(ConfigError, match="smoothing"):
        load_pilot(tmp_path, smoothing=1.5)
    assert load_pilot(tmp_path).handover == 0 and load_pilot(tmp_path, handover=6).handover == 6
    r = subprocess.run([sys.executable, "-m", "hmt_core.drive", f"pilot={tmp_path}", "smoothing=2"],
                       check=False, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "smoothing" in r.stderr

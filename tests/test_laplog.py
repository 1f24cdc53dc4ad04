"""hmt-lap recorder, reader and repair, on real HDF5 files (and real SIGKILLs)."""
from __future__ import annotations

import hashlib

import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from hmt_core.data.calibration import PwmCalibration
from hmt_core.errors import LapLogError
from hmt_core.data.laplog import LapReader, LapRecorder, check_and_repair, mask_tasks, option_mask

SMALL = (24, 32, 3)
META = {"direction": "cw", "track": "five_zone", "vehicle": "xmaxx", "camera": "zed"}
CAL = PwmCalibration(1000.0, 1500.0, 2000.0)


def frame(i: int, side: int, shape=SMALL) -> np.ndarray:
    """A frame whose every pixel depends on its index and side, so any mix-up is visible."""
    base = np.arange(int(np.prod(shape)), dtype=np.int64).reshape(shape)
    return ((base + i * 31 + side * 101) % 251).astype(np.uint8)


def record(path, n: int, shape=SMALL, **kw) -> Path:
    with LapRecorder(path, **{**META, **kw}, calibration=CAL, frame_shape=shape) as rec:
        for i in range(n):
            rec.append(frame(i, 0, shape), frame(i, 1, shape), 1000 + i, 1500 + i % 7, 30.0, i / 30.0,
                       zone=i % 5 + 1)
    return Path(path)


def check_frames(lap: LapReader, shape=SMALL) -> None:
    """Every frame of the lap is exactly the one `record` / the child wrote at that index."""
    steer = lap.array("steering_pwm")
    assert np.array_equal(steer, 1000 + np.arange(len(lap)))
    for i, f in enumerate(lap):
        assert np.array_equal(f["left"], frame(i, 0, shape)), i
        assert np.array_equal(f["right"], frame(i, 1, shape)), i
        assert (f["steering_pwm"], f["throttle_pwm"], f["zone"]) == (1000 + i, 1500 + i % 7, i % 5 + 1)
        assert f["timestamp"] == i / 30.0 and f["frame_rate"] == 30.0


# --- recorder and reader ---------------------------------------------------------------------------
def test_round_trip(tmp_path):
    p = record(tmp_path / "lap.h5", 20)
    with LapReader(p) as lap:
        assert len(lap) == 20 and lap.writer_state == "clean" and lap.frame_shape == SMALL
        assert lap.attrs["format"] == "hmt-lap" and lap.attrs["version"] == 3
        assert {k: lap.attrs[k] for k in META} == META
        assert np.array_equal(lap.array("options"), 1 << lap.array("zone").astype(np.int64))  # no options given: the zone
        assert lap.calibration == CAL and "created_utc" in lap.attrs
        check_frames(lap)
        assert lap[-1]["zone"] == lap[19]["zone"]
        with pytest.raises(IndexError):
            lap[20]
        assert lap.array("zone").dtype == np.int8 and lap.array("timestamp").dtype == np.float64
    with h5py.File(p, "r") as f:  # a plain HDF5 reader sees a normal file with the spec's layout
        assert f["left"].chunks == (1, *SMALL) and f["left"].compression == "lzf"
        assert f["steering_pwm"].dtype == np.uint16 and int(f["committed"][()]) == 20


def test_option_sets_round_trip_and_a_version_1_log_reads_as_single_option_frames(tmp_path):
    p = tmp_path / "lap.h5"
    with LapRecorder(p, **META, calibration=CAL, frame_shape=SMALL) as rec:
        for i in range(6):
            rec.append(frame(i, 0), frame(i, 1), 1500, 1500, 30.0, i / 30.0, zone=1, options=option_mask([1, 2]) if i > 2 else None)
        with pytest.raises(LapLogError, match=r"frame 6: options must be a task bitmask in \[0, 2\*\*32\), got -1"):
            rec.append(frame(6, 0), frame(6, 1), 1500, 1500, 30.0, 0.2, zone=1, options=-1)
    with LapReader(p) as lap:
        assert [mask_tasks(m) for m in lap.array("options")] == [[1]] * 3 + [[1, 2]] * 3
        assert lap[4]["options"] == 0b110
    with h5py.File(p, "r+") as f:  # what a version 1 recorder wrote: no options dataset
        del f["options"]
        f.attrs["version"] = 1
    before = hashlib.sha256(p.read_bytes()).hexdigest()
    with LapReader(p) as lap:
        assert lap.version == 1 and [mask_tasks(m) for m in lap.array("options")] == [[1]] * 6
    assert hashlib.sha256(p.read_bytes()).hexdigest() == before  # read-only


def test_expert_steering_round_trips_and_an_older_log_reads_it_as_not_known(tmp_path):
    p = tmp_path / "lap.h5"
    with LapRecorder(p, **META, calibration=CAL, frame_shape=SMALL) as rec:
        for i in range(5):
            rec.append(frame(i, 0), frame(i, 1), 1500, 1500, 30.0, i / 30.0, zone=1,
                       expert_steering=None if i == 0 else 25.0 * (i - 2))
        with pytest.raises(LapLogError, match=r"frame 5: expert_steering must be within \[-100, 100\] or None, got 101"):
            rec.append(frame(5, 0), frame(5, 1), 1500, 1500, 30.0, 0.2, zone=1, expert_steering=101)
    with LapReader(p) as lap:
        e = lap.array("expert_steering")
        assert e.dtype == np.float32 and np.isnan(e[0]) and list(e[1:]) == [-25.0, 0.0, 25.0, 50.0]
        assert lap[3]["expert_steering"] == 25.0
    with h5py.File(p, "r+") as f:  # what a version 2 recorder wrote: no expert_steering dataset
        del f["expert_steering"]
        f.attrs["version"] = 2
    with LapReader(p) as lap:
        assert lap.version == 2 and len(lap) == 5 and np.isnan(lap.array("expert_steering")).all()


def test_full_size_frames(tmp_path):
    shape = (376, 672, 3)
    p = record(tmp_path / "lap.h5", 3, shape=shape)
    with LapReader(p) as lap:
        check_frames(lap, shape)


def test_refuses_to_overwrite(tmp_path):
    p = tmp_path / "lap.h5"
    p.write_bytes(b"recorded before")
    with pytest.raises(LapLogError, match="refusing to overwrite"):
        LapRecorder(p, **META, calibration=CAL)
    assert p.read_bytes() == b"recorded before"
    assert sorted(os.listdir(tmp_path)) == ["lap.h5"]  # no temporary file left behind


def test_bad_appends(tmp_path):
    rec = LapRecorder(tmp_path / "lap.h5", **META, calibration=CAL, frame_shape=SMALL)
    with pytest.raises(LapLogError, match="expected uint8"):
        rec.append(np.zeros((10, 10, 3), np.uint8), frame(0, 1), 1500, 1500, 30.0, 0.0)
    with pytest.raises(LapLogError, match="steering_pwm"):
        rec.append(frame(0, 0), frame(0, 1), 70000, 1500, 30.0, 0.0)
    with pytest.raises(LapLogError, match="zone"):
        rec.append(frame(0, 0), frame(0, 1), 1500, 1500, 30.0, 0.0, zone=200)
    rec.append(frame(0, 0), frame(0, 1), 1000, 1500, 30.0, 0.0, zone=1)
    rec.close()
    rec.close()
    with pytest.raises(LapLogError, match="after close"):
        rec.append(frame(1, 0), frame(1, 1), 1500, 1500, 30.0, 0.0)
    with pytest.raises(LapLogError, match="direction"):
        LapRecorder(tmp_path / "x.h5", **{**META, "direction": "up"}, calibration=CAL)
    with LapReader(tmp_path / "lap.h5") as lap:
        assert len(lap) == 1


def test_flush_every_half_second_and_live_reading(tmp_path):
    """Frames at 30 fps: a commit at least every 0.5 s of timestamps; a reader during recording sees
    exactly the committed frames and knows the file is live."""
    p = tmp_path / "lap.h5"
    rec = LapRecorder(p, **META, calibration=CAL, frame_shape=SMALL, flush_seconds=0.5)
    lag = []
    for i in range(40):
        rec.append(frame(i, 0), frame(i, 1), 1000 + i, 1500 + i % 7, 30.0, i / 30.0, zone=i % 5 + 1)
        lag.append(rec.n_frames - rec.n_committed)
        assert rec.n_frames == i + 1
    assert max(lag) <= 15 and rec.n_committed >= 31  # never more than 0.5 s (15 frames) uncommitted
    with LapReader(p) as live:
        assert live.writer_state == "live" and len(live) == rec.n_committed
        check_frames(live)
    with pytest.raises(LapLogError, match="still writing"):
        check_and_repair(p)
    rec.close()
    with LapReader(p) as lap:
        assert lap.writer_state == "clean" and len(lap) == 40


# --- SIGKILL ---------------------------------------------------------------------------------------
CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    from hmt_core.data.calibration import PwmCalibration
    from hmt_core.data.laplog import LapRecorder
    path, h, w, n, hang = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5] == "1"
    base = np.arange(h * w * 3, dtype=np.int64).reshape(h, w, 3)
    def frame(i, side):
        return ((base + i * 31 + side * 101) % 251).astype(np.uint8)
    print("start", flush=True)
    rec = LapRecorder(path, direction="cw", track="five_zone", vehicle="xmaxx", camera="zed",
                      calibration=PwmCalibration(1000.0, 1500.0, 2000.0), frame_shape=(h, w, 3))
    print("open", flush=True)
    for i in range(n):
        rec.append(frame(i, 0), frame(i, 1), 1000 + i, 1500 + i % 7, 30.0, i / 30.0, zone=i % 5 + 1)
        print("c", i + 1, rec.n_committed, flush=True)
    if hang:
        print("hang", flush=True)
        time.sleep(60)
    rec.close()
    print("closed", flush=True)
""")


def _child(tmp_path: Path, path: Path, shape, n: int, hang: bool = False) -> subprocess.Popen:
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    return subprocess.Popen([sys.executable, str(script), str(path), str(shape[0]), str(shape[1]), str(n),
                             "1" if hang else "0"], stdout=subprocess.PIPE, text=True, bufsize=1)


def _parse(line: str, state: dict) -> None:
    if not line.endswith("\n"):  # half a line written as the process died
        return
    if line.startswith("open"):
        state["opened"] = True
    elif line.startswith("c "):
        _, a, c = line.split()
        state["appended"], state["committed"] = int(a), int(c)


def kill_and_check(tmp_path: Path, trial: int, stop_at: int, shape=SMALL, n: int = 120) -> str:
    """Start a recorder, SIGKILL it once it reports `stop_at` frames (-2: right after start, -1: right
    after the file was created, n: during close) plus a random few ms, then check every frame."""
    rng = random.Random(trial)
    path = tmp_path / f"kill{trial}.h5"
    proc = _child(tmp_path, path, shape, n)
    state = {"opened": False, "appended": 0, "committed": 0}
    for line in proc.stdout:
        _parse(line, state)
        if (stop_at == -2 and line.startswith("start")) or (stop_at == -1 and state["opened"]) \
                or (stop_at >= 0 and state["appended"] >= stop_at) or line.startswith("closed"):
            break
    time.sleep(rng.random() * 0.015)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    for line in proc.stdout:
        _parse(line, state)
    proc.stdout.close()
    if not path.exists():
        assert not state["opened"], "the recorder was constructed, so its file must exist"
        return "no file"
    with LapReader(path) as lap:  # opens without any repair
        n_read, writer = len(lap), lap.writer_state
        assert state["committed"] <= n_read <= max(state["appended"], 0) + 1
        check_frames(lap, shape)
    got, repaired = check_and_repair(path)
    assert got == n_read and repaired == (writer == "crashed")
    with LapReader(path) as lap:
        assert lap.writer_state == "clean" and len(lap) == n_read
        check_frames(lap, shape)
    with h5py.File(path, "r") as f:  # and any HDF5 tool reads the repaired file
        assert f["left"].shape[0] == n_read
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")], "no temporary files left"
    return writer


# kill points spread over the recorder's life: construction, first frames, around flushes (a flush
# every 15 frames), mid-lap, the last frame, and close; each with its own random delay
KILL_POINTS = [-2, -1, 0, 1, 14, 15, 16, 44, 45, 77, 119, 120]


@pytest.mark.parametrize("trial", range(len(KILL_POINTS)))
def test_sigkill_at_random_moments(tmp_path, trial):
    kill_and_check(tmp_path, trial, KILL_POINTS[trial])


@pytest.mark.parametrize("stop_at", [7, 31])
def test_sigkill_full_size_frames(tmp_path, stop_at):
    kill_and_check(tmp_path, 100 + stop_at, stop_at, shape=(376, 672, 3), n=40)


@pytest.mark.slow
def test_sigkill_many_trials(tmp_path):
    rng = random.Random(7)
    for trial in range(100):
        kill_and_check(tmp_path, 1000 + trial, rng.randint(-2, 121))


def _crashed_lap(tmp_path: Path, n: int = 40, while_alive=None) -> tuple[Path, int]:
    """A lap whose writer was SIGKILLed while idle after `n` appends (some of them uncommitted);
    `while_alive(path, committed)` runs before the kill, while the recorder process still lives."""
    path = tmp_path / "crashed.h5"
    proc = _child(tmp_path, path, SMALL, n, hang=True)
    state = {"opened": False, "appended": 0, "committed": 0}
    for line in proc.stdout:
        _parse(line, state)
        if line.startswith("hang"):
            break
    if while_alive is not None:
        try:
            while_alive(path, state["committed"])
        finally:
            proc.send_signal(signal.SIGKILL)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    proc.stdout.close()
    assert state["appended"] == n and 0 < state["committed"] < n
    return path, state["committed"]


def _live_checks(path: Path, committed: int) -> None:
    """Another process is recording `path`: readers see its committed frames, repair refuses."""
    with LapReader(path) as lap:
        assert lap.writer_state == "live" and len(lap) == committed
        check_frames(lap)
    with h5py.File(path, "r", swmr=True) as f:  # HDF5's own SWMR reader works alongside
        assert f["left"].shape[0] >= committed
    with pytest.raises(LapLogError, match="still writing"):
        check_and_repair(path)


def test_crashed_file_reads_and_repairs(tmp_path):
    path, committed = _crashed_lap(tmp_path, while_alive=_live_checks)
    with pytest.raises(OSError, match="already open for write"):  # plain HDF5 refuses the crashed file
        h5py.File(path, "r")
    with LapReader(path) as lap:
        assert lap.writer_state == "crashed"
        n = len(lap)
        check_frames(lap)
    assert n == committed  # the last commit the writer reported before it died; the rest was pending
    assert check_and_repair(path, keep_original=True) == (n, True)
    assert (tmp_path / "crashed.h5.crashed").exists()
    assert check_and_repair(path) == (n, False)
    with h5py.File(path, "r") as f:
        assert all(f[k].shape[0] == n for k in ("left", "right", "zone", "timestamp"))


def test_a_crashed_lap_open_twice_in_one_process_reads_as_crashed_both_times(tmp_path):
    """HDF5 hands a second open of a file this process has open the same file (no refusal): the state
    comes from the superblock's flags, not from whether the open succeeded (the lap browser's threads)."""
    path, committed = _crashed_lap(tmp_path)
    with LapReader(path) as first:
        with LapReader(path) as second:
            assert first.writer_state == second.writer_state == "crashed"
            assert len(first) == len(second) == committed
    good = record(tmp_path / "good.h5", 5)
    with LapReader(good) as a, LapReader(good) as b:
        assert a.writer_state == b.writer_state == "clean"


def test_check_cli(tmp_path):
    crashed, n = _crashed_lap(tmp_path)
    good = record(tmp_path / "good.h5", 5)
    bad = tmp_path / "bad.h5"
    bad.write_text("not a lap")
    cmd = [sys.executable, "-m", "hmt_core.laplog", "check"]  # files=[...] below
    r = subprocess.run([*cmd, f"files=[{good},{crashed}]"], check=False, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [f"{good}: 5 frames, ok", f"{crashed}: {n} frames, writer had died: repaired"]
    r = subprocess.run([*cmd, f"files=[{bad},{good}]"], check=False, capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"error: {bad}: not an HDF5 file (no HDF5 signature)"]
    assert r.stdout.splitlines() == [f"{good}: 5 frames, ok"]


# --- bad input: each its own one-line error ----------------------------------------------------
def _edit(path: Path, fn) -> None:
    with h5py.File(path, "r+") as f:
        fn(f)


def _replace(name, data):
    def fn(f):
        del f[name]
        f[name] = data
    return fn


def _resize(name, n):
    def fn(f):
        f[name].resize(n, axis=0)
    return fn


def _set_attr(key, value):
    def fn(f):
        if value is None:
            del f.attrs[key]
        else:
            f.attrs[key] = value
    return fn


BAD = {
    "missing": (None, "no such file"),
    "empty": ("empty", "empty file (0 bytes)"),
    "not hdf5": ("text", "not an HDF5 file"),
    "truncated": ("truncate", "truncated: "),
    "no format": (_set_attr("format", None), "missing root attribute 'format'"),
    "wrong format": (_set_attr("format", "hmt-frames"), "wrong format 'hmt-frames', expected 'hmt-lap'"),
    "wrong version": (_set_attr("version", 4), "unsupported hmt-lap version 4"),
    "no direction": (_set_attr("direction", None), "missing root attribute 'direction'"),
    "bad direction": (_set_attr("direction", "sideways"), "direction must be 'cw' or 'ccw'"),
    "bad calibration": (_set_attr("pwm_calibration", "{nope"), "root attribute 'pwm_calibration'"),
    "missing dataset": (lambda f: f.__delitem__("zone"), "missing dataset 'zone'"),
    "group not dataset": (lambda f: (f.__delitem__("zone"), f.create_group("zone")), "'zone' is a group"),
    "wrong dtype": (_replace("zone", np.zeros(10, np.int16)), "dataset 'zone' has dtype int16, expected int8"),
    "wrong frame dtype": (_replace("left", np.zeros((10, *SMALL), np.float32)), "dataset 'left' has dtype float32"),
    "wrong shape": (_replace("left", np.zeros((10, 24, 32), np.uint8)), "dataset 'left' has shape (10, 24, 32)"),
    "not rgb": (_replace("left", np.zeros((10, 24, 32, 4), np.uint8)), "dataset 'left' has shape (10, 24, 32, 4)"),
    "right differs": (_replace("right", np.zeros((10, 24, 30, 3), np.uint8)), "dataset 'right' has shape"),
    "scalar 2-D": (_replace("timestamp", np.zeros((10, 2))), "dataset 'timestamp' has shape (10, 2)"),
    "lengths disagree": (_resize("steering_pwm", 9), "dataset lengths disagree: left=10, right=10, steering_pwm=9"),
    "bad committed": (_replace("committed", np.zeros(2, np.int64)), "dataset 'committed' must be a scalar"),
}


def _make_bad(tmp_path: Path, case: str) -> Path:
    how, _ = BAD[case]
    path = tmp_path / f"{case.replace(' ', '_')}.h5"
    if how is None:
        return path
    if how == "empty":
        path.write_bytes(b"")
    elif how == "text":
        path.write_text("timestamp,steering\n0.0,1500\n")
    else:
        record(path, 10)
        if how == "truncate":
            data = path.read_bytes()
            path.write_bytes(data[: len(data) // 2])
        else:
            _edit(path, how)
    return path


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_has_its_own_error(tmp_path, case):
    path = _make_bad(tmp_path, case)
    with pytest.raises(LapLogError) as e:
        LapReader(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and BAD[case][1] in msg and "\n" not in msg, msg


def test_bad_input_messages_are_distinct(tmp_path):
    messages = {}
    for case in BAD:
        path = _make_bad(tmp_path, case)
        with pytest.raises(LapLogError) as e:
            LapReader(path)
        messages[case] = e.value.message
    assert len(set(messages.values())) == len(BAD), messages


def test_crashed_and_truncated_fails_fast(tmp_path):
    """A crashed file that then lost its tail is an error at once, not HDF5's minutes of retries."""
    path, _ = _crashed_lap(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    t = time.perf_counter()
    with pytest.raises(LapLogError) as e:
        with LapReader(path) as lap:
            for _ in lap:
                pass
    assert str(e.value).startswith(f"{path}: ") and "\n" not in str(e.value)
    assert time.perf_counter() - t < 60  # not HDF5's minutes of metadata retries (a hang guard, not a timing)

"""The editor (hmt-lap -> hmt-frames) and the hmt-frames writer/reader, on real recorded laps."""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from hmt_core.data.calibration import PwmCalibration
from hmt_core.data.editor import ZoneSpec, output_name, process_folder, process_lap, zone_table
from hmt_core.errors import ConfigError, HmtError, LapLogError
from hmt_core.data.frames import FramesFile, FramesWriter, write_frames
from hmt_core.data.laplog import LapRecorder
from hmt_core.data.preprocess import stereo_to_input

N = 30
SHAPE = (376, 672, 3)
CAL = PwmCalibration(1000.0, 1500.0, 2000.0)
# steering pulses: the calibration's end points, halfway points, centre, and two beyond the ends
PWM = [1000, 1250, 1500, 1750, 2000, 900, 2100] + [1500 + 10 * k for k in range(N - 7)]
ZONES = [1] * 10 + [2] * 8 + [3] * 12


def frame(i: int, side: int) -> np.ndarray:
    """A deterministic camera frame with structure at several scales (so resizing is exercised)."""
    yy, xx = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    f = np.empty(SHAPE, np.uint8)
    f[..., 0] = (xx + 3 * i) % 256
    f[..., 1] = (yy * 2 + 5 * side) % 256
    f[..., 2] = ((xx // 8 + yy // 8 + i) % 2) * 200
    return f


def record_lap(path, direction="cw", zones=ZONES, pwm=PWM, vehicle="xmaxx") -> Path:
    with LapRecorder(path, direction=direction, track="five_zone", vehicle=vehicle, camera="zed",
                     calibration=CAL, frame_shape=SHAPE) as rec:
        for i in range(len(zones)):
            rec.append(frame(i, 0), frame(i, 1), pwm[i], 1600, 15.0, 100.0 + i / 15.0, zone=zones[i])
    return Path(path)


def sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def laps(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("laps")
    record_lap(d / "five_zone_cw_lap00.h5", "cw")
    record_lap(d / "five_zone_ccw_lap00.h5", "ccw")
    return d


# --- round trip ------------------------------------------------------------------------------------
def test_round_trip(laps, tmp_path):
    src = laps / "five_zone_cw_lap00.h5"
    before = sha(src), os.stat(src).st_mtime_ns
    s = process_lap(src, tmp_path, progress=False)
    assert (sha(src), os.stat(src).st_mtime_ns) == before  # the input is never touched
    out = tmp_path / "five_zone_cw_lap00.frames.h5"
    assert s["output"] == str(out) and s["frames"] == N and s["direction"] == "cw"
    assert s["zones"] == {1: 10, 2: 8, 3: 12} and s["steering_out_of_range"] == 2 and not s["reused"]
    with FramesFile(out) as f:
        assert f.x.shape == (N, 6, 94, 168) and f.x.dtype == np.uint8 and len(f) == N
        assert f.x.chunks == (1, 6, 94, 168)
        for i in (0, 13, N - 1):
            assert np.array_equal(f.x[i], stereo_to_input(frame(i, 0), frame(i, 1)))
        assert f.steering.dtype == np.float32 and np.all(np.abs(f.steering) <= 100)
        assert f.steering[:7].tolist() == [-100, -50, 0, 50, 100, -100, 100]
        assert np.allclose(f.steering[7:], [2 * k for k in range(N - 7)])
        assert f.zone.dtype == np.int8 and f.zone.tolist() == ZONES
        assert f.throttle_pwm.tolist() == [1600] * N and np.all(f.frame_rate == 15.0)
        assert np.allclose(f.timestamp, 100.0 + np.arange(N) / 15.0)
        a = f.attrs
        assert a["format"] == "hmt-frames" and a["version"] == 3 and f.direction == "cw"
        assert np.array_equal(f.options, 1 << f.zone.astype(np.int64))  # the log's options: the zone alone
        assert a["source_format"] == "hmt-lap" and a["track"] == "five_zone" and a["vehicle"] == "xmaxx"
        assert a["pwm_calibration"] == CAL.to_json() and "created_utc" in a
        assert a["source_file"] == src.name and a["zone_source"] == "log" and a["steering_out_of_range"] == 2
    assert [p for p in os.listdir(tmp_path) if p.startswith(".")] == []


def test_calibration_override(laps, tmp_path):
    src = laps / "five_zone_cw_lap00.h5"
    cal = {"left_us": 1100, "center_us": 1500, "right_us": 1900}
    s = process_lap(src, tmp_path, calibration=cal, progress=False)
    with FramesFile(s["output"]) as f:
        expected = PwmCalibration(1100, 1500, 1900).to_steering(PWM).astype(np.float32)
        assert np.array_equal(f.steering, expected)
        assert f.steering[1] == pytest.approx(-62.5) and f.steering[0] == -100  # 1000 us is beyond 1100
    # out of range: 1000, 2000, 900, 2100 (all beyond 1100..1900), and no others
    assert s["steering_out_of_range"] == 4 and s["calibration"] == {k: float(v) for k, v in cal.items()}
    per_vehicle = {"xmaxx": cal, "other_car": {"left_us": 1, "center_us": 2, "right_us": 3}}
    s2 = process_lap(src, tmp_path / "v.h5", calibration=per_vehicle, progress=False)
    assert s2["steering_out_of_range"] == 4
    s3 = process_lap(src, tmp_path / "w.h5", calibration={"other_car": cal}, progress=False)
    assert s3["steering_out_of_range"] == 2  # xmaxx not listed: the lap's own calibration
    with pytest.raises(ConfigError, match="calibration"):
        process_lap(src, tmp_path / "bad.h5", calibration={"left_us": 1100, "center_us": 1500}, progress=False)
    with pytest.raises(ConfigError, match="centre"):
        process_lap(src, tmp_path / "bad.h5", calibration={"left_us": 1500, "center_us": 1500, "right_us": 1900},
                    progress=False)
    assert not (tmp_path / "bad.h5").exists()


# --- zones -----------------------------------------------------------------------------------------
def test_zone_spec(laps, tmp_path):
    spec = tmp_path / "zones.yaml"
    spec.write_text(
        "format: hmt-zones\nversion: 1\nlaps:\n"
        "  five_zone_cw_lap00:\n"
        "    - {start: 0, end: 5, zone: 4}\n"
        "    - [20, null, 5]\n"
        "  five_zone_ccw_lap00.h5:\n"
        "    - {start: 0, zone: 2}\n")
    out = tmp_path / "out"
    ss = {Path(s["source"]).name: s for s in process_folder(laps, out, zone_spec=spec, progress=False)}
    cw, ccw = ss["five_zone_cw_lap00.h5"], ss["five_zone_ccw_lap00.h5"]
    assert cw["zone_source"] == "log+spec" and ccw["zone_source"] == "spec"
    with FramesFile(cw["output"]) as f:
        assert f.zone.tolist() == [4] * 5 + [1] * 5 + [2] * 8 + [3] * 2 + [5] * 10
    with FramesFile(ccw["output"]) as f:
        assert f.zone.tolist() == [2] * N
    table = zone_table(ss.values())
    assert "| 2 | 8 | 30 | 38 |" in table and "| 4 | 5 | 0 | 5 |" in table and "| all | 30 | 30 | 60 |" in table


def test_zone_spec_option_sets(laps, tmp_path):
    """Version 2 ranges may give the frames' option set; a range without one leaves its zone alone."""
    spec = tmp_path / "zones.yaml"
    spec.write_text("format: hmt-zones\nversion: 2\nlaps:\n  five_zone_cw_lap00:\n"
                    "    - {start: 0, end: 5, zone: 4, options: [4, 2]}\n    - {start: 5, end: 8, zone: 1}\n")
    s = process_lap(laps / "five_zone_cw_lap00.h5", tmp_path, zone_spec=spec, progress=False)
    with FramesFile(s["output"]) as f:
        assert f.options[:5].tolist() == [0b10100] * 5 and f.options[5:8].tolist() == [0b10] * 3
        assert np.array_equal(f.options[8:], 1 << f.zone[8:].astype(np.int64))
    for body, message in (("{start: 0, end: 5, zone: 4, options: [2]}", "must hold the range's zone 4"),
                          ("{start: 0, end: 5, zone: 4, options: [4, 40]}", "task ids in \\[1, 31\\]")):
        bad = tmp_path / "bad.yaml"
        bad.write_text(f"laps:\n  five_zone_cw_lap00:\n    - {body}\n")
        with pytest.raises(ConfigError, match=message):
            process_lap(laps / "five_zone_cw_lap00.h5", tmp_path / "x.h5", zone_spec=bad, progress=False)


@pytest.mark.parametrize("body, message", [
    ("laps:\n  a:\n    - {start: 0, end: 10, zone: 1}\n    - {start: 5, end: 12, zone: 2}\n", "overlap"),
    ("laps:\n  a:\n    - {start: 10, end: 5, zone: 1}\n", "need 0 <= start < end"),
    ("laps:\n  a:\n    - {start: 0, end: 5, zone: 0}\n", "zone must be a task id"),
    ("laps:\n  a:\n    - {begin: 0, zone: 1}\n", "a range is"),
    ("format: other\nlaps: {}\n", "format is 'other'"),
    ("laps: [1, 2]\n", "'laps' must map"),
    ("laps:\n  a: [\n", "not valid YAML"),
])
def test_bad_zone_spec(tmp_path, body, message):
    spec = tmp_path / "zones.yaml"
    spec.write_text(body)
    with pytest.raises(ConfigError, match=message) as e:
        ZoneSpec.load(spec)
    assert str(e.value).startswith(f"{spec}: ")


def test_zone_spec_past_the_lap(laps, tmp_path):
    spec = {"laps": {"five_zone_cw_lap00": [[0, 31, 1]]}}
    with pytest.raises(ConfigError, match="past the lap's 30 frames"):
        process_lap(laps / "five_zone_cw_lap00.h5", tmp_path, zone_spec=spec, progress=False)
    assert os.listdir(tmp_path) == []


def test_unlabelled_frames_refused(tmp_path):
    src = record_lap(tmp_path / "raw.h5", zones=[1] * 12 + [-1] * 6 + [2] * 12)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(LapLogError, match="6 of 30 frames are unlabelled .*first at frame 12") as e:
        process_lap(src, out, progress=False)
    assert str(e.value).startswith(f"{src}: ")
    assert os.listdir(out) == []  # nothing written, not even a temporary file
    s = process_lap(src, out, allow_unlabelled=True, progress=False)
    assert s["unlabelled"] == 6 and s["zones"][-1] == 6
    # a zone spec that labels the gap makes the lap acceptable
    s = process_lap(src, out / "fixed.h5", zone_spec={"laps": {"raw": [[12, 18, 5]]}}, progress=False)
    assert s["unlabelled"] == 0 and s["zones"] == {1: 12, 2: 12, 5: 6}
    # a folder with one unlabelled lap fails before writing any output
    with pytest.raises(LapLogError, match="unlabelled"):
        process_folder(tmp_path / "raw.h5", tmp_path / "out2", progress=False)
    assert not (tmp_path / "out2").exists()


# --- atomicity, overwriting, reuse -----------------------------------------------------------------
def test_frames_writer_is_atomic(tmp_path):
    dst = tmp_path / "lap.frames.h5"
    x = np.zeros((4, 6, 94, 168), np.uint8)
    w = FramesWriter(dst, attrs={"direction": "cw"})
    w.append(x, np.zeros(4), np.ones(4), np.full(4, 1500), np.full(4, 15.0), np.arange(4.0))
    hidden = [p for p in os.listdir(tmp_path) if p.startswith(".")]
    assert not dst.exists() and len(hidden) == 1 and hidden[0].endswith(".tmp")
    w.commit()
    assert dst.exists() and os.listdir(tmp_path) == [dst.name]
    with FramesFile(dst) as f:
        assert len(f) == 4
    # an exception inside the with-block publishes nothing
    with pytest.raises(RuntimeError), FramesWriter(tmp_path / "b.frames.h5", attrs={"direction": "ccw"}) as w2:
        w2.append(x[0], 0.0, 1, 1500, 15.0, 0.0)
        raise RuntimeError("crash while editing")
    assert os.listdir(tmp_path) == [dst.name]
    # refuse to overwrite unless asked
    before = sha(dst)
    with pytest.raises(LapLogError, match="refusing to overwrite"):
        FramesWriter(dst, attrs={"direction": "cw"})
    assert sha(dst) == before
    write_frames(dst, x=x[:2], steering=[1, 2], zone=[1, 1], attrs={"direction": "cw"}, overwrite=True)
    with FramesFile(dst) as f:
        assert len(f) == 2 and f.steering.tolist() == [1, 2]
    with pytest.raises(LapLogError, match="within"):
        write_frames(tmp_path / "c.h5", x=x[:1], steering=[101], zone=[1], attrs={"direction": "cw"})
    assert os.listdir(tmp_path) == [dst.name]


def test_folder_rerun_reuses_outputs(laps, tmp_path):
    hashes = {p.name: sha(p) for p in laps.iterdir()}
    first = process_folder(laps, tmp_path / "out", progress=False)
    assert [s["reused"] for s in first] == [False, False]
    stamps = {p.name: os.stat(p).st_mtime_ns for p in (tmp_path / "out").iterdir()}
    again = process_folder(laps, tmp_path / "out", progress=False)
    assert [s["reused"] for s in again] == [True, True]
    assert [s["zones"] for s in again] == [s["zones"] for s in first]
    assert {p.name: os.stat(p).st_mtime_ns for p in (tmp_path / "out").iterdir()} == stamps
    cal = {"left_us": 1100, "center_us": 1500, "right_us": 1900}
    with pytest.raises(HmtError, match="other settings; refusing to overwrite"):
        process_folder(laps, tmp_path / "out", calibration=cal, progress=False)
    redone = process_folder(laps, tmp_path / "out", calibration=cal, overwrite=True, progress=False)
    assert [s["steering_out_of_range"] for s in redone] == [4, 4] and not any(s["reused"] for s in redone)
    assert {p.name: sha(p) for p in laps.iterdir()} == hashes  # inputs untouched throughout
    with pytest.raises(HmtError, match="must not be the input folder"):
        process_folder(laps, laps, progress=False)
    with pytest.raises(HmtError, match="exists already"):
        process_lap(laps / "five_zone_cw_lap00.h5", tmp_path / "out", progress=False)


def test_output_name():
    assert output_name("a/b/cw_lap00.h5") == "cw_lap00.frames.h5"
    assert output_name("x.lap.hdf5") == "x.frames.h5"


# --- hmt-frames validation -------------------------------------------------------------------------
def _good_frames(path) -> Path:
    x = np.zeros((3, 6, 94, 168), np.uint8)
    return write_frames(path, x=x, steering=[0, 1, 2], zone=[1, 1, 2], attrs={"direction": "cw"})


@pytest.mark.parametrize("edit, message", [
    (lambda f: f.attrs.__setitem__("format", "hmt-lap"), "wrong format 'hmt-lap', expected 'hmt-frames'"),
    (lambda f: f.attrs.__setitem__("version", 7), "unsupported hmt-frames version 7"),
    (lambda f: f.attrs.__setitem__("direction", "up"), "direction must be"),
    (lambda f: f.__delitem__("steering"), "missing dataset 'steering'"),
    (lambda f: (f.__delitem__("zone"), f.create_dataset("zone", data=np.zeros(3, np.int32))),
     "dataset 'zone' has dtype int32"),
    (lambda f: (f.__delitem__("x"), f.create_dataset("x", data=np.zeros((3, 5, 94, 168), np.uint8))),
     "dataset 'x' has shape (3, 5, 94, 168)"),
    (lambda f: f["timestamp"].resize(2, axis=0), "dataset lengths disagree: x=3"),
    (lambda f: f["steering"].__setitem__(1, 250.0), "outside [-100, 100]"),
])
def test_bad_frames_file(tmp_path, edit, message):
    p = _good_frames(tmp_path / "f.frames.h5")
    with h5py.File(p, "r+") as f:
        edit(f)
    with pytest.raises(LapLogError) as e:
        FramesFile(p)
    assert str(e.value).startswith(f"{p}: ") and message in str(e.value)


def test_a_lap_log_is_not_a_frames_file(laps):
    with pytest.raises(LapLogError, match="raw lap log"):
        FramesFile(laps / "five_zone_cw_lap00.h5")


# --- command line ----------------------------------------------------------------------------------
def _edit_cli(*args, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hmt_core.edit", *args], check=False,
                          capture_output=True, text=True, cwd=cwd, timeout=120)


def test_cli_folder_and_bad_file(laps, tmp_path):
    r = _edit_cli(f"input={laps}", f"output={tmp_path / 'out'}", "progress=false", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "| zone | cw | ccw | total |" in r.stdout and "| 1 | 10 | 10 | 20 |" in r.stdout
    assert "| all | 30 | 30 | 60 |" in r.stdout and "laps: 1 cw, 1 ccw" in r.stdout
    assert sorted(os.listdir(tmp_path / "out")) == ["five_zone_ccw_lap00.frames.h5", "five_zone_cw_lap00.frames.h5"]
    assert sorted(os.listdir(tmp_path)) == ["out"]  # Hydra leaves no outputs/ folder or log file behind
    bad = tmp_path / "bad" / "lap.h5"
    bad.parent.mkdir()
    with open(bad, "wb") as fh:
        fh.write(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)  # an HDF5 signature and nothing else
    r = _edit_cli(f"input={bad.parent}", f"output={tmp_path / 'out2'}", cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {bad}: "), r.stderr
    assert not (tmp_path / "out2").exists()

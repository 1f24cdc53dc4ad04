"""Recording laps on the simulator into real hmt-lap files, the rerun rule, and the CLI's errors."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hmt_core.data.datasets import SegmentDataset, ServantDataset
from hmt_core.data.editor import process_folder
from hmt_core.data.frames import FramesFile, write_frames
from hmt_core.data.laplog import LapReader
from hmt_core.errors import HmtError
from hmt_core.drive.record import lap_file_name, record_laps

RATE = 5.0  # frames per second in these tests (the default is the camera's 15); fewer frames, same code


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("laps")
    rep = {}
    paths = record_laps(out, 1, seed=0, frame_rate=RATE, progress=False, report=rep)
    return out, paths, rep


def test_both_directions_record_valid_lap_logs_with_every_zone(recorded):
    out, paths, rep = recorded
    assert [p.name for p in paths] == [lap_file_name("five_zone", d, 0, False, 0) for d in ("cw", "ccw")]
    assert sorted(os.listdir(out)) == sorted(p.name for p in paths)  # no partial or temporary files left
    for p, direction in zip(paths, ("cw", "ccw")):
        with LapReader(p) as lap:
            assert lap.writer_state == "clean"
            assert lap.direction == direction and lap.attrs["track"] == "five_zone"
            assert lap.attrs["vehicle"] == "xmaxx" and lap.attrs["camera"] == "zed"
            n = len(lap)
            assert 100 < n < 300  # ~ a 32 s lap at 5 fps
            zone = lap.array("zone")
            assert set(np.unique(zone)) == {1, 2, 3, 4, 5}
            steer = lap.calibration.to_steering(lap.array("steering_pwm"))
            assert steer.min() < -30 and steer.max() > 30  # it turned both ways
            assert np.all(np.diff(lap.array("timestamp")) > 0)
            assert np.allclose(lap.array("frame_rate"), RATE)
            # the noise-free expert at every frame's pose: what the driver steered, without noise, drift and lag
            expert = lap.array("expert_steering")
            assert np.all(np.isfinite(expert)) and np.all(np.abs(expert) <= 100)
            gap = float(np.mean((steer - expert) ** 2))
            assert 0.5 < gap < 0.25 * float(np.var(expert)), gap
            f = lap[n // 2]
            assert f["left"].shape == (376, 672, 3) and f["left"].dtype == np.uint8
            assert not np.array_equal(f["left"], f["right"])
    for d in ("cw", "ccw"):
        r = rep["directions"][d]
        assert r["recorded"] == 1 and r["cones_moved"] == 0 and r["off_track_events"] == 0
    assert rep["frames_per_s"] > 0 and "p99" in rep["profile_report"]["cw"]


def test_the_editor_keeps_the_expert_steering_and_a_dataset_trains_on_it(recorded, tmp_path):
    _, paths, _ = recorded
    frames = [Path(r["output"]) for r in process_folder(paths, tmp_path / "frames", progress=False)]
    for lap, out in zip(paths, frames):
        with LapReader(lap) as r, FramesFile(out) as f:
            assert f.version == 3 and np.array_equal(f.expert_steering, r.array("expert_steering"))
    ds = ServantDataset(frames, None, 1, target="expert")
    with FramesFile(frames[0]) as f:
        n0 = len(f)
        assert float(ds[n0 // 2][1]) == float(f.expert_steering[n0 // 2]) != float(f.steering[n0 // 2])
    # frames without it (a car's recording; hmt-frames before version 3): one error naming the file
    car = write_frames(tmp_path / "car.frames.h5", x=np.zeros((3, 6, 8, 8), np.uint8), steering=np.zeros(3),
                       zone=np.ones(3), attrs={"direction": "cw"})
    with pytest.raises(HmtError, match=r"no expert_steering on 3 of 3 frames .*trainer.target=steering") as e:
        SegmentDataset([car], 1, 2, 4, target="expert")
    assert e.value.path == str(car)


def test_rerun_reuses_existing_laps_and_fills_in_missing_ones(recorded, tmp_path):
    out, paths, _ = recorded
    before = {p: p.stat().st_mtime_ns for p in paths}
    rep = {}
    again = record_laps(out, 1, seed=0, frame_rate=RATE, progress=False, report=rep)
    assert again == paths and {p: p.stat().st_mtime_ns for p in paths} == before
    assert all(r["recorded"] == 0 for r in rep["directions"].values())
    # one lap of two missing: only that one is recorded; the existing file is untouched
    extra = record_laps(tmp_path, 2, seed=0, frame_rate=RATE, progress=False, directions=("ccw",))
    keep = extra[0].stat().st_mtime_ns
    with LapReader(extra[1]) as lap:
        first = (lap.array("steering_pwm"), lap.array("zone"), lap[10]["left"], lap[len(lap) - 1]["right"])
    os.unlink(extra[1])
    (tmp_path / (extra[1].stem + ".partial.h5")).write_bytes(b"left over by a crash")
    rep = {}
    redo = record_laps(tmp_path, 2, seed=0, frame_rate=RATE, progress=False, directions=("ccw",), report=rep)
    assert redo == extra and extra[1].exists() and extra[0].stat().st_mtime_ns == keep
    assert rep["directions"]["ccw"]["recorded"] == 1
    assert not list(tmp_path.glob("*.partial.h5"))
    with LapReader(extra[1]) as lap:  # deterministic: the same lap again, frame for frame
        again = (lap.array("steering_pwm"), lap.array("zone"), lap[10]["left"], lap[len(lap) - 1]["right"])
    assert all(np.array_equal(a, b) for a, b in zip(first, again))


def test_cli_bad_track_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "open.yaml"
    bad.write_text("name: open\nlane_width: 1.4\ncone_spacing: 0.7\nsegments:\n"
                   "  - {zone: 1, straight: 3}\n  - {zone: 3, arc: {radius: 2, angle_deg: 90}}\n")
    r = subprocess.run([sys.executable, "-m", "hmt_core.sim", f"track={bad}", f"out_dir={tmp_path / 'out'}"],
                       check=False, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(bad) in lines[0] and "does not close" in lines[0]
    assert not (tmp_path / "out").exists()
    r = subprocess.run([sys.executable, "-m", "hmt_core.sim", "track=no_such_track"],
                       check=False, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "no track named" in r.stderr


def test_cli_records_laps_both_ways(tmp_path):
    out = tmp_path / "laps"
    r = subprocess.run([sys.executable, "-m", "hmt_core.sim", "laps=1", "frame_rate=4", f"out_dir={out}",
                        "progress=false"], check=False, capture_output=True, text=True, cwd=tmp_path, timeout=180)
    assert r.returncode == 0, r.stderr
    assert "2 lap files" in r.stdout and "frames/s" in r.stdout and "p99" in r.stdout
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(lap_file_name("five_zone", d, 0, False, 0) for d in ("cw", "ccw"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["laps"]  # Hydra leaves nothing else behind

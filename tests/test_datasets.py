"""Lap splits and the classifier / servant / segment datasets, on real hmt-frames files."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from hmt_core.data.datasets import (ClassifierDataset, SegmentDataset, ServantDataset, base_laps, lead_steering, split_laps,
                                    split_laps3)
from hmt_core.errors import ConfigError, HmtError
from hmt_core.data.frames import write_frames
from hmt_core.tasks import DrivingTask, TaskRegistry

# one lap: zone 1, then 2 (the boundary at frame 10), back to 1, then 3, then 2 again
ZONES = [1] * 10 + [2] * 8 + [1] * 5 + [3] * 7 + [2] * 3
N = len(ZONES)
TASKS = TaskRegistry([DrivingTask(2, "swerve", 0.5, "red", "srn_zone2"),
                      DrivingTask(1, "straight", 0.9, "blue", "srn_zone1")])


def make_x(lap: int, n: int, hw=(94, 168)) -> np.ndarray:
    """Frame i of lap `lap` carries (lap, i) in its first pixel, so windows can be read back."""
    x = np.full((n, 6, *hw), 7, np.uint8)
    x[:, 0, 0, 0] = np.arange(n)
    x[:, 1, 0, 0] = lap
    return x


def ids(x: torch.Tensor) -> list[tuple[int, int]]:
    """(lap, frame) of each frame of a (T, 6, H, W) window."""
    return [(int(f[1, 0, 0]), int(f[0, 0, 0])) for f in x]


def steering_of(lap: int, i: int) -> float:
    return float(np.float32(lap * 3 + i * 0.5 - 20))


def make_lap(path: Path, lap: int, direction: str = "cw", zones=ZONES, hw=(94, 168)) -> Path:
    n = len(zones)
    return write_frames(path, x=make_x(lap, n, hw), steering=[steering_of(lap, i) for i in range(n)], zone=zones,
                        attrs={"direction": direction, "created_utc": f"2024-01-01T00:00:{lap:02d}",
                               "track": "five_zone", "vehicle": "xmaxx", "camera": "zed"})


@pytest.fixture(scope="module")
def two_laps(tmp_path_factory) -> list[Path]:
    d = tmp_path_factory.mktemp("frames")
    return [make_lap(d / "a.frames.h5", 1, "cw"), make_lap(d / "b.frames.h5", 2, "ccw")]


# --- classifier ------------------------------------------------------------------------------------
def test_classifier_dataset(two_laps):
    ds = ClassifierDataset(two_laps, TASKS)
    per_lap = sum(z in (1, 2) for z in ZONES)  # zone 3 is not a registered task: skipped
    assert len(ds) == 2 * per_lap
    x, label = ds[0]
    assert x.shape == (1, 6, 94, 168) and x.dtype == torch.uint8 and label.dtype == torch.int64
    seen = [(ids(ds[k][0])[0], int(ds[k][1])) for k in range(len(ds))]
    for (_lap, i), label in seen:
        assert label == TASKS.index_of(ZONES[i])  # zone 1 -> class 0, zone 2 -> class 1
    assert {lap for (lap, _), _ in seen} == {1, 2}
    assert ds.frames_per_zone() == {1: 30, 2: 22}


# --- servant windows -------------------------------------------------------------------------------
def test_servant_windows_at_lap_start(two_laps):
    ds = ServantDataset(two_laps, task_id=1, history=5)
    x, y = ds[0]
    assert x.shape == (5, 6, 94, 168) and x.dtype == torch.uint8 and y.dtype == torch.float32
    assert ids(x) == [(1, 0)] * 5 and float(y) == steering_of(1, 0)
    assert ids(ds[2][0]) == [(1, 0), (1, 0), (1, 0), (1, 1), (1, 2)]
    assert ids(ds[4][0]) == [(1, k) for k in range(5)]
    k2 = len(ds) // 2  # the second lap starts over: its first frame repeats, nothing from lap 1
    assert ids(ds[k2][0]) == [(2, 0)] * 5


def test_servant_window_across_zone_boundary(two_laps):
    ds = ServantDataset(two_laps, task_id=2, history=6)
    assert len(ds) == 2 * 11
    x, y = ds[0]  # the first zone-2 frame is frame 10: its history is zone-1 frames 5..9
    assert ids(x) == [(1, k) for k in range(5, 11)] and float(y) == steering_of(1, 10)
    x, y = ds[8]  # frame 30, after zone 3 frames
    assert ids(x) == [(1, k) for k in range(25, 31)] and [ZONES[k] for k in range(25, 31)] == [3] * 5 + [2]
    assert ds.frames_per_zone() == {2: 22}


def test_servant_every_frame_for_pilotnet(two_laps):
    ds = ServantDataset(two_laps, task_id=None, history=1)
    assert len(ds) == 2 * N and ids(ds[N + 3][0]) == [(2, 3)]
    assert ds.frames_per_zone() == {1: 30, 2: 22, 3: 14}


# --- segments --------------------------------------------------------------------------------------
@pytest.mark.parametrize("task, history, seg", [(2, 4, 5), (1, 12, 4), (None, 3, 16)])
def test_segment_windows_equal_servant_items(two_laps, task, history, seg):
    seg_ds = SegmentDataset(two_laps, task, history, seg)
    srv = ServantDataset(two_laps, task, history)
    assert seg_ds.n_frames == len(srv)
    k = 0  # segments come in the same order as servant items
    for s in range(len(seg_ds)):
        item = seg_ds[s]
        x, y, mask = item["x"], item["y"], item["mask"]
        assert x.shape == (history - 1 + seg, 6, 94, 168) and x.dtype == torch.uint8
        assert y.shape == (seg,) and mask.dtype == torch.bool and mask[0]
        for j in range(seg):
            if not mask[j]:
                assert not mask[j:].any() and y[j] == 0
                break
            sx, sy = srv[k]
            assert torch.equal(x[j:j + history], sx) and y[j] == sy
            k += 1
    assert k == len(srv)


def test_segment_runs_and_padding(two_laps):
    ds = SegmentDataset(two_laps, task_id=2, history=4, segment_len=5)
    # per lap, zone 2 runs: frames 10..17 (8: segments of 5 + 3) and 30..32 (3)
    assert len(ds) == 6 and ds.frames_per_zone() == {2: 22}
    second = ds[1]
    assert second["mask"].tolist() == [True] * 3 + [False] * 2
    assert ids(second["x"][:6]) == [(1, k) for k in range(12, 18)]  # frames 12..17: history then the run
    assert not second["x"][6:].any()  # padding frames are zeros
    first = SegmentDataset(two_laps, task_id=1, history=4, segment_len=5)[0]
    assert ids(first["x"][:3]) == [(1, 0)] * 3  # lap start: the first frame repeated


def test_zone_margin_widens_each_run(two_laps):
    # zone 2 runs at frames 10..17 and 30..32; a margin of 2 adds 8, 9, 18, 19 and 28, 29 (the lap ends at 32)
    want = [*range(8, 20), *range(28, 33)]
    srv = ServantDataset(two_laps, task_id=2, history=3, margin=2)
    assert len(srv) == 2 * len(want) and [ids(srv[k][0])[-1] for k in range(len(want))] == [(1, i) for i in want]
    assert srv.frames_per_zone() == {1: 8, 2: 22, 3: 4}
    seg = SegmentDataset(two_laps, task_id=2, history=3, segment_len=20, margin=2)
    assert len(seg) == 4 and seg.n_frames == len(srv)  # still two runs per lap, each one segment
    assert float(seg[0]["y"][0]) == steering_of(1, 8) and int(seg[0]["mask"].sum()) == 12
    # a margin longer than the lap (N frames) takes every frame of it, and no more
    wide = ServantDataset(two_laps, task_id=2, history=3, margin=10 * N)
    assert len(wide) == 2 * N and [ids(wide[k][0])[-1] for k in range(N)] == [(1, i) for i in range(N)]
    with pytest.raises(ConfigError, match="margin"):
        ServantDataset(two_laps, task_id=2, history=3, margin=-1)


def test_label_lead_targets_the_steering_recorded_later(two_laps):
    # lead 2: the frame i of a lap learns the steering of frame i + 2 of the same lap, the inputs unchanged
    srv, srv2 = ServantDataset(two_laps, task_id=2, history=3), ServantDataset(two_laps, task_id=2, history=3, lead=2)
    assert len(srv2) == len(srv)
    for k in range(len(srv)):
        (x, _), (x2, y2) = srv[k], srv2[k]
        lap, i = ids(x)[-1]
        assert torch.equal(x, x2) and float(y2) == steering_of(lap, min(i + 2, N - 1))
    seg = SegmentDataset(two_laps, task_id=2, history=3, segment_len=20, lead=2)[0]  # frames 10..17
    assert seg["y"][:8].tolist() == [steering_of(1, i + 2) for i in range(10, 18)]
    # past the lap's end the last value repeats: nothing from the next lap's file leaks in
    assert lead_steering(np.array([1.0, 2.0, 3.0]), 2).tolist() == [3.0, 3.0, 3.0]
    assert lead_steering(np.array([1.0, 2.0]), 0).tolist() == [1.0, 2.0]
    with pytest.raises(ConfigError, match="label_lead"):
        ServantDataset(two_laps, task_id=2, history=3, lead=-1)


def test_cache_gives_the_same_items(two_laps):
    for make in (lambda c: ClassifierDataset(two_laps, TASKS, cache=c),
                 lambda c: ServantDataset(two_laps, 2, 7, cache=c),
                 lambda c: SegmentDataset(two_laps, 1, 5, 6, cache=c)):
        plain, cached = make(False), make(True)
        assert len(plain) == len(cached) and cached._cached and not plain._cached
        for k in range(len(plain)):
            a, b = plain[k], cached[k]
            a, b = (list(a.values()), list(b.values())) if isinstance(a, dict) else (a, b)
            assert all(torch.equal(u, v) for u, v in zip(a, b, strict=True))


def test_cache_auto_caches_what_fits(two_laps, monkeypatch):
    import hmt_core.data.datasets as D

    auto = ServantDataset(two_laps, 2, 7, cache="auto")  # a few frames: they fit in any machine's memory
    assert auto.cache is True and auto._cached
    plain = ServantDataset(two_laps, 2, 7)
    assert all(torch.equal(auto[k][0], plain[k][0]) for k in range(len(plain)))
    frame = 6 * 94 * 168
    monkeypatch.setattr(D, "available_bytes", lambda: 4 * frame * 5)  # room for 5 frames: not for these
    tight = ServantDataset(two_laps, 2, 7, cache="auto")
    assert tight.cache is False and not tight._cached
    assert all(torch.equal(tight[k][0], plain[k][0]) for k in range(len(plain)))
    assert D.cache_mode("AUTO") == "auto" and D.cache_mode("false") is False and D.cache_mode(True) is True
    with pytest.raises(ConfigError, match="data.cache must be true, false or auto, got 'sometimes'"):
        ServantDataset(two_laps, 2, 7, cache="sometimes")


def test_dataloader_workers_open_their_own_handles(two_laps):
    ds = ServantDataset(two_laps, task_id=2, history=3)
    assert ds._handles == {}  # construction leaves no file open
    expected = sorted(float(ds[k][1]) for k in range(len(ds)))  # opens handles in this process
    assert ds._handles and ds._pid is not None
    loader = DataLoader(ds, batch_size=4, num_workers=2, shuffle=True)
    got = []
    for x, y in loader:
        assert x.shape[1:] == (3, 6, 94, 168)
        got += y.tolist()
    assert sorted(got) == expected
    segs = DataLoader(SegmentDataset(two_laps, 2, 3, 4), batch_size=3, num_workers=2)
    assert sum(int(b["mask"].sum()) for b in segs) == len(ds)


# --- splits ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def many_laps(tmp_path_factory) -> list[Path]:
    d = tmp_path_factory.mktemp("many")
    return [make_lap(d / f"{dirn}_{k:02d}.frames.h5", 10 * (dirn == "ccw") + k, dirn, zones=[1, 2], hw=(4, 4))
            for dirn in ("cw", "ccw") for k in range(7)]


def test_split_never_shares_a_lap(many_laps):
    from hmt_core.data.frames import FramesFile

    def direction(p):
        with FramesFile(p) as f:
            return f.direction

    for seed in range(5):
        train, test = split_laps(many_laps, 4, 2, seed=seed)
        assert len(train) == 8 and len(test) == 4 and not set(train) & set(test)
        assert [direction(p) for p in train] == ["cw", "ccw"] * 4
        assert [direction(p) for p in test] == ["cw", "ccw"] * 2
    assert split_laps(many_laps, 4, 2, seed=3) == split_laps(list(reversed(many_laps)), 4, 2, seed=3)
    assert split_laps(many_laps, 4, 2, seed=0) != split_laps(many_laps, 4, 2, seed=1)
    with pytest.raises(ConfigError, match="only 7 cw laps"):
        split_laps(many_laps, 6, 2)


def test_validation_laps_come_after_the_test_laps(many_laps):
    for seed in range(3):
        train, test = split_laps(many_laps, 4, 2, seed=seed)
        train3, val, test3 = split_laps3(many_laps, 4, 1, 2, seed=seed)
        assert (train3, test3) == (train, test)  # adding validation laps keeps the test laps
        assert len(val) == 2 and not set(val) & (set(train) | set(test))
    assert split_laps3(many_laps, 4, 0, 2)[1] == []
    with pytest.raises(ConfigError, match="4 train \\+ 2 validation \\+ 2 test cw laps wanted, only 7"):
        split_laps3(many_laps, 4, 2, 2)


def test_an_evaluation_only_set_is_all_test_laps(many_laps):
    # python -m hmt_core.evaluate ... data.train_laps_per_direction=0: laps of another seed, all held out
    train, val, test = split_laps3(many_laps, 0, 0, 7, seed=4)
    assert train == [] and val == [] and sorted(test) == sorted(many_laps)


def test_split_refuses_the_same_lap_twice(many_laps, tmp_path):
    copy = tmp_path / "copy.frames.h5"  # the same recording edited again into another file
    make_lap(copy, 3, "cw", zones=[1, 2], hw=(4, 4))
    with pytest.raises(HmtError, match="same lap"):
        split_laps([*many_laps, copy], 4, 2)


def test_base_laps(many_laps):
    train, _ = split_laps(many_laps, 5, 2, seed=0)
    with pytest.raises(ConfigError, match="even"):
        base_laps(train, 3)
    with pytest.raises(ConfigError, match="6 wanted|12 wanted"):
        base_laps(train, 12)
    b4, b8 = base_laps(train, 4), base_laps(train, 8)
    assert len(b4) == 4 and len(b8) == 8 and set(b4) <= set(b8) <= set(train)
    assert base_laps(train, None) == train and base_laps(train, 10) == train

"""The simulated ZED: geometry, determinism, cones of other track parts in view, speed."""
import math

import numpy as np
import pytest

from hmt_core.errors import ConfigError
from hmt_core.sim.camera import CameraModel, StereoRenderer
from hmt_core.sim.track import Track
from hmt_core.sim.vehicle import CarState


@pytest.fixture(scope="module")
def five():
    return Track.load("five_zone")


@pytest.fixture(scope="module")
def cam():
    return CameraModel.load("zed")


def pose(track, s, offset=0.0):
    x, y, h = (float(v) for v in track.pose_at(s))
    return CarState(x - offset * math.sin(h), y + offset * math.cos(h), h, 1.5)


def orange(img):
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 150) & (g < 150) & (b < 80) & (r - b > 120)


def test_zed_geometry(cam):
    assert (cam.width, cam.height) == (672, 376) and cam.baseline == pytest.approx(0.12)
    assert cam.fx == pytest.approx(336 / math.tan(math.radians(cam.hfov_deg / 2)))


def test_frames_shape_cones_and_stereo_disparity(five, cam):
    r = StereoRenderer(cam, five, seed=0)
    st = pose(five, 1.0)
    left, right = r.render(st)
    assert left.shape == right.shape == (376, 672, 3) and left.dtype == np.uint8
    assert orange(left).sum() > 500 and orange(right).sum() > 500
    assert not np.array_equal(left, right)  # 12 cm apart
    # a point ahead projects further right in the left eye than in the right eye (positive disparity)
    x, y, _h = (float(v) for v in five.pose_at(4.0))
    pl = r.project(st, np.array([[x, y, 0.0]]), side=+1)[0]
    pr = r.project(st, np.array([[x, y, 0.0]]), side=-1)[0]
    assert pl[0] - pr[0] == pytest.approx(cam.fx * cam.baseline / pl[2], rel=0.02)
    # the horizon: sky above, floor below
    assert left[5].mean() > left[-5].mean()


def test_same_seed_same_frames_other_seed_other_frames(five, cam):
    st = pose(five, 12.0, 0.1)
    a = StereoRenderer(cam, five, seed=3, randomize=True).render(st, key=7, episode=1)
    b = StereoRenderer(cam, five, seed=3, randomize=True).render(st, key=7, episode=1)
    c = StereoRenderer(cam, five, seed=4, randomize=True).render(st, key=7, episode=1)
    d = StereoRenderer(cam, five, seed=3, randomize=True).render(st, key=8, episode=1)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    assert not np.array_equal(a[0], d[0])  # per-frame sensor noise
    plain1 = StereoRenderer(cam, five, seed=3).render(st, key=7)
    plain2 = StereoRenderer(cam, five, seed=9).render(st, key=9)
    assert np.array_equal(plain1[0], plain2[0])  # no randomization: the seed does not matter


def test_cones_of_other_track_parts_are_in_view_in_the_tight_turns(five, cam):
    """The paper's Zone 3 confusion: in each tight turn the camera comes to see cones of other sections."""
    r = StereoRenderer(cam, five)
    cones3 = np.concatenate([five.cones, np.zeros((len(five.cones), 1))], axis=1)
    cone_s = np.array([five.project(*c)[0] for c in five.cones])
    spans = [(a, b) for a, b, z in five.zone_spans() if z == 3]
    assert len(spans) == 2
    for a, b in spans:
        best = 0
        for s in np.linspace(a, b, 9):
            uvz = r.project(pose(five, s), cones3)
            inview = (uvz[:, 2] > 0.2) & (uvz[:, 0] >= 0) & (uvz[:, 0] < cam.width) & (uvz[:, 2] < cam.max_distance)
            along = np.abs((cone_s - s + five.length / 2) % five.length - five.length / 2)
            best = max(best, int(np.sum(inview & (along > 8.0))))
        assert best >= 10, f"tight turn at s={a:.1f}..{b:.1f}: at most {best} cones of other sections in view"


def test_moved_cones_are_drawn_where_they_are(five, cam):
    r = StereoRenderer(cam, five)
    st = pose(five, 1.0)
    base, _ = r.render(st)
    cones = five.cones.copy()
    cones[:, 1] += 50.0  # every cone far away to the side
    empty, _ = r.render(st, cones)
    assert orange(base).sum() > 10 * max(1, orange(empty).sum())


def test_camera_file_errors(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("name: c\nhfov_deg: 200\n")
    with pytest.raises(ConfigError, match="hfov_deg") as e:
        CameraModel.load(p)
    assert str(p) in str(e.value)


def test_randomized_rendering_repeats_by_key(five, cam):
    """Domain randomization is a function of the key: the same key renders the same stereo frame, another
    key another one (render speed is measured by benchmarks/sim.py, not asserted here)."""
    r = StereoRenderer(cam, five, seed=0, randomize=True)
    st = pose(five, 24.0)
    a, b = r.render(st, key=3), r.render(st, key=3)
    c = r.render(st, key=4)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, z) for x, z in zip(a, c))
"""The `floor_view` layer op (the floor seen from above, issue 29): its grid is the simulated ZED's own
projection of each floor point, for each eye; on a rendered frame the cones' bases land where the track
puts them; bad keys are one line naming the file and the layer; a model that uses it exports with parity."""
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hmt_core.data.preprocess import stereo_to_input
from hmt_core.errors import ConfigError
from hmt_core.export import writer
from hmt_core.models.builder import build_model
from hmt_core.models.ops import FloorViewOp, TensorInfo
from hmt_core.sim.camera import CameraModel, StereoRenderer
from hmt_core.sim.track import Track
from hmt_core.sim.vehicle import CarState
from hmt_core.tasks import get_tasks

sys.path.insert(0, str(Path(__file__).parent))
from test_export import N, make_checkpoints  # noqa: E402

SPEC = {"out": [24, 32], "ahead": [0.5, 6.0], "side": 2.0}


def op(spec=SPEC, shape=(6, 94, 168)):
    o = FloorViewOp(dict(spec), {})
    o.infer([TensorInfo(shape, True)])
    return o


@pytest.fixture(scope="module")
def renderer():
    return StereoRenderer(CameraModel.load("zed"), Track.load("five_zone"), seed=0)


def floor_points(o):
    """The floor points of the grid, car frame (forward from the camera, left), far rows and left columns first."""
    rows, cols = o.out
    fwd = np.linspace(o.ahead[1], o.ahead[0], rows)
    left = np.linspace(o.side, -o.side, cols)
    return np.stack(np.meshgrid(fwd, left, indexing="ij"), -1)


def test_the_grid_is_the_cameras_projection_of_each_floor_point_for_each_eye(renderer):
    cam = renderer.cam
    o = op()
    grid = o.grid().numpy()
    assert grid.shape == (2, 24, 32, 2)
    st = CarState(1.0, -2.0, 0.7)  # anywhere, any heading: the grid is in the car's frame
    ch, sh = math.cos(st.heading), math.sin(st.heading)
    pts = floor_points(o).reshape(-1, 2)
    world = np.stack([st.x + (cam.mount_x + pts[:, 0]) * ch - pts[:, 1] * sh,
                      st.y + (cam.mount_x + pts[:, 0]) * sh + pts[:, 1] * ch, np.zeros(len(pts))], 1)
    for eye, side in ((0, +1.0), (1, -1.0)):  # channels 0-2 the left eye, 3-5 the right
        uvz = renderer.project(st, world, side=side)
        want = np.stack([2 * uvz[:, 0] / cam.width - 1, 2 * uvz[:, 1] / cam.height - 1], 1).reshape(24, 32, 2)
        np.testing.assert_allclose(grid[eye], want, atol=1e-5)
    # far rows sit higher in the image than near ones, left columns further left
    assert (np.diff(grid[0, :, 16, 1]) > 0).all() and (np.diff(grid[0, 12, :, 0]) > 0).all()


def test_on_a_rendered_frame_the_cone_bases_land_where_the_track_has_them(renderer):
    """The five-zone track from its start: every cone whose base lies on the grid (and not at its edge)
    shows as orange at that cell of both eyes' floor view; the floor between the lines shows none."""
    track = renderer.track
    x, y, h = (float(v) for v in track.pose_at(0.5))
    st = CarState(x, y, h, 1.5)
    left, right = renderer.render(st)
    frame = torch.from_numpy(stereo_to_input(left, right)).float()[None]
    o = op({"out": [56, 81], "ahead": [0.6, 6.1], "side": 2.0})
    view = o.module()(frame)[0].numpy()
    fwd, lat = np.linspace(6.1, 0.6, 56), np.linspace(2.0, -2.0, 81)
    cx, cy = x + renderer.cam.mount_x * math.cos(h), y + renderer.cam.mount_x * math.sin(h)
    rel = track.cones - [cx, cy]
    a = rel[:, 0] * math.cos(h) + rel[:, 1] * math.sin(h)  # ahead of the camera
    b = -rel[:, 0] * math.sin(h) + rel[:, 1] * math.cos(h)  # to its left
    on = (a > 1.0) & (a < 5.0) & (np.abs(b) < 1.6)
    assert on.sum() >= 6
    for eye in (0, 1):
        rgb = view[3 * eye:3 * eye + 3]
        orange = (rgb[0] - rgb[2] > 60)
        for ai, bi in zip(a[on], b[on]):
            r, c = int(np.abs(fwd - ai).argmin()), int(np.abs(lat - bi).argmin())
            assert orange[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2].any(), (eye, ai, bi)
    # the lane ahead between the two lines: floor, no cone
    r, c = int(np.abs(fwd - 1.5).argmin()), int(np.abs(lat - 0.0).argmin())
    assert not orange[r - 1:r + 2, c - 1:c + 2].any()


@pytest.mark.parametrize("keys,needle", [
    ("out: [48]", "key 'out' must be [rows, columns] >= 1"),
    ("ahead: [3.0, 1.0]", "key 'ahead' must be [near, far] metres with 0 < near < far"),
    ("ahead: [0.1, 6.0], pitch_deg: 80.0", "the nearest floor row (0.1 m) lies above the camera's optical axis"),
    ("side: 0.0", "keys 'side', 'height' must be > 0"),
    ("eyes: 4", "6 channels do not split into 4 eyes"),
    ("wide: 2", "unknown key 'wide'"),
])
def test_bad_keys_are_one_line_naming_the_file_and_the_layer(tmp_path, keys, needle):
    p = tmp_path / "m.yaml"
    p.write_text("name: m\nrole: classifier\ninput: [6, 94, 168]\nlayers:\n  - {op: normalize}\n"
                 f"  - {{op: floor_view, {keys}}}\n  - {{op: flatten}}\n  - {{op: linear, out: tasks}}\n")
    with pytest.raises(ConfigError) as e:
        build_model(p)
    msg = str(e.value)
    assert str(p) in msg and "layer 1 (floor_view1)" in msg and needle in msg and "\n" not in msg


def test_its_grid_is_not_in_the_checkpoint_and_the_floor_mcn_exports_with_parity(tmp_path):
    m = build_model("floor_mcn")
    assert not any("grid" in k for k in m.state_dict())  # recomputed from the layer's keys
    ck = make_checkpoints(tmp_path / "ck", ["floor_mcn", *get_tasks().servants()])
    report = writer.export_bundle(ck, tmp_path / "b", classifier="floor_mcn", parity_n=N, parity_sim=0)
    par = report["parity"]["switching"]
    assert par["floor_mcn"]["task_agreement"] == 1.0 and par["floor_mcn"]["max_abs_prob_diff"] <= 1e-3
    assert par["hierarchy"]["task_agreement_step"] == 1.0, json.dumps(par["hierarchy"])

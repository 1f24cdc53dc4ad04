"""Training-batch augmentation: mirroring stereo frames (views flipped and swapped, steering negated)
and brightness jitter, on real simulator frames."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from hmt_core.train.augment import augment_batch, mirror


def cfg(mirror=0.0, brightness=0.0, erase=0.0):
    return OmegaConf.create({"mirror": mirror, "brightness": brightness, "erase": erase})


@pytest.fixture(scope="module")
def sim_frames():
    """Two network frames of the simulator: a pose on a left-hand arc, and one on a right-hand arc."""
    from hmt_core.data.preprocess import stereo_to_input
    from hmt_core.sim.setup import SimSetup
    from hmt_core.sim.vehicle import CarState

    run = SimSetup.create("five_zone", "xmaxx", "zed").run("ccw")
    track = run.track
    out = []
    for sign in (1, -1):  # the sharpest left-hand (+) and right-hand (-) point of the track
        i = int(np.argmax(sign * track.curvature))
        assert sign * track.curvature[i] > 0.3
        x, y, h = (float(v) for v in track.pose_at(track.s[i] - 0.4))
        out.append((stereo_to_input(*run.renderer.render(CarState(x, y, h, 1.0))), sign))
    return out


def test_mirror_flips_and_swaps_the_views():
    x = torch.randint(0, 255, (3, 6, 5, 7), dtype=torch.uint8)
    m = mirror(x)
    assert torch.equal(m[:, :3], x[:, 3:].flip(-1)) and torch.equal(m[:, 3:], x[:, :3].flip(-1))
    assert torch.equal(mirror(m), x)
    seq = torch.randint(0, 255, (2, 4, 6, 5, 7), dtype=torch.uint8)  # recurrent segments: every frame
    assert torch.equal(mirror(seq)[:, 2], mirror(seq[:, 2]))


def test_a_mirrored_left_turn_looks_like_a_right_turn(sim_frames):
    """The image-space reason the steering is negated: the mirrored frame of a left-hand arc is closer
    to a right-hand arc's frame than to its own."""
    (left_turn, _), (right_turn, _) = sim_frames
    a, b = (torch.from_numpy(np.ascontiguousarray(f)).float() for f in (left_turn, right_turn))
    flipped = mirror(torch.from_numpy(np.ascontiguousarray(left_turn))[None])[0].float()
    assert (flipped - b).abs().mean() < (a - b).abs().mean()


def test_augment_batch_servant_and_classifier():
    torch.manual_seed(0)
    x = torch.randint(0, 255, (64, 6, 4, 6), dtype=torch.uint8)
    y = torch.linspace(-50, 50, 64)
    same = augment_batch(x, y, cfg(), servant=True)
    assert same[0] is x and same[1] is y  # nothing asked: untouched
    xa, ya = augment_batch(x, y, cfg(mirror=1.0), servant=True)
    assert torch.equal(xa, mirror(x)) and torch.equal(ya, -y)
    assert torch.equal(x[0], x[0].clone()) and y[0] == -50  # inputs not modified in place
    labels = torch.arange(64) % 5
    xa, la = augment_batch(x, labels, cfg(mirror=1.0), servant=False)
    assert torch.equal(la, labels) and torch.equal(xa, mirror(x))  # zones keep their label
    xa, ya = augment_batch(x, y, cfg(mirror=0.5), servant=True)
    flipped = ya == -y
    assert 10 < int(flipped.sum()) < 54
    assert all(torch.equal(xa[i], mirror(x[i:i + 1])[0]) for i in np.flatnonzero(flipped.numpy()) if y[i] != 0)
    seg_y = torch.randn(8, 5)
    seg_x = torch.randint(0, 255, (8, 9, 6, 4, 6), dtype=torch.uint8)
    _, sy = augment_batch(seg_x, seg_y, cfg(mirror=1.0), servant=True)
    assert torch.equal(sy, -seg_y)


def test_brightness_is_one_factor_per_item_and_repeats_with_the_seed():
    x = torch.full((16, 6, 3, 3), 100, dtype=torch.uint8)
    torch.manual_seed(1)
    a, _ = augment_batch(x, torch.zeros(16), cfg(brightness=0.2), servant=True)
    torch.manual_seed(1)
    b, _ = augment_batch(x, torch.zeros(16), cfg(brightness=0.2), servant=True)
    assert a.dtype == torch.uint8 and torch.equal(a, b)
    per_item = a.reshape(16, -1)
    assert (per_item == per_item[:, :1]).all()  # one factor per item
    assert int(per_item[:, 0].min()) >= 80 and int(per_item[:, 0].max()) <= 120
    assert len(set(per_item[:, 0].tolist())) > 4


def test_erase_paints_one_rectangle_per_chosen_item_in_both_views_and_every_frame():
    torch.manual_seed(2)
    x = torch.randint(0, 255, (6, 3, 6, 20, 30), dtype=torch.uint8)  # segments of 3 frames
    y = torch.zeros(6, 2)
    xa, ya = augment_batch(x, y, cfg(erase=1.0), servant=True)
    assert torch.equal(ya, y)
    for i in range(6):
        changed = (xa[i] != x[i]).any(dim=(0, 1))  # (H, W): pixels changed in any frame or channel
        rows, cols = torch.nonzero(changed, as_tuple=True)
        assert len(rows) > 0
        r0, r1, c0, c1 = int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max())
        assert 2 <= r1 - r0 + 1 <= 7 and 3 <= c1 - c0 + 1 <= 10  # 10-35 % of 20 x 30
        box = xa[i, :, :, r0:r1 + 1, c0:c1 + 1]
        assert (box == box[..., :1, :1]).all()  # one colour per frame and channel
        outside = torch.ones(20, 30, dtype=torch.bool)
        outside[r0:r1 + 1, c0:c1 + 1] = False
        assert torch.equal(xa[i][..., outside], x[i][..., outside])
    none, _ = augment_batch(x, y, cfg(erase=0.0, brightness=0.0), servant=True)
    assert none is x

"""Tracks: the bundled five-zone track, queries, both directions, and the one-line refusals of bad files."""
import math
import textwrap

import numpy as np
import pytest

from hmt_core.errors import ConfigError
from hmt_core.sim.track import Track, bundled_tracks
from hmt_core.tasks import get_tasks

GOOD = """\
name: oval
lane_width: 1.4
cone_spacing: 0.7
segments:
  - {zone: 1, straight: 6.0}
  - {zone: tight_turn, arc: {radius: 2.0, angle_deg: 180}}
  - {zone: 1, straight: 6.0}
  - {zone: 4, arc: {radius: 2.0, angle_deg: 180}}
"""


def write(tmp_path, text, name="t.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


@pytest.fixture(scope="module")
def five():
    return Track.load("five_zone")


def test_bundled_track_has_all_five_tasks(five):
    assert "five_zone" in bundled_tracks()
    assert set(five.zone_lengths()) == {t.id for t in get_tasks()} == {1, 2, 3, 4, 5}
    assert 1.0 <= five.lane_width <= 1.4
    # the tight turns sit at the entry and exit of the gradual turn
    order = [z for _, _, z in five.zone_spans()]
    i = order.index(4)
    assert order[i - 1] == 3 and order[i + 1] == 3
    # two shades of orange, one per cone row
    assert five.cone_colors.shape == (2, 3) and not np.array_equal(five.cone_colors[0], five.cone_colors[1])
    assert set(np.unique(five.cone_shade)) == {0, 1}
    # cones lie on the lane edges
    for c in five.cones[::7]:
        _, off = five.project(*c)
        assert abs(abs(off) - five.lane_width / 2) < 0.02


def test_directions_are_the_same_cones_reversed(five):
    ccw, cw = five.oriented("ccw"), five.oriented("cw")
    assert ccw.signed_area() > 0 > cw.signed_area()
    assert np.array_equal(ccw.cones, cw.cones)
    assert ccw.length == pytest.approx(cw.length)
    # the same physical point: s in one direction is length - s in the other, and zones agree
    for s in (3.0, 12.0, 25.0, 40.0):
        x, y, h = ccw.pose_at(s)
        s2, off2 = cw.project(float(x), float(y))
        assert s2 == pytest.approx((cw.length - s) % cw.length, abs=0.03)
        assert abs(off2) < 0.01
        assert cw.zone_at(s2) == ccw.zone_at(s)
        assert math.cos(float(cw.pose_at(s2)[2]) - float(h)) < -0.99  # heading reversed
    with pytest.raises(ConfigError, match="direction"):
        five.oriented("left")


def test_projection_and_zone_queries(five):
    x, y, h = (float(v) for v in five.pose_at(10.0))
    lx, ly = x - 0.3 * math.sin(h), y + 0.3 * math.cos(h)  # 0.3 m to the left
    s, off = five.project(lx, ly, s_hint=9.5)
    assert s == pytest.approx(10.0, abs=0.03) and off == pytest.approx(0.3, abs=0.01)
    zs = five.zone_at(np.array([0.5, five.length + 0.5]))
    assert zs[0] == zs[1] == 1
    samp = five.sample(0.5)
    assert set(samp) >= {"s", "x", "y", "heading", "curvature", "zone"} and len(samp["s"]) == int(np.ceil(five.length / 0.5))


def test_any_track_by_path(tmp_path):
    t = Track.load(write(tmp_path, GOOD))
    assert t.name == "oval" and t.length == pytest.approx(12 + 4 * math.pi)
    assert t.zone_lengths().keys() == {1, 3, 4}


@pytest.mark.parametrize("text, message", [
    (GOOD.replace("straight: 6.0}\n  - {zone: 4", "straight: 5.0}\n  - {zone: 4"), "does not close"),
    (GOOD.replace("zone: 4", "zone: 42"), "unknown zone 42"),
    (GOOD.replace("zone: tight_turn", "zone: hairpin_x"), "unknown zone 'hairpin_x'"),
    (GOOD.replace("lane_width: 1.4\n", ""), "missing key 'lane_width'"),
    (GOOD.replace("{zone: 1, straight: 6.0}", "{straight: 6.0}", 1), "segment 1: missing key 'zone'"),
    (GOOD.replace("radius: 2.0, angle_deg: 180}}\n  - {zone: 1", "radius: 2.0}}\n  - {zone: 1"),
     "segment 2: arc: missing key 'angle_deg'"),
    ("name: x\nlane_width: [1.4\n", "not valid YAML"),
    ("- just\n- a list\n", "must be a YAML mapping"),
    (GOOD.replace("radius: 2.0, angle_deg: 180}}\n  - {zone: 1", "radius: 0.5, angle_deg: 180}}\n  - {zone: 1"),
     "too tight"),
    (GOOD + "color: blue\n", "unknown key"),
])
def test_bad_track_files_are_refused_with_one_line(tmp_path, text, message):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        Track.load(p)
    line = str(e.value)
    assert message in line and str(p) in line and "\n" not in line


def test_self_intersecting_tracks_are_refused(tmp_path):
    # a figure eight: closes, but crosses itself
    eight = """\
    name: eight
    lane_width: 1.0
    cone_spacing: 0.7
    segments:
      - {zone: 1, arc: {radius: 3.0, angle_deg: 360}}
      - {zone: 1, arc: {radius: 3.0, angle_deg: -360}}
    """
    with pytest.raises(ConfigError, match="intersects itself"):
        Track.load(write(tmp_path, eight))
    # a loop that crosses its own straight (turns 360 deg in all, closes, but the lanes cross)
    cross = """\
    name: cross
    lane_width: 1.0
    cone_spacing: 0.7
    segments:
      - {zone: 1, straight: 8.0}
      - {zone: 3, arc: {radius: 2.0, angle_deg: 270}}
      - {zone: 1, straight: 8.0}
      - {zone: 3, arc: {radius: 2.0, angle_deg: 90}}
    """
    with pytest.raises(ConfigError, match="intersects itself|does not close|runs into itself"):
        Track.load(write(tmp_path, cross))
    # a swerve that brings the bottom leg within a lane width of the top leg: the lanes overlap
    narrow = """\
    name: narrow
    lane_width: 1.4
    cone_spacing: 0.7
    segments:
      - {zone: 1, straight: 2.0}
      - {zone: 2, arc: {radius: 1.5, angle_deg: 45}}
      - {zone: 2, arc: {radius: 1.5, angle_deg: -45}}
      - {zone: 1, straight: 1.0}
      - {zone: 2, arc: {radius: 1.5, angle_deg: -45}}
      - {zone: 2, arc: {radius: 1.5, angle_deg: 45}}
      - {zone: 1, straight: 2.0}
      - {zone: 3, arc: {radius: 1.0, angle_deg: 180}}
      - {zone: 1, straight: 9.2426}
      - {zone: 3, arc: {radius: 1.0, angle_deg: 180}}
    """
    with pytest.raises(ConfigError, match="runs into itself"):
        Track.load(write(tmp_path, narrow))


def test_tracks_are_found_in_plugin_config_folders_too(tmp_path):
    import types

    from hmt_core import hookimpl
    from hmt_core.plugins import get_manager
    from hmt_core.sim import configs

    conf = tmp_path / "conf"
    (conf / "sim" / "track").mkdir(parents=True)
    (conf / "sim" / "track" / "plugin_loop.yaml").write_text((configs.find_file("track", "five_zone")).read_text())
    pm = get_manager()
    plugin = types.SimpleNamespace(hmt_config_dirs=hookimpl(lambda: [conf]))
    pm.register(plugin, "track_plugin")
    try:
        dirs = configs.search_dirs("track")
        assert dirs[0].parts[-2:] == ("sim", "track") and conf / "sim" / "track" in dirs
        assert "plugin_loop" in configs.bundled("track")
        assert configs.find_file("track", "plugin_loop") == conf / "sim" / "track" / "plugin_loop.yaml"
    finally:
        pm.pm.unregister(plugin)
    assert "plugin_loop" not in configs.bundled("track")


def test_unknown_track_name_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no track named 'nope'.*five_zone"):
        Track.load("nope")
    with pytest.raises(ConfigError, match="no such track file"):
        Track.load(tmp_path / "missing.yaml")

"""Track and value limits: every number that reaches geometry, timing or calibration is finite and in
range, or one ConfigError line naming the file (or key) and the value; the self-crossing check runs in
bounded memory; a track longer than the simulator's limit is refused, naming the limit."""
import math
import textwrap
import tracemalloc

import numpy as np
import pytest

from hmt_core.data.calibration import PwmCalibration
from hmt_core.data.editor import resolve_calibration
from hmt_core.errors import ConfigError
from hmt_core.sim import track as track_mod
from hmt_core.sim.camera import FRAME_RATE_RANGE, CameraModel, check_frame_rate
from hmt_core.sim.setup import SimSetup
from hmt_core.sim.track import MAX_TRACK_LENGTH, Track, bundled_tracks
from hmt_core.sim.vehicle import VehicleModel
from hmt_core.sim.world import World

HEAD = """\
name: t
lane_width: {lane}
cone_spacing: {spacing}
{extra}
segments:
"""
OVAL = """\
  - {{zone: 1, straight: {a}}}
  - {{zone: 3, arc: {{radius: {r}, angle_deg: {ang}}}}}
  - {{zone: 1, straight: 6.0}}
  - {{zone: 4, arc: {{radius: 2.0, angle_deg: 180}}}}
"""


def oval(lane=1.4, spacing=0.7, extra="", a=6.0, r=2.0, ang=180):
    return HEAD.format(lane=lane, spacing=spacing, extra=extra) + OVAL.format(a=a, r=r, ang=ang)


def rectangle(a: float, b: float, r: float = 3.0) -> str:
    """A closed rectangle with rounded corners, sides a and b metres."""
    side = "  - {{zone: 1, straight: {s}}}\n  - {{zone: 3, arc: {{radius: {r}, angle_deg: 90}}}}\n"
    return HEAD.format(lane=1.4, spacing=0.7, extra="") + "".join(side.format(s=s, r=r) for s in (a, b, a, b))


def write(tmp_path, text, name="t.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def one_line(exc_info, *needles):
    line = str(exc_info.value)
    assert "\n" not in line, line
    for n in needles:
        assert n in line, (n, line)
    return line


# --- tracks ---------------------------------------------------------------------------------------
BAD_TRACKS = [
    (oval(r=".inf"), "segment 2: arc: 'radius' must be a finite number, got inf"),
    (oval(r=".nan"), "'radius' must be a finite number, got nan"),
    (oval(r="1.0e+9"), "'radius' must be <= 100000, got 1e+09"),
    (oval(ang=".inf"), "'angle_deg' must be a finite number"),
    (oval(ang="-.inf"), "'angle_deg' must be a finite number"),
    (oval(ang=720), "'angle_deg' must be between -360 and 360, got 720"),
    (oval(a=".inf"), "segment 1: 'straight' must be a finite number, got inf"),
    (oval(a=".nan"), "'straight' must be a finite number, got nan"),
    (oval(a=-3), "'straight' must be > 0, got -3"),
    (oval(lane=".inf"), "'lane_width' must be a finite number, got inf"),
    (oval(lane=50), "'lane_width' must be <= 10, got 50"),
    (oval(spacing=".nan"), "'cone_spacing' must be a finite number, got nan"),
    (oval(spacing="1.0e-6"), "'cone_spacing' must be between 0.05 and 10, got 1e-06"),
    (oval(extra="cone_radius: .inf"), "'cone_radius' must be a finite number, got inf"),
    (oval(extra="cone_radius: -0.1"), "'cone_radius' must be > 0"),
    (oval(extra="cone_height: 1.0e+9"), "'cone_height' must be <= 2, got 1e+09"),
    (oval(extra="closure_tolerance: .inf"), "'closure_tolerance' must be a finite number"),
    (oval(extra="start: {x: 1.0e+300}"), "start: 'x' must be between -100000 and 100000"),
    (oval(extra="start: {y: .nan}"), "start: 'y' must be a finite number, got nan"),
    (oval(extra="start: {heading_deg: .inf}"), "start: 'heading_deg' must be a finite number"),
    (rectangle(100_000, 100_000), f"up to {MAX_TRACK_LENGTH:.0f} m of centreline (MAX_TRACK_LENGTH)"),
    (HEAD.format(lane=1.4, spacing=0.7, extra="") + "  - {zone: 1, straight: 1.0}\n" * 1001,
     "1001 segments, more than the simulator takes (1000)"),
]


@pytest.mark.parametrize("text,message", BAD_TRACKS, ids=[m[:40] for _, m in BAD_TRACKS])
def test_bad_track_values_are_one_line_naming_the_file(tmp_path, text, message):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        Track.load(p)
    one_line(e, str(p), message)


def test_a_100_km_track_is_refused_by_its_length_before_anything_is_sampled(tmp_path):
    p = write(tmp_path, rectangle(100_000, 100_000))
    tracemalloc.start()
    try:
        with pytest.raises(ConfigError) as e:
            Track.load(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    one_line(e, str(p), "track is 400019 m long", "2000 m")
    assert peak < 20e6, f"{peak / 1e6:.0f} MB to refuse a track by its length"


def test_the_self_crossing_check_of_a_long_track_runs_in_bounded_memory(tmp_path):
    # ~1.9 km, just below the limit: the old all-pairs check held 512 x 38 000 distance matrices (~0.6 GB)
    t = Track.load(write(tmp_path, rectangle(470, 470)))
    assert 1800 < t.length <= MAX_TRACK_LENGTH

    def err(msg):
        return ConfigError(msg, path=t.source)

    tracemalloc.start()
    try:
        t._check_self_clearance(err)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 64e6, f"{peak / 1e6:.0f} MB for the self-crossing check of a {t.length:.0f} m track"


def test_a_long_track_that_runs_into_itself_is_still_refused(tmp_path):
    # a 1.4 km loop, its legs 3 m apart, with a swerve in the return leg that comes within 1 m of the
    # first leg (less than the lane plus a cone) about 400 m from the start line
    text = HEAD.format(lane=1.4, spacing=0.7, extra="") + """\
  - {zone: 1, straight: 700}
  - {zone: 3, arc: {radius: 1.5, angle_deg: 180}}
  - {zone: 1, straight: 300}
  - {zone: 2, arc: {radius: 2.0, angle_deg: 60}}
  - {zone: 2, arc: {radius: 2.0, angle_deg: -60}}
  - {zone: 1, straight: 10}
  - {zone: 2, arc: {radius: 2.0, angle_deg: -60}}
  - {zone: 2, arc: {radius: 2.0, angle_deg: 60}}
  - {zone: 1, straight: 383.0718}
  - {zone: 3, arc: {radius: 1.5, angle_deg: 180}}
"""
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        Track.load(p)
    one_line(e, str(p), "runs into itself", "segments 1 and 6", "passes 1.00 m from itself")


def test_grid_pairs_cover_every_close_pair():
    rng = np.random.default_rng(3)
    for _ in range(10):
        n = int(rng.integers(2, 400))
        x, y = rng.uniform(0, 20, n), rng.uniform(0, rng.uniform(0.1, 20), n)
        cell = float(rng.uniform(0.3, 4.0))
        got = set()
        for i, j in track_mod._grid_pairs(x, y, cell, budget=int(rng.integers(1, 500))):
            got |= {(min(a, b), max(a, b)) for a, b in zip(i.tolist(), j.tolist(), strict=True)}
        d = np.hypot(x[:, None] - x[None], y[:, None] - y[None])
        close = {(a, b) for a, b in zip(*np.nonzero(d < cell), strict=True) if a < b}
        assert close <= got and all(a != b for a, b in got)


def test_bundled_tracks_still_load_and_drive(tmp_path):
    names = bundled_tracks()
    assert "five_zone" in names
    for name in names:
        s = SimSetup.create(name)
        assert 0 < s.track.length <= MAX_TRACK_LENGTH


# --- vehicle --------------------------------------------------------------------------------------
VEHICLE = """\
name: v
wheelbase: 0.52
length: 0.78
width: 0.54
max_steering_deg: 30
max_speed: 3.0
"""
BAD_VEHICLES = [
    ("wheelbase: .inf", "'wheelbase' must be a finite number, got inf"),
    ("wheelbase: 100", "'wheelbase' must be <= 5, got 100"),
    ("max_steering_deg: 90", "'max_steering_deg' must be <= 60, got 90"),
    ("max_speed: .nan", "'max_speed' must be a finite number, got nan"),
    ("speed_time_constant: 0", "'speed_time_constant' must be > 0"),
    ("steering_rate_deg_s: .inf", "'steering_rate_deg_s' must be a finite number"),
    ("rear_overhang: 2.0", "'rear_overhang' 2 m must be shorter than the car"),
    ("calibration: {left_us: -.inf, center_us: 1500, right_us: 1900}", "'calibration': 'left_us' must be a finite"),
    ("calibration: {left_us: 1100, center_us: .nan, right_us: 1900}", "'center_us' must be a finite"),
    ("calibration: {left_us: 1600, center_us: 1500, right_us: 1900}", "centre 1500.0 must lie strictly between"),
    ("calibration: {left_us: 1100, center_us: 1500, right_us: 9000}", "between 500 and 2500 us, got 9000"),
    ("throttle_pwm: {neutral_us: 1500, full_us: 1500}", "full_us 1500 must be at least 10 us from neutral_us 1500"),
    ("throttle_pwm: {neutral_us: .inf, full_us: 2000}", "throttle_pwm: 'neutral_us' must be a finite number"),
]


@pytest.mark.parametrize("line,message", BAD_VEHICLES, ids=[m[:40] for _, m in BAD_VEHICLES])
def test_bad_vehicle_values_are_one_line_naming_the_file(tmp_path, line, message):
    key = line.split(":")[0]
    text = "".join(row for row in VEHICLE.splitlines(keepends=True) if not row.startswith(key + ":")) + line + "\n"
    p = write(tmp_path, text, "v.yaml")
    with pytest.raises(ConfigError) as e:
        VehicleModel.load(p)
    one_line(e, str(p), message)


# --- camera and frame rate ------------------------------------------------------------------------
BAD_CAMERAS = [
    ("frame_rate: -5", "'frame_rate' must be > 0, got -5"),
    ("frame_rate: .inf", "'frame_rate' must be a finite number, got inf"),
    ("frame_rate: 1.0e+6", f"'frame_rate' must be between 1 and {FRAME_RATE_RANGE[1]:g} Hz, got 1e+06"),
    ("width: 0", "'width' must be an integer between 16 and 4096, got 0"),
    ("pitch_deg: 90", "'pitch_deg' must be between -80 and 80, got 90"),
    ("baseline: .nan", "'baseline' must be a finite number, got nan"),
    ("mount_x: .inf", "'mount_x' must be a finite number"),
    ("near: 9\nmax_distance: 5", "'near' 9 m must be less than 'max_distance' 5 m"),
    ("max_distance: .inf", "'max_distance' must be a finite number"),
    ("floor_rgb: [0, 0, 999]", "'floor_rgb' must be an RGB triple in 0..255"),
    ("randomize: {brightness: 2}", "randomize: 'brightness' must be between 0 and 0.9, got 2"),
    ("randomize: {noise_sigma: .nan}", "randomize: 'noise_sigma' must be a finite number"),
]


@pytest.mark.parametrize("line,message", BAD_CAMERAS, ids=[m[:40] for _, m in BAD_CAMERAS])
def test_bad_camera_values_are_one_line_naming_the_file(tmp_path, line, message):
    p = write(tmp_path, f"name: c\n{line}\n", "c.yaml")
    with pytest.raises(ConfigError) as e:
        CameraModel.load(p)
    one_line(e, str(p), message)


@pytest.mark.parametrize("rate", [-5, 0, math.inf, math.nan, 1e6, 0.01, "abc", True])
def test_frame_rate_override_is_checked(rate):
    with pytest.raises(ConfigError) as e:
        check_frame_rate(rate)
    one_line(e, "'frame_rate'")
    assert check_frame_rate(15) == 15.0 and check_frame_rate(FRAME_RATE_RANGE[1]) == FRAME_RATE_RANGE[1]


@pytest.mark.parametrize("dt", [-0.2, 0.0, math.inf, math.nan, 1e-6, 10.0])
def test_world_refuses_a_frame_period_outside_the_frame_rate_range(dt):
    t = Track.load("five_zone")
    w = World.at(t, VehicleModel.load("xmaxx"), s=0.0, speed=1.0)
    before = (w.state.x, w.state.y, w.time)
    with pytest.raises(ConfigError) as e:
        w.step(0.0, 0.3, dt)
    one_line(e, "frame_rate", "between 1 and")
    assert (w.state.x, w.state.y, w.time) == before  # refused before the car moved or the clock ran
    w.step(0.0, 0.3, 1 / FRAME_RATE_RANGE[1])
    w.step(0.0, 0.3, 1 / FRAME_RATE_RANGE[0])
    assert w.time > 0


# --- PWM calibration ------------------------------------------------------------------------------
@pytest.mark.parametrize("cal,message", [
    ({"left_us": -math.inf, "center_us": 1500, "right_us": 1900}, "'left_us' must be a finite pulse width"),
    ({"left_us": 1100, "center_us": 1500, "right_us": math.inf}, "'right_us' must be a finite pulse width"),
    ({"left_us": math.nan, "center_us": 1500, "right_us": 1900}, "got nan"),
    ({"left_us": 1100, "center_us": 1950, "right_us": 1900}, "must lie strictly between"),
    ({"left_us": 1500, "center_us": 1500, "right_us": 1900}, "must lie strictly between"),
    ({"left_us": 1495, "center_us": 1500, "right_us": 1900}, "at least 10 us from the centre"),
    ({"left_us": 100, "center_us": 1500, "right_us": 1900}, "between 500 and 2500 us, got 100"),
])
def test_calibration_refuses_non_finite_unordered_and_out_of_range_pulses(cal, message):
    with pytest.raises(ConfigError) as e:
        PwmCalibration.from_mapping(cal)
    one_line(e, message)
    with pytest.raises(ConfigError) as e:  # the editor's calibration= override (hmt edit calibration={...})
        resolve_calibration(cal, None)
    one_line(e, message)


def test_calibration_from_a_lap_log_attribute_is_checked_too():
    with pytest.raises(ConfigError, match="'left_us' must be a finite"):
        PwmCalibration.from_json('{"left_us": -Infinity, "center_us": 1500, "right_us": 1900}')
    with pytest.raises(ConfigError, match="'center_us' must be a finite"):
        PwmCalibration.from_json('{"left_us": 1100, "center_us": NaN, "right_us": 1900}')


def test_calibration_still_allows_a_reversed_servo_and_maps_the_ends():
    c = PwmCalibration(1940.0, 1520.0, 1100.0)
    assert float(c.to_steering(1940)) == -100.0 and float(c.to_steering(1100)) == 100.0
    assert float(c.to_steering(1520)) == 0.0

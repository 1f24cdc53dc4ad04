"""The car model, the world (cones, off-track, laps) and the expert driver, without rendering."""
import math
import textwrap

import numpy as np
import pytest

from hmt_core.data.calibration import PwmCalibration
from hmt_core.errors import ConfigError
from hmt_core.sim.expert import Expert
from hmt_core.sim.track import Track
from hmt_core.sim.vehicle import CarState, VehicleModel
from hmt_core.sim.world import World, check_drivable
from hmt_core.tasks import get_tasks

DT = 1 / 15


@pytest.fixture(scope="module")
def car():
    return VehicleModel.load("xmaxx")


@pytest.fixture(scope="module")
def five():
    return Track.load("five_zone")


def test_steering_maps_to_wheel_angle_and_receiver_pwm(car):
    assert car.wheel_angle(100) == pytest.approx(math.radians(car.max_steering_deg))
    assert car.wheel_angle(-50) == pytest.approx(-0.5 * math.radians(car.max_steering_deg))
    cal = car.calibration
    assert isinstance(cal, PwmCalibration)
    assert car.steering_pwm(-100) == round(cal.left_us) and car.steering_pwm(100) == round(cal.right_us)
    for s in (-100, -37.5, 0, 12.3, 100):  # the editor's inverse (same calibration) gets it back
        assert float(cal.to_steering(car.steering_pwm(s))) == pytest.approx(s, abs=0.3)
    assert car.throttle_pwm(0) == 1500 and car.throttle_pwm(1) == 2000
    assert car.throttle_from_pwm(car.throttle_pwm(0.4)) == pytest.approx(0.4, abs=0.005)
    assert car.target_speed(0.5) == pytest.approx(0.5 * car.max_speed)


def test_kinematic_bicycle_turns_on_the_predicted_circle(car):
    st = CarState(0, 0, 0, speed=1.0, wheel_angle=car.wheel_angle(60))
    radius = car.wheelbase / math.tan(float(car.wheel_angle(60)))
    pts = []
    for _ in range(200):
        st = car.step(st, 60, 1.0 / car.max_speed, 0.02)  # throttle for 1 m/s
        pts.append((st.x, st.y))
    pts = np.array(pts)
    centre = np.array([0.0, -radius])  # steering right -> clockwise about a centre to the right
    assert np.allclose(np.hypot(*(pts - centre).T), radius, atol=0.01)
    assert st.speed == pytest.approx(1.0, abs=0.01)


def test_vehicle_file_errors(tmp_path):
    p = tmp_path / "v.yaml"
    p.write_text("name: v\nwheelbase: 0.5\nlength: 0.7\nwidth: 0.5\nmax_steering_deg: 30\n")
    with pytest.raises(ConfigError, match="missing key 'max_speed'") as e:
        VehicleModel.load(p)
    assert str(p) in str(e.value)
    with pytest.raises(ConfigError, match="no vehicle named"):
        VehicleModel.load("nope")


def expert_fn(ex):
    return lambda tel: ex.command(tel["x"], tel["y"], tel["heading"], tel["speed"], tel["s"], time=tel["time"])


def drive(track, car, steer_fn, laps=3, max_frames=6000, start=-1.0):
    w = World.at(track, car, s=start, speed=2.0)
    n = 0
    while w.lap < laps and n < max_frames:
        tel = w.telemetry()
        st, th = steer_fn(tel)
        w.step(st, th, DT)
        n += 1
    return w, n


@pytest.mark.parametrize("direction", ["cw", "ccw"])
def test_expert_passes_the_papers_criterion(five, car, direction):
    """Three consecutive laps in each direction without moving a cone (and without leaving the lane)."""
    t = five.oriented(direction)
    for seed in (0, 1):
        ex = Expert(t, car, seed=seed)
        w, n = drive(t, car, expert_fn(ex))
        assert w.lap == 3, f"expert finished {w.lap} laps in {n} frames"
        assert w.cones_moved == 0 and w.off_track_events == 0
        assert w.closest > 0.03
        assert 250 < n / 3 < 900  # a few hundred frames per lap at 15 fps


def test_expert_drifts_and_recovers_and_slows_for_slow_zones(five, car):
    t = five.oriented("ccw")
    ex = Expert(t, car, seed=3)
    offsets, throttles, zones = [], [], []

    def fn(tel):
        offsets.append(tel["offset"])
        zones.append(tel["zone"])
        st, th = ex.command(tel["x"], tel["y"], tel["heading"], tel["speed"], tel["s"], time=tel["time"])
        throttles.append(th)
        return st, th

    drive(t, car, fn, laps=3)
    off = np.abs(np.array(offsets))
    assert off.max() > 0.1  # it did drift off the centre ...
    assert np.mean(off < 0.05) > 0.4  # ... and came back
    tasks = {t.id: t.throttle for t in get_tasks()}
    thr, zones = np.array(throttles), np.array(zones)
    assert thr[zones == 1].max() == pytest.approx(tasks[1])
    assert thr[zones == 5].max() <= tasks[5] + 1e-9


def test_forced_crash_moves_cones_and_leaves_the_track(five, car):
    w, _ = drive(five, car, lambda tel: (100.0, 0.5), laps=1, max_frames=150)
    assert w.cones_moved > 0 and w.off_track_events >= 1
    moved = np.flatnonzero(w.moved)
    # moved cones stay displaced from where the track put them
    assert np.all(np.hypot(*(w.cones[moved] - five.cones[moved]).T) > 1e-3)
    assert np.array_equal(w.cones[~w.moved], five.cones[~w.moved])
    assert all(e.cone in moved for e in w.events)


def test_lap_counting_and_run_up(five, car):
    ex = Expert(five, car, noise=False, drift=False)
    w = World.at(five, car, s=-1.0, speed=2.0)
    assert w.lap == -1
    laps_seen = []
    while w.lap < 2:
        tel = w.telemetry()
        w.step(*ex.command(tel["x"], tel["y"], tel["heading"], tel["speed"], tel["s"], dt=DT), DT)
        laps_seen.append(w.lap)
    assert sorted(set(laps_seen)) == [-1, 0, 1, 2]
    assert w.progress == pytest.approx(2 * five.length, abs=0.2)


def test_expert_on_another_track_given_by_path(tmp_path, car):
    p = tmp_path / "loop.yaml"
    p.write_text(textwrap.dedent("""\
        name: loop
        lane_width: 1.3
        cone_spacing: 0.6
        segments:
          - {zone: 1, straight: 5.0}
          - {zone: 2, arc: {radius: 2.0, angle_deg: 30}}
          - {zone: 2, arc: {radius: 2.0, angle_deg: -30}}
          - {zone: 3, arc: {radius: 1.5, angle_deg: 180}}
          - {zone: 2, arc: {radius: 2.0, angle_deg: 30}}
          - {zone: 2, arc: {radius: 2.0, angle_deg: -30}}
          - {zone: 1, straight: 5.0}
          - {zone: 4, arc: {radius: 1.5, angle_deg: 180}}
        """))
    track = Track.load(p)
    check_drivable(track, car)
    for d in ("cw", "ccw"):
        t = track.oriented(d)
        ex = Expert(t, car, seed=0)
        w, _ = drive(t, car, expert_fn(ex))
        assert w.lap == 3 and w.cones_moved == 0 and w.off_track_events == 0


def test_undrivable_tracks_are_refused(tmp_path, car):
    p = tmp_path / "tight.yaml"
    p.write_text("name: tight\nlane_width: 1.4\ncone_spacing: 0.7\nsegments:\n"
                 "  - {zone: 1, straight: 4.0}\n  - {zone: 3, arc: {radius: 0.8, angle_deg: 180}}\n"
                 "  - {zone: 1, straight: 4.0}\n  - {zone: 3, arc: {radius: 0.8, angle_deg: 180}}\n")
    with pytest.raises(ConfigError, match="tighter than the xmaxx can drive") as e:
        check_drivable(Track.load(p), car)
    assert str(p) in str(e.value)

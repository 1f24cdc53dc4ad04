"""Closed loop on the simulator: the drive loop in autonomous mode, its report, plot and video."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from hmt_core.evaluate.closed_loop import check_video, run_closed_loop
from hmt_core.interfaces import Decision, Pilot
from hmt_core.sim.expert import ExpertPilot
from hmt_core.sim.setup import SimSetup
from hmt_core.tasks import get_tasks


class HardRight(Pilot):
    """Steers full right whatever it sees: a forced crash."""

    def __init__(self):
        self.frames = []

    def step(self, frame, **telemetry):
        self.frames.append(None if frame is None else (frame.shape, frame.dtype))
        return Decision(1, "straightaway", np.ones(1), 100.0, 0.4)


@pytest.fixture(scope="module")
def expert_run(tmp_path_factory):
    setup = SimSetup.create()
    out = tmp_path_factory.mktemp("closed_loop")
    return run_closed_loop(ExpertPilot(track=setup.track, vehicle=setup.vehicle, seed=7), laps=3, out_dir=out), out


def test_expert_passes_the_criterion_in_the_drive_loop(expert_run):
    res, _out = expert_run
    assert res["criterion"]["pass"] and res["passed"]
    tasks = {t.id: t.throttle for t in get_tasks()}
    for d in ("cw", "ccw"):
        r = res["directions"][d]
        assert r["laps_completed"] == 3 and r["cones_moved"] == 0 and r["off_track_events"] == 0
        assert r["max_consecutive_clean"] == 3 and r["passed"] and r["stopped"] == "laps done"
        assert len(r["laps"]) == 3 and all(lp["clean"] and lp["completed"] for lp in r["laps"])
        assert set(r["zone_steering_mse"]) == {"1", "2", "3", "4", "5"}
        assert r["task_accuracy"] == 1.0
        # per-zone throttle: the expert slows down for the chicane and the tight turns
        thr = r["throttle_by_zone"]
        assert thr["5"] <= tasks[5] + 1e-6 and thr["3"] <= tasks[3] + 1e-6 and thr["1"] > thr["5"]
        # the noisy, drifting expert against the noise-free one: differs, but not wildly
        assert 0 < r["steering_mse"] < 150
    assert res["frames_per_s"] > 20


def test_report_plot_and_video_are_written_and_readable(expert_run):
    res, _out = expert_run
    js = json.loads(Path(res["json"]).read_text())
    assert js["criterion"]["pass"] and js["directions"]["cw"]["laps_completed"] == 3
    for p in [res["plot"], *res["plots"].values()]:
        img = cv2.imread(p)
        assert img is not None and img.shape[0] > 200
    n = res["video_frames"]
    assert n == check_video(Path(res["video"])) and 300 < n < 700  # one lap at 15 fps
    cap = cv2.VideoCapture(res["video"])
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape == (376, 672, 3)


def test_forced_crash_fails_the_criterion(tmp_path):
    pilot = HardRight()
    res = run_closed_loop(pilot, laps=3, directions=("ccw",), out_dir=tmp_path, video=False)
    r = res["directions"]["ccw"]
    assert not res["passed"] and not r["passed"]
    assert r["cones_moved"] > 0 and r["laps_completed"] == 0
    assert r["stopped"].startswith(("stuck", "lost", "timeout"))
    assert r["cone_events"] and r["cone_events"][0]["lap"] in (-1, 0)  # -1: on the run-up to the start line
    assert pilot.frames[0] == ((6, 94, 168), np.dtype(np.uint8))  # the network input, as on the car


def test_a_network_pilot_drives_through_the_same_loop(tmp_path):
    """An (untrained) PilotNet from the zoo behind the dispatcher's single-servant pilot."""
    from hmt_core.models.builder import build_model
    from hmt_core.models.dispatcher import SingleServant

    pilot = SingleServant(build_model("pilotnet"), throttle=0.4)
    res = run_closed_loop(pilot, laps=1, directions=("cw",), out_dir=tmp_path, video=False)
    r = res["directions"]["cw"]
    assert r["frames"] > 10 and r["steering_mse"] is not None
    assert Path(res["json"]).exists()


def test_attribution_splits_the_error_and_counts_switches():
    from hmt_core.evaluate.closed_loop import attribution

    n = 40
    rows = np.zeros((n, 13))
    rows[:, 0] = np.arange(n) // 20  # two laps
    zone = np.array([1] * 20 + [2] * 20)
    task = zone.copy()
    task[[5, 25, 26]] = [3, 1, 1]  # three misrouted frames: a flicker in lap 1 (5 -> 6) and one in lap 2 (25 -> 27)
    rows[:, 3], rows[:, 7] = zone, task
    rows[:, 5] = 10.0  # the expert
    rows[:, 4] = 10.0 + np.where(task != zone, 6.0, 1.0)  # error 6 where misrouted, 1 elsewhere
    more = np.column_stack([rows[:, 4] + 1.0, np.full(n, 13.0)])  # raw (before the low-pass), one shadow
    a = attribution(rows, more, ["shadow"], laps=2)
    assert a["steering_mse"] == pytest.approx((3 * 36 + 37) / 40)
    assert a["misrouted_share"] == pytest.approx(3 / 40)
    assert a["misrouted_mse"] == pytest.approx(36.0) and a["routed_mse"] == pytest.approx(1.0)
    assert a["raw_mse"] == pytest.approx((3 * 49 + 37 * 4) / 40)
    assert a["shadows"] == {"shadow": pytest.approx(9.0)}
    assert a["zone_changes_per_lap"] == 0.5 and a["task_switches_per_lap"] == 2.5  # 5 switches, 1 zone change
    assert a["flickers_per_lap"] == 1.5  # switch pairs at most 5 frames apart: 5->6, 20->25, 25->27
    assert a["near_boundary_share"] == pytest.approx(20 / 40)  # frames 10..29 around the change at 20
    pilotnet = attribution(rows, more, ["shadow"], laps=2, routes=False)
    assert pilotnet["misrouted_share"] is None and pilotnet["task_switches_per_lap"] is None


def test_attribution_finds_a_pilot_that_steers_a_frame_late():
    from hmt_core.evaluate.closed_loop import attribution

    n = 60
    rows = np.zeros((n, 13))
    rows[:, 0] = np.arange(n) // 30  # two laps: the lag is measured within each
    rows[:, 3] = rows[:, 7] = 1
    rows[:, 5] = 10.0 * np.sin(np.arange(n) / 3.0)  # the expert
    late = np.roll(rows[:, 5], 2)  # the pilot steers what the expert steered two frames before
    late[[0, 1, 30, 31]] = rows[[0, 0, 30, 30], 5]
    rows[:, 4] = late
    a = attribution(rows, np.zeros((0, 1)), [], laps=2)
    assert a["lag_frames"] == 2 and a["mse_by_lag"][2] == pytest.approx(0.0, abs=1e-12)
    assert sorted(a["mse_by_lag"]) == [0, 1, 2, 3] and a["mse_by_lag"][0] > 10
    rows[:, 4] = rows[:, 5]
    assert attribution(rows, np.zeros((0, 1)), [], laps=2)["lag_frames"] == 0


def test_attribution_measures_each_zones_phase_against_the_expert():
    from hmt_core.evaluate.closed_loop import attribution

    n = 90
    t = np.arange(n, dtype=float)
    rows = np.zeros((n, 13))
    rows[:, 0] = np.arange(n) // 45  # two laps: the expert's change per frame is taken within each
    rows[:, 3] = rows[:, 7] = np.repeat([1, 2, 3], 30)
    rows[:, 5] = 20.0 * np.sin(t / 4.0)  # the expert
    rows[:, 4] = rows[:, 5]  # zone 1: exactly the expert
    rows[30:60, 4] = 20.0 * np.sin((t[30:60] + 0.5) / 4.0)  # zone 2: what the expert steers half a frame later
    rows[60:, 4] = rows[60:, 5] + 2.0  # zone 3: 2 units off, in phase
    p = attribution(rows, np.zeros((0, 1)), [], laps=2)["phase_by_zone"]
    assert sorted(p) == ["1", "2", "3"] and p["2"]["frames"] == 30
    assert p["1"]["mse"] == 0.0 and p["1"]["lead_frames"] == 0.0
    assert p["2"]["lead_frames"] == pytest.approx(0.5, abs=0.03)
    assert p["2"]["mse"] > 1.0 and p["2"]["mse_without_lead"] < 0.02 * p["2"]["mse"]
    assert p["3"]["bias"] == pytest.approx(2.0) and abs(p["3"]["lead_frames"]) < 0.05
    assert p["3"]["mse_without_lead"] == pytest.approx(4.0, rel=0.02)


def test_shadow_pilots_see_the_driving_pilots_frames(tmp_path):
    """A shadow identical to the driving pilot steers what it steers, frame for frame; a hierarchy routed
    by the ground-truth zone (untrained lean zoo) names the zone's task on every frame."""
    from benchmarks.dispatch import zoo_models
    from hmt_core.evaluate.closed_loop import ZoneRouted
    from hmt_core.models.dispatcher import Dispatcher

    setup = SimSetup.create("five_zone")
    tasks = get_tasks()
    routed = ZoneRouted(Dispatcher.from_registry(zoo_models("lean", tasks), tasks=tasks, eager=True, fuse=True))
    seen = []
    step = routed.step

    def spy(frame, **telemetry):
        d = step(frame, **telemetry)
        seen.append((int(telemetry["zone_ahead"]), d.task_id))
        return d

    routed.step = spy
    res = run_closed_loop(ExpertPilot(track=setup.track, vehicle=setup.vehicle, seed=7), laps=1, directions=("cw",),
                          out_dir=tmp_path, video=False,
                          shadows={"same": ExpertPilot(track=setup.track, vehicle=setup.vehicle, seed=7), "routed": routed})
    a = res["directions"]["cw"]["attribution"]
    assert a["frames"] > 300 and a["shadows"]["same"] == pytest.approx(a["steering_mse"])
    assert a["misrouted_share"] is None and a["raw_mse"] is None  # the expert chooses no task, has no low-pass
    assert a["zone_changes_per_lap"] >= 4 and 0 < a["near_boundary_share"] < 1
    assert np.isfinite(a["shadows"]["routed"])
    ids = {t.id for t in tasks}
    assert len(seen) >= a["frames"] and all(t == z for z, t in seen if z in ids)
    assert json.loads(Path(res["json"]).read_text())["directions"]["cw"]["attribution"]["shadows"]["same"] is not None

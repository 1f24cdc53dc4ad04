"""Tracks that fork and the decision engine (issue 30, the paper's Figure 2): the fork schema and its checks,
the cones where lanes part and merge, the expert on a given route, option-set labels in recorded laps, the
engines (argmax bit for bit, intents, destinations, a plugin's own) and closed loop with intents."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from omegaconf import OmegaConf

from hmt_core.apps.drive import intent_engine
from hmt_core.data.editor import process_folder
from hmt_core.data.frames import FramesFile
from hmt_core.data.laplog import LapReader, mask_tasks
from hmt_core.decision import ENGAGE, ArgmaxEngine, IntentEngine, check_intents, engine_names, make_engine, plan
from hmt_core.drive.hardware import KeyRequest
from hmt_core.drive.monitor import Monitor
from hmt_core.drive.record import record_laps
from hmt_core.errors import ConfigError
from hmt_core.evaluate.closed_loop import run_closed_loop
from hmt_core.hookspecs import hookimpl
from hmt_core.interfaces import Decision, Pilot
from hmt_core.plugins import HmtPluginManager
from hmt_core.sim import configs
from hmt_core.sim.expert import Expert
from hmt_core.sim.setup import SimSetup
from hmt_core.sim.track import Track, find_track_file
from hmt_core.tasks import get_tasks

STRAIGHT, SWERVE = 1, 2


@pytest.fixture(scope="module")
def fork():
    return Track.load("fork")


def _data():
    return configs.read_yaml(find_track_file("fork"))


def _fork_entry(d):
    return next(sd for sd in d["segments"] if "fork" in sd)["fork"]


# --- the schema ------------------------------------------------------------------------------------
def test_the_bundled_fork_track(fork):
    assert [f.name for f in fork.forks] == ["island"] and list(fork.forks[0].routes) == ["straight", "swerve"]
    ccw, cw = fork.oriented("ccw"), fork.oriented("cw")
    assert ccw.route_map() == [{"name": "island", "routes": {"straight": {"task": STRAIGHT, "side": "right"},
                                                             "swerve": {"task": SWERVE, "side": "left"}}}]
    assert cw.route_map()[0]["routes"]["swerve"]["side"] == "right"  # driven the other way the sides swap
    sw = fork.variant({"island": "swerve"})
    assert sw.route == {"island": "swerve"} and sw.length > fork.length  # the swerve is the longer route
    assert sw.cones is fork.cones  # one set of cones, whichever route
    # no cone stands inside either route's lane; cones line the island between the routes
    for v in (fork, sw):
        d = np.sqrt(((fork.cones[:, None] - np.stack([v.x, v.y], 1)[None]) ** 2).sum(-1)).min(1)
        assert d.min() >= fork.lane_width / 2 - 2 * fork.cone_radius
    _, a, b = fork.fork_spans[0]
    island = [c for c in fork.cones if 3.0 < c[0] < 10.0 and 0.5 < c[1] < 1.6]
    assert len(island) >= 6
    with pytest.raises(ConfigError, match=r"fork 'island' has no route 'tunnel' \(routes: straight, swerve\)"):
        fork.variant({"island": "tunnel"})
    with pytest.raises(ConfigError, match=r"no fork 'bridge' on this track"):
        fork.variant({"bridge": "straight"})


def _bad(edit):
    d = _data()
    edit(_fork_entry(d))
    return d


@pytest.mark.parametrize("edit, message", [
    (lambda f: f["routes"].pop("swerve"), r"fork 'island': needs at least two routes .*a fork with 1 route is no fork"),
    (lambda f: f["routes"]["straight"][0].update(straight=8.0),
     r"fork 'island': route 'swerve' ends 1.193 m from where route 'straight' ends .* must rejoin"),
    (lambda f: f["routes"].update(swerve=[{"zone": "swerve", "straight": 9.192533317}]),
     r"routes 'straight' and 'swerve' never part .*their lanes overlap"),
    (lambda f: f["routes"]["straight"][0].update(zone="swerve"),
     r"routes 'straight' and 'swerve' start \(or end\) with the same driving task"),
    (lambda f: f.update(colour="red"), r"fork: unknown key\(s\) \['colour'\]"),
    (lambda f: f["routes"].update({"two words": [{"zone": 1, "straight": 1.0}]}), r"a route name must be a name"),
])
def test_a_bad_fork_is_one_line_naming_the_file(edit, message):
    with pytest.raises(ConfigError, match=message) as e:
        Track.from_mapping(_bad(edit), source="my_fork.yaml")
    assert str(e.value).startswith("my_fork.yaml: ") and "\n" not in str(e.value)


def test_routes_that_cross_each_other_are_refused():
    def cross(f):  # a swerve that comes back onto the straight route in the middle and out again
        f["routes"]["swerve"] = [{"zone": "swerve", "arc": {"radius": 2.0, "angle_deg": a}}
                                 for a in (60, -60, -60, 60) * 2]
        f["routes"]["straight"][0]["straight"] = 4 * 2 * 2.0 * np.sin(np.radians(60))
    with pytest.raises(ConfigError, match=r"come back within .* of each other .* before they rejoin"):
        Track.from_mapping(_bad(cross), source="x.yaml")


# --- driving and recording -------------------------------------------------------------------------
@pytest.mark.parametrize("direction", ["ccw", "cw"])
def test_the_expert_drives_the_route_it_is_given_and_the_world_logs_it(direction):
    setup = SimSetup.create("fork", "xmaxx", "zed")
    plan_ = ["swerve", "straight", "swerve"]
    run = setup.run(direction, routes=plan_)
    w, ex = run.world, run.expert
    seen = set()
    for _ in range(int(3.3 * setup.expected_lap_seconds() * 15)):
        t = w.telemetry()
        seen.add(tuple(t["options"]))
        w.step(*ex.command(t["x"], t["y"], t["heading"], t["speed"], t["s"], time=t["time"]), 1 / 15)
    assert [p.route for p in w.passages][:3] == plan_
    assert w.cones_moved == 0 and w.off_track_events == 0
    assert (STRAIGHT, SWERVE) in seen and (SWERVE,) in seen  # both routes are options before the split


def _labels_by_passage(setup, follow_plan: bool):
    """Drive the expert ccw (the fork half a lap past the start line) on swerve, straight, swerve; per lap: the
    metres from the split to the first swerve label (None: none) and the number of swerve-labelled frames."""
    run = setup.run("ccw", routes=["swerve", "straight", "swerve"], follow_plan=follow_plan)
    w, ex = run.world, run.expert
    split = next(a for name, a, _ in w.track.fork_spans)
    first, count = {}, {}
    for _ in range(int(3.0 * setup.expected_lap_seconds() * 15)):
        t = w.telemetry()
        if w.zone_ahead == SWERVE and 0 <= w.lap <= 2:
            first.setdefault(w.lap, round(w.s - split, 2))
            count[w.lap] = count.get(w.lap, 0) + 1
        w.step(*ex.command(t["x"], t["y"], t["heading"], t["speed"], t["s"], time=t["time"]), 1 / 15)
    return [first.get(k) for k in range(3)], [count.get(k, 0) for k in range(3)], [p.route for p in w.passages]


def test_recorded_zones_at_a_fork_are_the_route_the_expert_drives():
    """Recording (`follow_plan`): the frames are labelled with the route the expert chose, from just before
    the split; without it (a network driving) the world goes by the nearer centreline, which for the first
    metre past the split is still the previous passage's route."""
    setup = SimSetup.create("fork", "xmaxx", "zed")
    first, count, routes = _labels_by_passage(setup, follow_plan=True)
    assert routes[:2] == ["swerve", "straight"]
    assert count[1] == 0  # the straight passage: not one swerve label
    assert all(-0.6 <= first[k] <= 0.0 for k in (0, 2)) and min(count[0], count[2]) > 60
    near, near_count, _ = _labels_by_passage(setup, follow_plan=False)
    assert near_count[1] > 0  # by position: swerve labels on the straight passage (what v4 recorded)
    assert near[2] > 0.3  # and the swerve after a straight passage named late


def test_recorded_laps_carry_the_option_sets_into_the_frames_files(tmp_path):
    laps = record_laps(tmp_path / "laps", 1, track="fork", seed=3, frame_rate=5, progress=False)
    for lap in laps:
        with LapReader(lap) as r:
            opts = [mask_tasks(m) for m in r.array("options")]
            zones = r.array("zone")
        assert [STRAIGHT, SWERVE] in opts and all(int(z) in o for z, o in zip(zones, opts))
        assert sum(len(o) > 1 for o in opts) < len(opts) / 4  # away from the fork: one option
    process_folder(laps, tmp_path / "frames", progress=False)
    with FramesFile(sorted((tmp_path / "frames").iterdir())[0]) as f:
        assert (f.options == 0b110).any() and np.all(f.options & (1 << f.zone.astype(np.int64)))


# --- the engines -----------------------------------------------------------------------------------
def test_argmax_and_an_intent_engine_with_nothing_queued_are_argmax_bit_for_bit(fork):
    probs = np.random.default_rng(0).dirichlet(np.ones(5), size=500).astype(np.float32)
    probs[::7, :2] = 0.45  # ties and near-ties at the fork's tasks
    want = [int(np.argmax(p)) for p in probs]
    for engine in (ArgmaxEngine(), make_engine("argmax", [1, 2, 3, 4, 5], fork.route_map()),
                   IntentEngine([1, 2, 3, 4, 5], fork.route_map()), IntentEngine([1, 2, 3, 4, 5], fork.route_map(), intents=[])):
        assert [engine(p) for p in probs] == want and engine.log == []


def test_an_intent_is_handed_over_at_the_fork_and_consumed_when_the_car_commits(fork):
    e = IntentEngine([1, 2, 3, 4, 5], fork.route_map(), intents=["left", "straight"])
    at_fork = np.array([0.55, 0.40, 0.0, 0.0, 0.05])  # both routes' tasks are options; argmax says straight
    on_straight = np.array([0.9, 0.05, 0.0, 0.0, 0.05])
    assert e(np.array([0.1, 0.0, 0.0, 0.0, 0.9])) == 4  # away from the fork: argmax
    # both routes' tasks for ENGAGE frames in a row: the fork; argmax until then; left (ccw) is the swerve
    assert [e(at_fork) for _ in range(ENGAGE + 3)] == [0] * (ENGAGE - 1) + [1] * 4
    assert [e(on_straight) for _ in range(5)] == [1] * 4 + [0]  # released after RELEASE quiet frames
    assert e.log == [{"passage": 0, "fork": "island", "intended": "swerve"}] and e.queue == ["straight"]
    assert [e(at_fork) for _ in range(ENGAGE)][-1] == 0 and e.log[-1]["intended"] == "straight"


def test_a_zone_boundary_between_two_route_tasks_takes_no_intent(fork):
    """Leaving the swerve for the straightaway after the merge, both are options for a frame or two: no fork
    passage, the queue untouched, argmax throughout; the fork itself then takes the first intent."""
    e = IntentEngine([1, 2, 3, 4, 5], fork.route_map(), intents=["straight", "swerve"])
    on_swerve, on_straight = np.array([0.1, 0.85, 0.0, 0.0, 0.05]), np.array([0.9, 0.05, 0.0, 0.0, 0.05])
    merge = np.array([0.5, 0.45, 0.0, 0.0, 0.05])
    frames = [on_swerve] * 3 + [merge] * (ENGAGE - 1) + [on_straight] * 3 + [merge] + [on_straight] * 3
    assert [e(p) for p in frames] == [int(np.argmax(p)) for p in frames]
    assert e.log == [] and e.queue == ["straight", "swerve"]
    at_fork = np.array([0.40, 0.55, 0.0, 0.0, 0.05])  # argmax the swerve; the intent is the straight
    assert [e(at_fork) for _ in range(ENGAGE)] == [1] * (ENGAGE - 1) + [0]
    assert e.log == [{"passage": 0, "fork": "island", "intended": "straight"}]


def test_bad_intents_and_destinations_are_one_line(fork):
    rm = fork.route_map()
    with pytest.raises(ConfigError, match=r"intents: entry 2 \('tunnel'\) is not a route of fork 'island'.*"
                                          r"\(one of: straight, swerve, left, right, any\)"):
        check_intents(["left", "tunnel"], rm)
    with pytest.raises(ConfigError, match=r"intents: the track has no forks"):
        check_intents(["left"], [])
    with pytest.raises(ConfigError, match=r"destination: 'mars' is not on the track \(routes and named segments: "
                                          r"island.straight, island.swerve, top\)"):
        plan("mars", rm, fork.named_segments())
    assert plan("swerve", rm) == ["swerve"] and plan("island.straight", rm) == ["straight"]
    assert plan("top", rm, fork.named_segments()) == []  # on the main loop: every route gets there
    with pytest.raises(ConfigError, match=r"decision.engine: unknown engine 'oracle' \(registered: argmax, intent"):
        make_engine("oracle", [1, 2], rm)


class _AlwaysFirst:
    def __init__(self, task_ids, route_map, **_):
        self.log = []

    def reset(self):
        pass

    def __call__(self, probs):
        return 0


class _EnginePlugin:
    @hookimpl
    def hmt_decision_engines(self):
        return {"always_first": _AlwaysFirst}


def test_a_plugin_ships_its_own_engine_through_the_same_hook():
    pm = HmtPluginManager(select=[])
    pm.register(_EnginePlugin(), "my_engines")
    assert set(engine_names(pm)) == {"argmax", "intent", "always_first"}
    assert make_engine("always_first", [1, 2, 3], [], pm=pm)(np.array([0.1, 0.8, 0.1])) == 0


# --- closed loop with intents ----------------------------------------------------------------------
class OraclePilot(Pilot):
    """A hierarchy whose MCN is the simulator's option labels (each option equally likely) and whose servants
    are experts on the route of the task it is handed: the decision engine is the only thing that chooses."""

    def __init__(self, track, vehicle, use_decide=True):
        self.tasks = list(get_tasks())
        self.track, self.vehicle = track, vehicle
        self.experts = {}
        if use_decide:
            self.decide = lambda p: int(np.argmax(p))

    def reset(self):
        self.experts = {}

    def step(self, frame, **t):
        ids = [x.id for x in self.tasks]
        probs = np.zeros(len(ids))
        for o in t["options"]:
            probs[ids.index(o)] = 1.0 / len(t["options"])
        probs[ids.index(t["zone_ahead"])] += 1e-3  # argmax: the route the car is on
        k = self.decide(probs) if hasattr(self, "decide") else int(np.argmax(probs))
        task = ids[k]
        direction = t["direction"]
        base = self.track.oriented(direction)
        route = {f["name"]: r for f in base.route_map() for r, info in f["routes"].items() if info["task"] == task}
        key = (direction, tuple(sorted(route.items())))
        if key not in self.experts:
            self.experts[key] = Expert(base.variant(route), self.vehicle, noise=False, drift=False)
        ex = self.experts[key]
        s = ex.track.project(t["x"], t["y"], s_hint=t["s"])[0]
        steering, throttle = ex.command(t["x"], t["y"], t["heading"], t["speed"], s, time=t["time"])
        return Decision(task, self.tasks[k].name, probs, steering, throttle, {})


def test_closed_loop_follows_random_intents_and_reports_every_fork_passage(tmp_path):
    setup = SimSetup.create("fork", "xmaxx", "zed")
    pilot = OraclePilot(setup.track, setup.vehicle)
    r = run_closed_loop(pilot, track="fork", laps=2, out_dir=tmp_path / "h", video=False, intents="random", seed=4)
    for d in ("cw", "ccw"):
        fp = r["directions"][d]["fork_passages"]
        assert fp["with_intent"] >= 2 and fp["followed_share"] == 1.0 and fp["followed"] == fp["with_intent"]
        assert r["directions"][d]["cones_moved"] == 0
    intended = [p["intended"] for d in ("cw", "ccw") for p in r["directions"][d]["fork_passages"]["passages"]]
    assert {"straight", "swerve"} <= set(intended)  # the seeded draw picks both
    assert pilot.decide(np.array([0.2, 0.8])) == 1  # the pilot's own hook is back after the run

    base = OraclePilot(setup.track, setup.vehicle, use_decide=False)  # no decision hook: PilotNet's case
    r2 = run_closed_loop(base, track="fork", laps=1, out_dir=tmp_path / "p", video=False, intents="random",
                         directions=["ccw"])
    fp = r2["directions"]["ccw"]["fork_passages"]
    assert fp["with_intent"] == 0 and fp["followed_share"] is None and sum(fp["taken"].values()) >= 1


def test_with_no_intent_the_plain_track_closed_loop_is_unchanged(tmp_path):
    """On a track without forks nothing of the fork machinery runs: no passages, no engine."""
    setup = SimSetup.create("five_zone", "xmaxx", "zed")
    pilot = OraclePilot(setup.track, setup.vehicle)
    r = run_closed_loop(pilot, track="five_zone", laps=1, out_dir=tmp_path, video=False, directions=["ccw"])
    assert "fork_passages" not in r["directions"]["ccw"] and r["directions"]["ccw"]["cones_moved"] == 0


# --- the commands ----------------------------------------------------------------------------------
def _hmt(*args):
    return subprocess.run([sys.executable, "-m", "hmt_core.drive", *args], capture_output=True, text=True, timeout=600)


def test_hmt_drive_takes_the_intended_routes_and_bad_intents_are_one_line():
    r = _hmt("sim.track=fork", "intents=[left]", "sim.laps=1", "sim.direction=cw", "profile=false")
    assert r.returncode == 0, r.stderr
    assert "fork passages (taken route): island straight (lap 0)" in r.stdout  # driven cw, the left route is the straight
    assert "cones moved 0, off-track events 0" in r.stdout
    for args, line in ((["sim.track=fork", "intents=[tunnel]"],
                        "error: intents: entry 1 ('tunnel') is not a route of fork 'island'"),
                       (["destination=mars"], "error: destination: 'mars' is not on the track"),
                       (["intents=[left]"], "error: intents: the track has no forks")):
        r = _hmt(*args)
        assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith(line), r.stderr


def test_keyboard_intents_queue_for_the_next_fork_and_leave_the_mode(fork, capsys):
    engine = IntentEngine([1, 2, 3, 4, 5], fork.route_map())
    r, w = os.pipe()
    with os.fdopen(r) as stream:
        keys = KeyRequest("autonomous", stream=stream, on_intent=engine.push)
        os.write(w, b"e\n")
        assert keys.desired(None) == "autonomous"
        os.write(w, b"i left\ni tunnel\ni straight\n")
        assert keys.desired(None) == "autonomous"  # intents do not touch the mode
        os.write(w, b"x\n")
        assert keys.desired(None) == "manual"  # any other line is manual, as ever
    os.close(w)
    assert engine.queue == ["left", "straight"]
    out = capsys.readouterr().out
    assert "intent queued: left" in out and "warning: intent: 'tunnel' is not a route of this track" in out
    assert [engine(np.array([0.55, 0.40, 0.0, 0.0, 0.05])) for _ in range(ENGAGE)][-1] == 1  # ccw: left is the swerve


def test_the_live_page_gets_a_next_intent_row_that_queues_for_the_next_fork(fork):
    setup = SimSetup.create("fork", "xmaxx", "zed")
    pilot = OraclePilot(setup.track, setup.vehicle)
    monitor = Monitor("127.0.0.1", 0)  # not started: only its controls are used here
    engine = intent_engine(OmegaConf.create({"pilot": "expert"}), pilot, fork.oriented("ccw"), None, None, monitor)
    assert pilot.decide is engine and engine.queue == []
    row = monitor.controls["intent"]
    assert set(row.choices) == {"straight", "swerve", "left", "right"}
    row.handler("left")
    assert engine.queue == ["left"] and row.current() == "left"
    assert [engine(np.array([0.55, 0.40, 0.0, 0.0, 0.05])) for _ in range(ENGAGE)][-1] == 1  # ccw: left is the swerve
    assert intent_engine(OmegaConf.create({"pilot": "expert"}), pilot, Track.load("five_zone"), None, None, monitor) is None


def test_a_passage_the_car_never_completed_counts_as_not_followed():
    """The engine decided a passage (intent swerve) but the run ended there (the car left the lane before it
    committed): the passage is reported with no route taken and is not followed, once; what the engine
    decided after that, the lost car's options flickering off the track, is no passage."""
    from types import SimpleNamespace

    from hmt_core.evaluate.closed_loop import fork_passages
    from hmt_core.evaluate.report import fork_lines

    world = SimpleNamespace(lap=3, passages=[SimpleNamespace(fork="island", lap=k, route="straight") for k in range(3)])
    engine = SimpleNamespace(log=[{"passage": k, "fork": "island", "intended": i}
                                  for k, i in enumerate(["straight", "straight", "straight", "swerve", "swerve",
                                                         "straight"])])
    assert fork_passages(world, engine)["with_intent"] == 3  # all laps driven: the last is the next lap's
    fp = fork_passages(world, engine, ended_early=True)
    assert fp["with_intent"] == 4 and fp["followed"] == 3 and fp["followed_share"] == 0.75
    assert fp["passages"][-1] == {"fork": "island", "lap": 3, "taken": None, "intended": "swerve"}
    assert fp["taken"] == {"straight": 3} and fp["unfinished"] == 1
    line = fork_lines("hierarchical", {"directions": {"ccw": {"fork_passages": fp}}})[0]
    assert "3/4 passages (75.0%)" in line and "1 not completed" in line

"""Procedural tracks (issue 29): `hmt sim generate` writes closed tracks in the track schema from the
plugins' segment generators (hook ``hmt_segment_generators``), byte-identical per seed, each one passing
the track validator and driven clean by the expert; the example plugin's hairpin generates too; bad
parameters are one line and exit 2."""
from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest
import yaml
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig

from hmt_core import hookimpl
from hmt_core.apps import sim as sim_app
from hmt_core.errors import ConfigError
from hmt_core.plugins import HmtPluginManager
from hmt_core.sim.generate import GenParams, generate_tracks, generated_set, segment_generators
from hmt_core.sim.setup import SimSetup
from hmt_core.sim.track import Track
from hmt_core.sim.vehicle import VehicleModel
from hmt_core.sim.world import check_drivable
from hmt_core.tasks import DrivingTask, get_tasks

ROOT = Path(__file__).resolve().parents[1]
HMT = str(Path(sys.executable).with_name("hmt"))
SHORT = GenParams(pieces=(5, 6), straight=(1.5, 2.5))  # ~30 m laps: quick to drive


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_the_same_seed_writes_byte_identical_tracks_and_another_seed_others(tmp_path):
    a = generate_tracks(4, 11, tmp_path / "a")
    generate_tracks(4, 11, tmp_path / "b")
    generate_tracks(4, 12, tmp_path / "c")
    assert [p.name for p in a] == [f"gen_s11_{k:03d}.yaml" for k in range(4)]
    assert _files(tmp_path / "a") == _files(tmp_path / "b")
    other = _files(tmp_path / "c")
    assert len(set(other.values())) == 4 and not set(other.values()) & set(_files(tmp_path / "a").values())


def test_every_generated_track_is_a_valid_closed_loop_of_every_task(tmp_path):
    vehicle = VehicleModel.load("xmaxx")
    p = GenParams(lane_width=(1.2, 1.7), min_radius=1.3)
    paths = generate_tracks(20, 3, tmp_path, p)
    tasks = get_tasks()
    lanes, zone_orders = set(), set()
    for path in paths:
        t = Track.load(path)  # the validator: closes, no crossing, lanes apart, known zones, limits
        check_drivable(t, vehicle)
        assert set(t.zone_lengths()) == set(tasks.ids)  # every registered (generating) task is on it
        assert 1.2 <= t.lane_width <= 1.7
        assert all(sg.radius is None or p.min_radius - 1e-3 <= sg.radius <= p.max_radius for sg in t.segments)
        assert math.isclose(abs(math.degrees(sum(sg.angle for sg in t.segments))), 360.0, abs_tol=0.01)
        assert t.segments[0].radius is None and t.zone[0] == tasks.by_name("straightaway").id  # start line
        lanes.add(t.lane_width)
        zone_orders.add(tuple(z for _, _, z in t.zone_spans()))
    assert len(lanes) > 10 and len(zone_orders) > 10  # the geometry and the order really vary


def expert_lap(setup: SimSetup, direction: str, limit_s: float = 200.0) -> dict:
    """The expert drives one lap of the simulator's world (its physics, cones and lap counting; the
    camera, which the expert does not look at, is left out: `run_closed_loop` adds only rendering)."""
    run = setup.run(direction)
    w = run.world
    while True:
        tel = w.telemetry()
        if tel["lap"] >= 1 or tel["time"] > limit_s:
            return tel
        steering, throttle = run.expert.command(tel["x"], tel["y"], tel["heading"], tel["speed"], tel["s"],
                                                time=tel["time"])
        w.step(steering, throttle, 1 / 15)


def test_the_expert_drives_generated_tracks_both_ways_without_moving_a_cone(tmp_path):
    for seed, params in ((21, SHORT), (22, GenParams(lane_width=(1.2, 1.3), min_radius=1.3, pieces=(5, 6),
                                                     straight=(1.5, 2.5)))):
        for path in generate_tracks(2, seed, tmp_path / str(seed), params):
            setup = SimSetup.create(path, seed=seed)
            for d in ("cw", "ccw"):
                tel = expert_lap(setup, d)
                assert tel["lap"] >= 1, (path, d, tel)
                assert tel["cones_moved"] == 0 and tel["off_track_events"] == 0, (path, d, tel)


def _plugin(**hooks):
    mod = types.SimpleNamespace()
    for name, fn in hooks.items():
        setattr(mod, name, hookimpl(fn))
    return mod


def _ramp(rng, limits):
    return [{"arc": {"radius": 3.21, "angle_deg": -17.0}}, {"arc": {"radius": 3.21, "angle_deg": 17.0}}]


def test_a_plugins_generator_puts_its_task_on_the_tracks(tmp_path):
    """The generators come through the hook: the zoo's five, and a plugin's task with its own."""
    plain = HmtPluginManager("zoo")
    assert [get_tasks(plain).by_id(i).name for i in segment_generators(plain)] == [
        "straightaway", "swerve", "tight_turn", "gradual_turn", "chicane"]
    assert {pl for pl, _ in segment_generators(plain).values()} == {"zoo"}
    pm = HmtPluginManager("zoo")
    pm.register(_plugin(hmt_driving_tasks=lambda: [DrivingTask(7, "ramp", 0.5, "k", "srn_zone2")],
                        hmt_segment_generators=lambda: {"ramp": _ramp}), "ramps")
    without = generate_tracks(2, 5, tmp_path / "without", select=plain)
    with_ = generate_tracks(2, 5, tmp_path / "with", select=pm)
    for path in with_:
        text = path.read_text()
        assert "{zone: ramp, arc: {radius: 3.21, angle_deg: -17.0}}" in text
        t = Track.load(path, tasks=get_tasks(pm))
        assert 7 in t.zone_lengths()
    assert all("ramp" not in p.read_text() for p in without)
    assert _files(tmp_path / "with") != _files(tmp_path / "without")
    # only some tasks: tasks=[...]
    only = generate_tracks(1, 5, tmp_path / "only", select=pm, tasks=["straightaway", "ramp", "tight_turn"])
    assert set(Track.load(only[0], tasks=get_tasks(pm)).zone_lengths()) == {1, 3, 7}


def test_generator_conflicts_and_unknown_tasks_name_the_plugin():
    pm = HmtPluginManager("zoo")
    pm.register(_plugin(hmt_segment_generators=lambda: {"swerve": _ramp}), "rival")
    with pytest.raises(ConfigError, match="'swerve' has two segment generators: plugin 'rival' and plugin 'zoo'"):
        segment_generators(pm)
    pm = HmtPluginManager("zoo")
    pm.register(_plugin(hmt_segment_generators=lambda: {"drift": _ramp}), "drifter")
    with pytest.raises(ConfigError, match="plugin 'drifter' generates segments of 'drift', which is no registered"):
        segment_generators(pm)


def test_the_example_plugins_hairpin_generates(tmp_path):
    """With the example plugin's entry point on the path, `hmt sim generate` puts hairpins on the tracks
    (its generator, its zone name); without the plugin such a track names an unknown zone."""
    # installed as a third party's plugin is (pip, entry points) into a private folder: not the source folder,
    # whose entry-point metadata exists only where another test's build left it
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--target", str(site), str(ROOT / "plugins" / "hmt_example_hairpin")], check=True, capture_output=True)
    env = {**os.environ, "PYTHONPATH": str(site)}
    env.pop("HMT_PLUGINS", None)
    r = subprocess.run([HMT, "sim", "generate", "n=2", "seed=4", f"out={tmp_path / 'hp'}"], capture_output=True,
                       text=True, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "2 tracks in" in r.stdout and "checked by the track validator" in r.stdout
    for path in sorted((tmp_path / "hp").iterdir()):
        text = path.read_text()
        assert "zone: hairpin" in text
        assert text.count("zone: hairpin") % 3 == 0  # a bulb hairpin is three arcs
        with pytest.raises(ConfigError, match="unknown zone 'hairpin'"):
            Track.load(path)  # this process has no hairpin plugin


def run_app(args: list[str], cwd: Path) -> tuple[int, str, str]:
    """`hmt sim <args>` in process (real Hydra composition), as tests/test_faults.py runs the apps."""
    old_argv, old_cwd = sys.argv, os.getcwd()
    out, err = io.StringIO(), io.StringIO()
    GlobalHydra.instance().clear()
    sys.argv = ["hmt sim", *args]
    code = 0
    try:
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                sim_app.main()
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv = old_argv
        os.chdir(old_cwd)
        GlobalHydra.instance().clear()
        HydraConfig.instance().cfg = None
        for logger in (logging.getLogger(), *[logging.getLogger(n) for n in logging.root.manager.loggerDict]):
            for h in list(getattr(logger, "handlers", [])):
                logger.removeHandler(h)
                h.close()
    return code, out.getvalue(), err.getvalue()


@pytest.mark.parametrize("args, says", [
    (["lane_width=0.7"], "error: lane_width: 0.7 m is narrower than the xmaxx can drive"),
    (["lane_width=[0.9,0.8]"], "error: lane_width: low 0.9 is above high 0.8"),
    (["min_radius=0.5"], "error: min_radius: 0.5 m is tighter than the xmaxx can turn (minimum turning radius 0.90 m"),
    (["lane_width=[1.3,3.0]", "min_radius=1.2"], "error: min_radius: 1.2 m folds the inner cone row of a 3 m lane"),
    (["max_radius=1.0"], "error: max_radius: must be between min_radius (1.4 m)"),
    (["n=0"], "error: n: must be >= 1 track, got 0"),
    (["pieces=[1,1]"], "error: pieces: a track needs at least 2 pieces"),
    (["straight=[0,2]"], "error: straight: lengths must be > 0 m"),
    (["tasks=[straightaway,nope]"], "error: tasks: unknown driving task(s) ['nope']"),
    (["tasks=[chicane]"], "error: tasks: a generated track needs a task whose pieces are straight"),
    (["straight=[1.5,1.5]", "max_tries=2"], "error: max_tries: no valid closed track in 2 tries"),
    (["seed=-1"], "error: seed: must be >= 0, got -1"),
    (["prefix='a b'"], "error: prefix: must be letters, digits"),
    (["n=abc"], "error: n: Value 'abc' of type 'str' could not be converted to int"),
    (["nn=2"], "error: nn: unknown key (did you mean 'n'?"),
    (["ranges={tight_turn: {radiuss: [1.3, 1.5]}}"],
     "error: ranges.tight_turn: the generator of plugin 'zoo' reads no radiuss (it reads: angle_deg, radius)"),
    (["ranges={hairpin: {radius: [1.3, 1.5]}}"], "error: ranges: 'hairpin' is no driving task generated here"),
    (["ranges={swerve: {radius: [2.0, 1.5]}}"], "error: ranges.swerve.radius: must be [low, high] numbers with low <= high"),
    (["ranges={swerve: 2}"], "error: ranges.swerve: must map keys to [low, high], got 2"),
])
def test_bad_parameters_are_one_line_and_exit_2(tmp_path, args, says):
    code, out, err = run_app(["generate", f"out={tmp_path / 'out'}", *args], tmp_path)
    assert code == 2 and err.startswith(says) and len(err.strip().splitlines()) == 1, (code, err)
    assert not (tmp_path / "out").exists() and list(tmp_path.iterdir()) == []  # nothing written


def test_the_cli_refuses_a_non_empty_folder_unless_overwrite(tmp_path):
    out = tmp_path / "tracks"
    out.mkdir()
    (out / "mine.yaml").write_text("name: mine\n")
    r = subprocess.run([HMT, "sim", "generate", "n=1", f"out={out}"], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stderr.startswith(f"error: {out}: the output folder is not empty (overwrite=true")
    assert sorted(p.name for p in out.iterdir()) == ["mine.yaml"]
    code, stdout, err = run_app(["generate", "n=1", f"out={out}", "overwrite=true", "seed=2"], tmp_path)
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["gen_s2_000.yaml", "mine.yaml"]
    assert (out / "mine.yaml").read_text() == "name: mine\n" and "1 tracks in" in stdout


def _arcs(folder: Path, zone: str) -> list[tuple[float, float]]:
    """(radius, lane width) of every arc of one zone on the tracks of a folder."""
    out = []
    for f in sorted(folder.glob("*.yaml")):
        data = yaml.safe_load(f.read_text())
        out += [(s["arc"]["radius"], data["lane_width"]) for s in data["segments"] if s["zone"] == zone and "arc" in s]
    return out


def test_a_sets_ranges_move_one_tasks_draws_and_leave_the_rest_as_they_were(tmp_path):
    """`ranges` narrows a task's own draws: tight turns within [1.25, 1.55] m (never closer than the lanes
    either side allow) where they were 1.4-1.9, every track still valid and drivable; the other tasks keep
    their ranges; `ranges: {}` is the default, byte for byte."""
    five = ["straightaway", "swerve", "tight_turn", "gradual_turn", "chicane"]
    generate_tracks(4, 5, tmp_path / "plain", tasks=five)
    generate_tracks(4, 5, tmp_path / "same", GenParams(ranges={}), tasks=five)
    assert _files(tmp_path / "plain") == _files(tmp_path / "same") and len(_files(tmp_path / "same")) == 4
    generate_tracks(4, 5, tmp_path / "tight", GenParams(min_radius=1.2, ranges={"tight_turn": {"radius": [1.25, 1.55]}}),
                    tasks=five)
    before, after = _arcs(tmp_path / "plain", "tight_turn"), _arcs(tmp_path / "tight", "tight_turn")
    assert len(before) >= 4 and len(after) >= 4
    assert all(1.4 - 1e-3 <= r <= 1.9 * 1.25 for r, _ in before) and max(r for r, _ in before) > 1.55
    assert all(max(1.25, 0.6 * lane + 0.06 + 0.4) - 1e-3 <= r <= 1.55 + 1e-3 for r, lane in after)
    assert min(r for r, _ in after) < 1.4
    for zone, lo, hi in (("swerve", 1.5, 2.6), ("chicane", 1.5, 2.0)):  # arcs under 60 deg: never resized
        assert all(lo - 1e-3 <= r <= hi + 1e-3 for r, _ in _arcs(tmp_path / "tight", zone))
    v = VehicleModel.load("xmaxx")
    for f in sorted((tmp_path / "tight").glob("*.yaml")):
        check_drivable(Track.load(str(f)), v)  # raises if the car cannot drive it


def test_a_generated_set_in_a_data_config_takes_ranges(tmp_path):
    from_set = generated_set({"generated": 2, "seed": 5, "min_radius": 1.2,
                              "ranges": {"tight_turn": {"radius": [1.25, 1.3]}}}, tmp_path)
    assert len(from_set) == 2 and from_set[0].parent.name.startswith("gen_s5_n2-")
    radii = _arcs(from_set[0].parent, "tight_turn")
    assert radii and all(r <= 1.3 * 1.25 + 1e-3 for r, _ in radii)
    with pytest.raises(ConfigError, match=r"^data.track: ranges.tight_turn.radius: must be \[low, high\]"):
        generated_set({"generated": 1, "seed": 9, "ranges": {"tight_turn": {"radius": [1.3]}}}, tmp_path, "data.track")

"""The held-out-track benchmark (issue 29): `hmt evaluate tracks=[...]` drives real (untrained) checkpoints
closed loop on generated tracks and prints, per track, pilot and direction, laps clean, cones moved, MCN
accuracy against the track's zone labels and steering MSE against the noise-free expert."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hmt_core.models.builder import build_model
from hmt_core.models.checkpoint import save_checkpoint
from hmt_core.sim.generate import GenParams, generate_tracks
from hmt_core.tasks import get_tasks

from conftest import randomize_head

HMT = str(Path(sys.executable).with_name("hmt"))
# one torch thread: the per-frame step of small networks is fastest so on a shared machine
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("tracks_bench")
    ck = root / "checkpoints"
    ck.mkdir()
    for i, n in enumerate(["mcn", *get_tasks().servants(), "pilotnet"]):
        save_checkpoint(randomize_head(build_model(n), std=0.05, seed=i), ck / f"{n}.safetensors")
    tracks = generate_tracks(2, 8, root / "tracks", GenParams(pieces=(5, 6), straight=(1.5, 2.5)))
    out = root / "report"
    r = subprocess.run([HMT, "evaluate", f"checkpoints={ck}", f"tracks=[{tracks[0]},{tracks[1]}]",
                        "closed_loop.laps=1", "closed_loop.video=false", f"out_dir={out}"],
                       capture_output=True, text=True, cwd=root, env=ENV)
    return root, ck, tracks, out, r


def test_the_table_has_a_row_per_track_pilot_and_direction(bench):
    root, ck, tracks, out, r = bench
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.strip().splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("track "))
    assert "laps clean" in lines[head] and "MCN acc" in lines[head] and "steering MSE vs expert" in lines[head]
    rows = [line.split() for line in lines[head + 1:head + 9]]
    names = [t.stem for t in tracks]
    assert [(c[0], c[1], c[2]) for c in rows] == [(t, p, d) for t in names for p in ("hierarchical", "pilotnet")
                                                  for d in ("cw", "ccw")]
    assert lines[-1] == f"held-out-track benchmark: {out / 'tracks.md'}"
    md = (out / "tracks.md").read_text()
    assert md.count("| hierarchical |") == 4 and md.count("| pilotnet |") == 4


def test_the_figures_are_finite_in_range_and_those_of_the_closed_loop_runs(bench):
    root, ck, tracks, out, r = bench
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "tracks.json").read_text())
    assert res["laps"] == 1 and res["directions"] == ["cw", "ccw"] and len(res["rows"]) == 8
    assert res["tracks"] == {t.stem: str(t) for t in tracks}
    for row in res["rows"]:
        assert 0 <= row["laps_clean"] <= row["laps"] == 1 and row["laps_clean"] <= row["laps_completed"]
        assert isinstance(row["cones_moved"], int) and row["cones_moved"] >= 0
        assert math.isfinite(row["steering_mse"]) and 0 <= row["steering_mse"] <= 200 ** 2
        if row["pilot"] == "hierarchical":
            assert 0.0 <= row["task_accuracy"] <= 1.0
        else:
            assert row["task_accuracy"] is None  # PilotNet names no task
        # the row is the closed-loop run's own report on that track
        run = json.loads(Path(res["runs"][row["track"]][row["pilot"]]).read_text())
        assert run["track_file"] == res["tracks"][row["track"]]
        d = run["directions"][row["direction"]]
        assert row["cones_moved"] == d["cones_moved"] and row["steering_mse"] == pytest.approx(d["steering_mse"])
        if row["pilot"] == "hierarchical":
            assert row["task_accuracy"] == pytest.approx(d["task_accuracy"])
    # the two pilots are different networks: their steering differs somewhere
    by = {(x["track"], x["direction"], x["pilot"]): x["steering_mse"] for x in res["rows"]}
    assert any(by[(t, d, "hierarchical")] != by[(t, d, "pilotnet")] for t, d, _ in by)


def test_the_overall_figures_pool_every_track_by_its_frames(bench):
    root, ck, tracks, out, r = bench
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "tracks.json").read_text())
    for pilot, o in res["overall"].items():
        mine = [x for x in res["rows"] if x["pilot"] == pilot]
        clean = {t.stem for t in tracks if all(x["laps_clean"] == x["laps"] for x in mine if x["track"] == t.stem)}
        assert o["tracks"] == 2 and o["tracks_clean"] == len(clean)
        for d, v in o["directions"].items():
            rd = [x for x in mine if x["direction"] == d]
            assert v["frames"] == sum(x["frames"] for x in rd) > 0
            assert v["laps_clean"] == sum(x["laps_clean"] for x in rd) and v["laps"] == 2
            assert v["steering_mse"] == pytest.approx(sum(x["steering_mse"] * x["frames"] for x in rd) / v["frames"])
            if pilot == "hierarchical":
                assert v["task_accuracy"] == pytest.approx(sum(x["task_accuracy"] * x["frames"] for x in rd) / v["frames"])
            else:
                assert v["task_accuracy"] is None
        line = f"over all 2 tracks, {pilot}: every lap clean on {o['tracks_clean']} of 2; cw: laps clean"
        assert line in r.stdout and line in (out / "tracks.md").read_text()


def test_two_workers_drive_the_same_runs(bench, tmp_path):
    root, ck, tracks, out, r = bench
    two = tmp_path / "two"
    r2 = subprocess.run([HMT, "evaluate", f"checkpoints={ck}", f"tracks=[{tracks[0]},{tracks[1]}]",
                         "closed_loop.laps=1", "closed_loop.video=false", "closed_loop.workers=2", f"out_dir={two}"],
                        capture_output=True, text=True, cwd=root, env=ENV)
    assert r2.returncode == 0, r2.stderr[-3000:]
    one, both = (json.loads((o / "tracks.json").read_text()) for o in (out, two))
    assert both["rows"] == one["rows"] and both["overall"] == one["overall"]  # every figure, to the last digit
    assert all(Path(p).is_file() and Path(p).is_relative_to(two) for runs in both["runs"].values() for p in runs.values())


def test_zone_routed_drives_the_servants_on_the_true_zone_at_its_tasks_throttle(bench, tmp_path):
    """closed_loop.zone_routed=true: a third pilot, the hierarchy's servants routed by each frame's true zone
    (a perfect MCN): its task is the zone on every frame, its throttle in each zone that task's."""
    root, ck, tracks, out, r = bench
    rep = tmp_path / "routed"
    r2 = subprocess.run([HMT, "evaluate", f"checkpoints={ck}", f"tracks=[{tracks[0]}]", "closed_loop.laps=1",
                         "closed_loop.video=false", "closed_loop.baseline=false", "closed_loop.zone_routed=true",
                         f"out_dir={rep}"], capture_output=True, text=True, cwd=root, env=ENV)
    assert r2.returncode == 0, r2.stderr[-3000:]
    res = json.loads((rep / "tracks.json").read_text())
    assert [(x["pilot"], x["direction"]) for x in res["rows"]] == [(p, d) for p in ("hierarchical", "zone_routed")
                                                                   for d in ("cw", "ccw")]
    throttle = {str(t.id): t.throttle for t in get_tasks()}
    run = json.loads(Path(res["runs"][tracks[0].stem]["zone_routed"]).read_text())
    for d, v in run["directions"].items():
        assert v["task_accuracy"] == 1.0 and v["throttle_by_zone"]
        assert all(v["throttle_by_zone"][z] == pytest.approx(throttle[z]) for z in v["throttle_by_zone"]), d
    assert all(x["task_accuracy"] == 1.0 for x in res["rows"] if x["pilot"] == "zone_routed")
    # the hierarchy's own run is the benchmark's: routed by its MCN, not by the zone
    assert [x for x in res["rows"] if x["pilot"] == "hierarchical"] == \
        [x for x in json.loads((out / "tracks.json").read_text())["rows"]
         if x["pilot"] == "hierarchical" and x["track"] == tracks[0].stem]


def test_a_bad_track_is_one_line_before_anything_drives(bench, tmp_path):
    root, ck, tracks, out, r = bench
    r = subprocess.run([HMT, "evaluate", f"checkpoints={ck}", f"tracks=[{tracks[0]},no_such_track]",
                        f"out_dir={tmp_path / 'rep'}"], capture_output=True, text=True, cwd=tmp_path, env=ENV)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stderr.startswith("error: no track named 'no_such_track'")
    assert not (tmp_path / "rep").exists()
    r = subprocess.run([HMT, "evaluate", f"checkpoints={ck}", f"tracks=[{tracks[0]}]", "closed_loop.workers=0",
                        f"out_dir={tmp_path / 'rep0'}"], capture_output=True, text=True, cwd=tmp_path, env=ENV)
    assert r.returncode == 2 and r.stderr.strip() == "error: closed_loop.workers: must be a number of processes >= 1, got 0"

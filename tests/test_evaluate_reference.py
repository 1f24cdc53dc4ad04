"""Offline against the noise-free expert (`hmt_core.evaluate.reference`, `hmt evaluate expert_reference.laps=N`):
fresh simulator laps driven as a recording is, each servant on its zone's frames against the noise-free command."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hmt_core.evaluate.reference import fresh_laps, reference_lines, reference_report, whole_lap_text
from hmt_core.models.builder import build_model
from hmt_core.models.checkpoint import save_checkpoint
from hmt_core.models.dispatcher import Dispatcher
from hmt_core.tasks import get_tasks

from conftest import randomize_head

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "expert_reference.py"


@pytest.fixture(scope="module")
def laps():
    return fresh_laps("five_zone", seed=3, laps=1)


@pytest.fixture(scope="module")
def models():
    names = ["mcn", *get_tasks().servants(), "pilotnet"]
    return {n: randomize_head(build_model(n), std=0.05, seed=i).eval() for i, n in enumerate(names)}


def test_fresh_laps_keep_the_given_and_the_noise_free_steering(laps):
    assert sorted(laps) == ["ccw", "cw"]
    for v in laps.values():
        n = len(v["zone"])
        assert n > 300 and v["x"].shape[0] == n and v["x"].dtype == np.uint8 and v["x"].shape[1] == 6
        assert set(np.unique(v["lap"])) == {0}
        assert set(np.unique(v["zone"])) >= {1, 2, 3, 4, 5}
        # the expert's noise and hands: the given steering is close to the command, never equal to it
        gap = v["recorded"] - v["expert"]
        assert 1.0 < float(np.mean(gap ** 2)) < 100.0 and np.std(v["expert"]) > 10.0


def test_the_recorded_steering_is_late_by_the_hands_lag(laps, models):
    res = reference_report(models, get_tasks(), laps)
    for d in ("cw", "ccw"):
        # hand_tau = 0.08 s at the camera's 15 fps: a first-order lag of 1.2 frames, less at the chicane's pace
        assert 0.3 < res["recorded"][d]["late_frames"] < 1.5, res["recorded"][d]


def test_each_servant_is_scored_on_its_zone_against_the_command(laps, models):
    tasks = get_tasks()
    res = reference_report(models, tasks, laps)
    assert list(res["servants"]) == [*tasks.servants(), "pilotnet"]
    disp = Dispatcher.from_registry(models, classifier="mcn", tasks=tasks)
    for t in tasks:
        r = res["servants"][t.servant]
        err = []
        for v in laps.values():
            rows = np.flatnonzero(v["zone"] == t.id)
            err.append(disp.servant_lap(t.id, v["x"], rows=rows) - v["expert"][rows])  # the low-pass per run
        err = np.concatenate(err)
        assert r["frames"] == len(err)
        assert r["mse"] == pytest.approx(float(np.mean(err ** 2)), rel=1e-5)
        assert r["mse_without_lead"] <= r["mse"] + 1e-9 and "pilotnet_mse" in r
        if round(r["smoothing"], 1) == r["smoothing"]:  # the fit's grid holds the checkpoint's value
            assert r["best_smoothing_mse"] <= r["mse"] * (1 + 1e-5)
    assert res["servants"]["pilotnet"]["frames"] == sum(len(v["zone"]) for v in laps.values())
    lines = reference_lines(res)
    assert sum(line.startswith("| srn_zone") for line in lines) == 5 and "frames late" in lines[0]


def test_the_whole_lap_scores_the_hierarchy_and_pilotnet_on_every_frame(laps, models):
    tasks = get_tasks()
    assert "whole_lap" not in reference_report(models, tasks, laps)
    disp = Dispatcher.from_registry(models, classifier="mcn", tasks=tasks)
    res = reference_report(models, tasks, laps, dispatcher=disp)
    assert sorted(res["whole_lap"]) == ["ccw", "cw"]
    for d, r in res["whole_lap"].items():
        v = laps[d]
        steer = disp.run_lap(v["x"])["steering"]
        assert r["hierarchical_mse"] == pytest.approx(float(np.mean((steer - v["expert"]) ** 2)), rel=1e-6)
    # PilotNet's whole lap, per direction, is its every-frame row of the table, frame-weighted
    n = {d: len(v["zone"]) for d, v in laps.items()}
    pooled = sum(r["pilotnet_mse"] * n[d] for d, r in res["whole_lap"].items()) / sum(n.values())
    assert pooled == pytest.approx(res["servants"]["pilotnet"]["mse"], rel=1e-5)
    assert any(line.startswith("Whole lap against the noise-free command") for line in reference_lines(res))


def test_a_negative_lap_count_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hmt_core.evaluate", f"checkpoints={tmp_path}", "tracking.enabled=false",
                        "expert_reference.laps=-1"], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "expert_reference.laps" in lines[0] and ">= 0" in lines[0]


def test_the_script_puts_a_variant_in_a_servants_place(tmp_path, laps, models):
    # scripts/expert_reference.py: the folder's models, srn_zone3 from another file, the whole lap first
    tasks = get_tasks()
    folder = tmp_path / "checkpoints"
    for n, m in models.items():
        save_checkpoint(m, folder / f"{n}.safetensors")
    variant = randomize_head(build_model("srn_zone3"), std=0.05, seed=99).eval()
    save_checkpoint(variant, tmp_path / "variant.safetensors")
    r = subprocess.run([sys.executable, str(SCRIPT), str(folder), "3", "1",
                        f"srn_zone3={tmp_path / 'variant.safetensors'}"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    swapped = {**models, "srn_zone3": variant}
    want = reference_report(swapped, tasks, laps, dispatcher=Dispatcher.from_registry(swapped, tasks=tasks))
    row = next(line for line in r.stdout.splitlines() if line.startswith("| srn_zone3"))
    assert row.split(" | ")[2] == f"{want['servants']['srn_zone3']['mse']:.2f}"
    assert f"{want['servants']['srn_zone3']['mse']:.2f}" != f"{reference_report(models, tasks, laps)['servants']['srn_zone3']['mse']:.2f}"
    assert whole_lap_text("cw", want["whole_lap"]["cw"]) in r.stdout
    # a file that holds another model than the one it replaces: one line, exit 2, before any lap is driven
    bad = subprocess.run([sys.executable, str(SCRIPT), str(folder), f"srn_zone4={tmp_path / 'variant.safetensors'}"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert "variant.safetensors" in bad.stderr and "'srn_zone3', not 'srn_zone4'" in bad.stderr

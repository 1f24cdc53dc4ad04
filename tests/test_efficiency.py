"""The data-efficiency study end to end on small synthetic laps: SRNs and PilotNet per base-lap count,
an MCN reused from a checkpoint, the table, the plot and the MLflow run."""
from __future__ import annotations

import json

import pytest
from mlflow.tracking import MlflowClient
from train_synth import make_frames_folder

from hmt_core.config import compose
from hmt_core.apps.efficiency import markdown_table, run, still_improving
from hmt_core.errors import ConfigError
from hmt_core.train import train

DATA = ["data.source=frames", "data.train_laps_per_direction=1", "++data.val_laps_per_direction=1",
        "data.test_laps_per_direction=1"]


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory):
    return make_frames_folder(tmp_path_factory.mktemp("frames"), laps_per_direction=3, n_frames=112)


@pytest.mark.slow  # make test-slow (keeps make test under 15 minutes on 2 cores)
def test_efficiency_reuses_the_mcn_and_reports_each_base_lap_count(frames_dir, tmp_path, capsys):
    mcn = train(compose("train", ["model=mcn", "data=frames", f"data.frames_dir={frames_dir}", "data.train_laps_per_direction=1",
                                  "data.val_laps_per_direction=1", "data.test_laps_per_direction=1",
                                  "trainer.epochs=1", "trainer.progress=false", "tracking.enabled=false",
                                  f"paths.run_dir={tmp_path / 'mcn_run'}"]))["checkpoint"]
    out = tmp_path / "eff"
    cfg = compose("efficiency", cfg_overrides(frames_dir, out, tmp_path, mcn))
    res = run(cfg)
    assert not (out / "mcn").exists()  # the MCN came from the checkpoint
    rows = json.loads((out / "efficiency.json").read_text())
    assert res["rows"] == rows and [r["base_laps"] for r in rows] == [2]
    assert all(0 <= r[k] < 1e5 for r in rows for k in ("hierarchical_mse", "pilotnet_mse"))
    assert (out / "efficiency.png").read_bytes()[:4] == b"\x89PNG"
    models = {"pilotnet", "srn_zone1", "srn_zone2", "srn_zone3", "srn_zone4", "srn_zone5"}
    assert all(set(r["still_improving"]) <= models for r in rows)
    md = (out / "efficiency.md").read_text()
    assert "| 2 | " in md and "still improving at the last epoch" in md
    assert sorted(p.name for p in (out / "laps2").iterdir()) == sorted(
        ["report", "pilotnet", "srn_zone1", "srn_zone2", "srn_zone3", "srn_zone4", "srn_zone5"])
    c = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    runs = c.search_runs([e.experiment_id for e in c.search_experiments()],
                         filter_string="tags.`hmt.kind` = 'efficiency'")
    assert len(runs) == 1
    hist = c.get_metric_history(runs[0].info.run_id, "hierarchical_mse")
    assert [(m.step, round(m.value, 4)) for m in hist] == [(2, round(rows[0]["hierarchical_mse"], 4))]

    # reuse_models=true: the point's checkpoints are loaded, not retrained, and evaluate to the same row
    cks = sorted((out / "laps2").glob("*/*.safetensors"))
    assert len(cks) == len(models)
    stamps = [p.stat().st_mtime_ns for p in cks]
    again = run(compose("efficiency", [*cfg_overrides(frames_dir, out, tmp_path, mcn), "reuse_models=true",
                                       "tracking.enabled=false"]))
    assert [p.stat().st_mtime_ns for p in cks] == stamps
    assert again["rows"] == rows
    assert capsys.readouterr().out.count("reusing") == len(models)
    # handover=auto: each point's dispatcher handover fitted on the validation laps, in its row and table
    from hmt_core.models.dispatcher import HANDOVER_GRID

    auto = run(compose("efficiency", [*cfg_overrides(frames_dir, out, tmp_path, mcn), "reuse_models=true",
                                      "tracking.enabled=false", "handover=auto"]))["rows"][0]
    assert set(auto["handover_fit"]) == set(HANDOVER_GRID)
    assert auto["handover"] == min(auto["handover_fit"], key=lambda w: (round(auto["handover_fit"][w], 6), w))
    assert rows[0]["handover"] == 0 and "handover (frames)" in (out / "efficiency.md").read_text()


def cfg_overrides(frames_dir, out, tmp_path, mcn):
    return [*DATA, f"++data.frames_dir={frames_dir}", f"out_dir={out}", "base_laps=[2]", f"paths.output_dir={tmp_path}",
            f"classifier_checkpoint={mcn}", "schedule.scale=0.05", "closed_loop.enabled=false", "trainer.progress=false"]


def test_a_missing_classifier_checkpoint_is_one_clear_error(frames_dir, tmp_path):
    cfg = compose("efficiency", [*DATA, f"++data.frames_dir={frames_dir}", f"out_dir={tmp_path}",
                                 f"classifier_checkpoint={tmp_path / 'nope.safetensors'}", "tracking.enabled=false"])
    with pytest.raises(ConfigError, match="nope.safetensors.*no such checkpoint file|classifier_checkpoint"):
        run(cfg)


def _hist(val):
    return [{"epoch": i + 1, "train_loss": v, "val_loss": v} for i, v in enumerate(val)]


def test_still_improving_flags_a_curve_still_falling_at_its_end():
    # the 8-lap PilotNet of an efficiency run whose 8 epochs were too few (its validation MSE per epoch)
    assert still_improving(_hist([634, 402, 284, 218, 181, 164, 152, 148]))
    # converged: falling 3% over the last 3 epochs
    assert not still_improving(_hist([829, 274, 108, 68, 53, 32, 19.8, 19.5, 19.2, 19.0]))
    # noisy at the end (down, up, down): not monotone, not flagged
    assert not still_improving(_hist([450, 90, 44, 25, 18, 21, 19, 16]))
    # too short to tell, flat, and validation missing
    assert not still_improving(_hist([500, 200, 100]))
    assert not still_improving(_hist([30, 30, 30, 30, 30]))
    assert not still_improving([{"epoch": 1, "train_loss": 1.0}] * 6)
    # the thresholds are parameters
    assert still_improving(_hist([100, 99, 98, 97]), drop=0.02) and not still_improving(_hist([100, 99, 98, 97]))


def test_markdown_table_with_closed_loop_and_flags():
    rows = [{"base_laps": 2, "hierarchical_mse": 26.04, "pilotnet_mse": 13.99, "still_improving": ["srn_zone3", "srn_zone5"],
             "hierarchical_laps": 1, "hierarchical_cones": 1, "pilotnet_laps": 2, "pilotnet_cones": 0},
            {"base_laps": 8, "hierarchical_mse": 9.14, "pilotnet_mse": 123.03, "still_improving": []}]
    lines = markdown_table(rows).splitlines()
    assert len(lines) == 4 and lines[0].count("|") == lines[1].count("|") == lines[2].count("|") == 6
    assert lines[2] == "| 2 | 26.0 | 14.0 | 1 lap, 1 cone / 2 laps, 0 cones | srn_zone3, srn_zone5 |"
    assert lines[3] == "| 8 | 9.1 | 123.0 | - | - |"
    rows[1]["handover"] = 4  # a column for the dispatcher's handover once a point uses one
    lines = markdown_table(rows).splitlines()
    assert lines[0].endswith("| handover (frames) |") and lines[1].count("|") == 7
    assert lines[2].endswith("| 0 |") and lines[3] == "| 8 | 9.1 | 123.0 | - | - | 4 |"

"""The demo's configuration reaches every model's training config, and (slow) the demo runs end to end."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from hmt_core.config import compose, forward_overrides
from hmt_core.apps.demo import forwarded, run_demo
from hmt_core.errors import ConfigError
from hmt_core.train.laps import schedule_entry
from hmt_core.config.schema import validate


@pytest.mark.parametrize("experiment,expect,laps,mirror", [
    ("demo", {"mcn": (8, 10), "srn_zone1": (8, 12), "srn_zone4": (8, 8), "pilotnet": (8, 6)}, (4, 1, 2), 0.5),
    ("quality", {"mcn": (20, 20), "srn_zone1": (8, 30), "srn_zone2": (20, 40), "srn_zone4": (8, 50),
                 "srn_zone5": (8, 50), "pilotnet": (20, 20)}, (10, 2, 8), 0.5),
    ("paper", {"mcn": (20, 100), "srn_zone1": (8, 200), "srn_zone2": (20, 200), "srn_zone4": (8, 300)},
     (10, 0, 4), 0.0),
])
def test_experiment_schedule_reaches_each_models_training(experiment, expect, laps, mirror):
    demo = compose("demo", [f"experiment={experiment}", "++trainer.segment_len=24"])
    for model, (base, epochs) in expect.items():
        t = validate(compose("train", [f"model={model}", *forwarded(demo)]))
        assert schedule_entry(t, model) == (base, epochs)
        d = t.data
        assert (d.train_laps_per_direction, d.val_laps_per_direction, d.test_laps_per_direction) == laps
        assert t.trainer.segment_len == 24 and t.trainer.augment.mirror == mirror


def test_schedule_scale_from_the_demo_command_line():
    demo = compose("demo", ["schedule.scale=0.5", "data.test_laps_per_direction=1"])
    t = validate(compose("train", ["model=srn_zone1", *forwarded(demo)]))
    assert schedule_entry(t, "srn_zone1") == (8, 6) and t.data.test_laps_per_direction == 1


def test_schedule_entry_trainer_keys_reach_that_model_alone():
    # experiment=quality warms PilotNet's learning rate up (schedule.models.pilotnet.trainer) and no other model's
    demo = compose("demo", ["experiment=quality", "++trainer.scheduler.warmup_epochs=3"])
    for model, warmup in [("pilotnet", 1), ("srn_zone1", 3), ("mcn", 3)]:
        t = validate(compose("train", [f"model={model}", *forwarded(demo)])).trainer
        assert t.scheduler.warmup_epochs == warmup and t.scheduler.name == "cosine" and t.grad_clip == 5
    demo = compose("demo", ["experiment=quality", "schedule.models.pilotnet.trainer.scheduler.warmup_epochs=0"])
    assert validate(compose("train", ["model=pilotnet", *forwarded(demo)])).trainer.scheduler.warmup_epochs == 0
    bad = compose("train", ["model=pilotnet", "+schedule.models.pilotnet.trainer={scheduler: {warmup: 1}}"])
    with pytest.raises(ConfigError, match=r"^schedule\.models\.pilotnet\.trainer\.scheduler\.warmup: unknown key "
                                          r"\(did you mean 'warmup_epochs'\?"):
        validate(bad)


@pytest.mark.slow
def test_demo_end_to_end_small(tmp_path):
    cfg = compose("demo", [f"paths.data_dir={tmp_path / 'data'}", f"paths.output_dir={tmp_path / 'runs'}",
                           f"out_dir={tmp_path / 'runs' / 'demo'}", "+data.sim.frame_rate=5",
                           "data.train_laps_per_direction=1", "data.test_laps_per_direction=1",
                           "schedule.scale=0.1", "schedule.models.srn_zone1.base_laps=2",
                           "schedule.models.srn_zone4.base_laps=2", "schedule.models.srn_zone5.base_laps=2",
                           "schedule.models.mcn.base_laps=2", "schedule.models.srn_zone2.base_laps=2",
                           "schedule.models.srn_zone3.base_laps=2", "schedule.models.pilotnet.base_laps=2",
                           "closed_loop.laps=1", "trainer.progress=false"])
    res = run_demo(cfg)
    assert set(res["train"]) == {"mcn", "srn_zone1", "srn_zone2", "srn_zone3", "srn_zone4", "srn_zone5", "pilotnet"}
    assert (tmp_path / "runs" / "demo" / "report" / "report.md").is_file()
    assert (tmp_path / "runs" / "demo" / "summary.md").read_text().count("| srn_zone") == 5
    assert set(res["evaluation"]["directions"]) == {"cw", "ccw"}


@pytest.mark.parametrize("app", ["demo", "efficiency"])
def test_any_trainer_key_on_the_command_line_reaches_training(app):
    # demo.yaml / efficiency.yaml hold only trainer.progress (and the bundle's keys): a plain
    # trainer.optimizer.lr=... used to be refused by Hydra; the apps forward it as ++trainer.optimizer.lr=...
    args = forward_overrides(["experiment=quality", "trainer.grad_clip=5", "trainer.optimizer.lr=0.002",
                              "data.val_laps_per_direction=1", "+trainer.ema_epochs=2", "closed_loop.laps=1"],
                             ("data", "trainer"))
    assert args[1:4] == ["++trainer.grad_clip=5", "++trainer.optimizer.lr=0.002", "++data.val_laps_per_direction=1"]
    assert args[4:] == ["+trainer.ema_epochs=2", "closed_loop.laps=1"]
    with pytest.raises(Exception, match="Could not override .trainer.optimizer"):  # Hydra alone: refused
        compose(app, ["experiment=quality", "trainer.optimizer.lr=0.002"])
    cfg = compose(app, args)
    t = validate(compose("train", ["model=srn_zone4", *forwarded(cfg)]))
    assert t.trainer.grad_clip == 5 and t.trainer.optimizer.lr == 0.002 and t.trainer.ema_epochs == 2
    assert t.data.val_laps_per_direction == 1 and t.trainer.zone_margin == 10  # the bundle's keys stay


def test_the_demo_and_quality_bundles_clip_gradients_and_paper_does_not():
    for experiment, clip in (("quality", 5), ("demo", 5), ("paper", None)):
        t = validate(compose("train", ["model=srn_zone4", *forwarded(compose("demo", [f"experiment={experiment}"]))]))
        assert t.trainer.grad_clip == clip


def test_an_unknown_forwarded_key_is_one_line_and_exit_2(tmp_path):
    for app in ("hmt_core.demo", "hmt_core.efficiency"):
        p = subprocess.run([sys.executable, "-m", app, "trainer.gard_clip=5"], capture_output=True, text=True,
                           cwd=tmp_path, env={**os.environ, "HMT_OUTPUT": str(tmp_path / "runs")})
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: trainer.gard_clip: unknown key (did you mean 'grad_clip'?")
    for app, arg, shown in (("hmt_core.demo", "trainer.optimizer.lr=0.0005", "lr: 0.0005"),
                            ("hmt_core.evaluate", "trainer.progress=false", "progress: false")):
        ok = subprocess.run([sys.executable, "-m", app, "experiment=quality", arg, "--cfg", "job"],
                            capture_output=True, text=True, cwd=tmp_path, env={**os.environ, "HMT_OUTPUT": str(tmp_path)})
        assert ok.returncode == 0, ok.stderr
        assert shown in ok.stdout
    assert not (tmp_path / "quality").exists()  # --cfg job composes only


def test_the_quality_bundle_fits_the_handover_and_the_others_switch_outright():
    """experiment=quality sets ``handover: auto`` for evaluate, the demo and the study; train composes the
    same bundle (the key is there for the bundle, training does not read it)."""
    for experiment, value in (("quality", "auto"), ("demo", 0), ("paper", 0)):
        for app in ("evaluate", "demo", "efficiency"):
            assert compose(app, [f"experiment={experiment}"]).handover == value, (app, experiment)
        assert validate(compose("train", ["model=srn_zone1", f"experiment={experiment}"])).handover == value
    # the demo's own evaluation gets the bundle's handover (and a command line's), with its laps
    from pathlib import Path

    from hmt_core.apps.demo import evaluate_config

    e = evaluate_config(compose("demo", ["experiment=quality"]), Path("/x/quality"))
    assert e.handover == "auto" and e.checkpoints == "/x/quality/checkpoints"
    assert (e.data.val_laps_per_direction, e.data.test_laps_per_direction) == (2, 8)
    assert evaluate_config(compose("demo", ["experiment=quality", "handover=3"]), Path("/x")).handover == 3
    assert evaluate_config(compose("demo", []), Path("/x")).handover == 0

"""The MCN's option set (issue 30, item 3): a classifier with ``head: options`` has a sigmoid per task,
trains on the recorded option sets (binary cross-entropy against every task a frame's route can take),
names both routes' tasks at a fork where the softmax MCN names one, and reaches the car: the dispatcher,
the export's bundle (its probabilities and the fitted thresholds) and the decision engine use it as trained.
Real HDF5 laps (tests/train_synth.py, with a fork before each swerve), real Hydra composition, real training."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from test_export import make_checkpoints
from train_synth import FORK_FRAMES, fork_rows, make_frames_folder

from hmt_core.config import compose
from hmt_core.data.datasets import ClassifierDataset
from hmt_core.data.frames import FramesFile
from hmt_core.decision import IntentEngine, read_thresholds
from hmt_core.errors import ConfigError
from hmt_core.export import writer
from hmt_core.export.runtime import BundlePilot, load_bundle
from hmt_core.models.builder import build_model, load_model_config
from hmt_core.models.checkpoint import load_models
from hmt_core.models.dispatcher import Dispatcher
from hmt_core.tasks import get_tasks
from hmt_core.train import train

STRAIGHT, SWERVE = 1, 2  # the synthetic fork: either task can follow


@pytest.fixture(scope="module")
def fork_frames(tmp_path_factory):
    return make_frames_folder(tmp_path_factory.mktemp("fork_frames"), laps_per_direction=3, n_frames=112, fork=True)


def test_the_option_head_is_a_sigmoid_per_task_and_a_classifier_key():
    x = torch.randint(0, 256, (3, 1, 6, 94, 168), dtype=torch.uint8)
    opts, mcn = build_model("mcn_options").eval(), build_model("mcn").eval()
    for m in (opts, mcn):
        torch.nn.init.normal_([p for p in m.parameters()][-2])  # a non-zero head
    assert opts.head == "options" and mcn.head == "softmax"
    with torch.no_grad():
        po, pm = opts.probabilities(opts(x)), mcn.probabilities(mcn(x))
    assert torch.allclose(pm.sum(1), torch.ones(3)) and not torch.allclose(po.sum(1), torch.ones(3))
    assert torch.equal(po, torch.sigmoid(opts(x).detach()))
    cfg, _ = load_model_config("srn_zone1")
    with pytest.raises(ConfigError, match="'head' is for classifiers.* on a servant"):
        build_model({**cfg, "head": "options"})
    with pytest.raises(ConfigError, match=r"one of \('softmax', 'options'\); got 'multi'"):
        build_model({**load_model_config("mcn")[0], "head": "multi"})


def test_option_targets_hold_every_recorded_option_and_the_label(fork_frames):
    lap = sorted(fork_frames.iterdir())[0]
    ds = ClassifierDataset([lap], get_tasks(), options=True)
    with FramesFile(lap) as f:
        zone = np.asarray(f.zone[:])
    rows = fork_rows(zone)
    assert len(rows) == FORK_FRAMES and len(ds) == len(zone)  # every synthetic frame is of a registered task
    col = {t: get_tasks().label_map()[t] for t in (STRAIGHT, SWERVE)}
    for i in range(len(ds)):
        x, label, target = ds[i]
        assert target[label] == 1.0
        if i in rows:
            assert target.sum() == 2 and target[col[STRAIGHT]] == target[col[SWERVE]] == 1.0
        else:
            assert target.sum() == 1
    assert len(ClassifierDataset([lap], get_tasks())[0]) == 2  # the softmax MCN's items stay (x, label)


HW = (32, 56)  # a third of the camera's resolution: the fork band and the zones still show


def _small(frames_dir, out, model, epochs=8):
    return compose("train", ["data=frames", f"data.frames_dir={frames_dir}", "data.train_laps_per_direction=2",
                             "data.test_laps_per_direction=1", f"paths.output_dir={out}", f"model.input=[6,{HW[0]},{HW[1]}]",
                             "trainer.progress=false", "tracking=none", f"model={model}", f"trainer.epochs={epochs}",
                             "trainer.optimizer.lr=0.003"])


def test_an_option_head_learns_both_routes_at_the_fork_where_the_softmax_names_one(fork_frames, tmp_path):
    res = {m: train(_small(fork_frames, tmp_path / m, m)) for m in ("mcn_options", "mcn")}
    for m, r in res.items():
        assert r["history"][-1]["train_loss"] < r["history"][0]["train_loss"], m
    test_lap = [p for p in sorted(fork_frames.iterdir()) if "ccw_002" in p.name][0]  # a held-out lap
    with FramesFile(test_lap) as f:
        x, zone = f.x[:], np.asarray(f.zone[:])
    fork = np.zeros(len(zone), bool)
    fork[fork_rows(zone)] = True
    col = [get_tasks().label_map()[t] for t in (STRAIGHT, SWERVE)]
    named = {}
    for m, r in res.items():
        mcn = load_models(Path(r["checkpoint"]).parent)[m]
        assert mcn.head == ("options" if m == "mcn_options" else "softmax")
        d = Dispatcher(mcn, {t.id: build_model(t.servant, input_shape=[6, *HW]) for t in get_tasks()}, get_tasks())
        probs = d.classify_lap(torch.nn.functional.interpolate(torch.as_tensor(x).float(), size=HW,
                                                               mode="area").round().to(torch.uint8).numpy())
        named[m] = float(np.mean((probs[fork][:, col] >= 0.5).all(1)))  # both routes' tasks named
        away = probs[~fork].argmax(1) == get_tasks().label_map()[zone[~fork].astype(int)]
        assert away.mean() >= 0.8, (m, away.mean())  # the chosen task, away from the fork
    assert named["mcn_options"] >= 0.9 and named["mcn"] == 0.0, named


def test_the_bundle_carries_the_option_head_and_its_fitted_thresholds(tmp_path):
    names = ["mcn_options", *get_tasks().servants()]
    ck = make_checkpoints(tmp_path / "checkpoints", names)
    thresholds = {t.name: 0.35 + 0.05 * i for i, t in enumerate(get_tasks())}
    (ck / "options.json").write_text(json.dumps({"thresholds": thresholds, "fitted_on": ["val.h5"]}))
    report = writer.export_bundle(ck, tmp_path / "bundle", classifier="mcn_options", parity_n=24, parity_sim=0)
    par = report["parity"]["switching"]["mcn_options"]
    assert par["max_abs_prob_diff"] <= 1e-5 and par["task_agreement"] == 1.0
    doc = load_bundle(tmp_path / "bundle", tasks=get_tasks())
    assert doc["classifier"]["head"] == "options" and doc["classifier"]["options"] == "options.json"
    assert "options.json" in doc["files"]  # hashed like every file of the bundle
    assert read_thresholds(tmp_path / "bundle", [t.name for t in get_tasks()]) == list(thresholds.values())
    pilot = BundlePilot(doc, root=tmp_path / "bundle")
    frames = writer.parity_frames(6, (6, 94, 168), seed=3)
    got = np.stack([pilot.step(f).probs for f in frames])
    mcn = load_models(ck)["mcn_options"]
    with torch.no_grad():
        ref = torch.sigmoid(mcn(torch.as_tensor(frames)[:, None])).numpy()
    assert np.abs(got - ref).max() <= 1e-5 and not np.allclose(got.sum(1), 1.0)
    engine = IntentEngine([t.id for t in get_tasks()], [], thresholds=read_thresholds(tmp_path / "bundle",
                                                                                      [t.name for t in get_tasks()]))
    assert engine.thresholds.tolist() == list(thresholds.values())


def test_a_softmax_bundle_says_so_and_has_no_thresholds(tmp_path):
    ck = make_checkpoints(tmp_path / "checkpoints", ["mcn", *get_tasks().servants()])
    writer.export_bundle(ck, tmp_path / "bundle", parity_n=12, parity_sim=0)
    doc = load_bundle(tmp_path / "bundle", tasks=get_tasks())
    assert doc["classifier"]["head"] == "softmax" and doc["classifier"]["options"] is None
    assert read_thresholds(tmp_path / "bundle", [t.name for t in get_tasks()]) is None

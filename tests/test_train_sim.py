"""The default data path, for real: nothing prepared -> the simulator records laps, the editor turns
them into hmt-frames files, a servant trains on them and lands in MLflow; a second use reuses them."""
from __future__ import annotations

import re

import numpy as np

import pytest
from mlflow.tracking import MlflowClient

from hmt_core.train import laps as train_data
from hmt_core.config import compose
from hmt_core.data.splits import split_data
from hmt_core.errors import ConfigError
from hmt_core.train import train
from hmt_core.config.schema import validate
from hmt_core.data.datasets import lead_steering
from hmt_core.data.frames import FramesFile
from hmt_core.models.checkpoint import trained_val_target
from hmt_core.models.dispatcher import fit_smoothing
from hmt_core.train.finalize import choose_smoothing, lap_outputs
from hmt_core.train.job import Job


def test_simulated_laps_are_recorded_on_first_use_then_reused(tmp_path):
    data, out = tmp_path / "data", tmp_path / "runs"
    overrides = ["model=srn_zone1", "model.input=[6,47,84]", f"paths.data_dir={data}", f"paths.output_dir={out}",
                 "+data.sim.frame_rate=5", "data.train_laps_per_direction=1", "data.test_laps_per_direction=1",
                 "trainer.epochs=2", "trainer.progress=false"]
    res = train(compose("train", overrides))
    root = train_data.sim_dataset_dir(validate(compose("train", overrides)).data, data)
    laps = sorted((root / "laps").glob("*.h5"))
    frames = sorted((root / "frames").glob("*.h5"))
    assert len(laps) == 4 and len(frames) == 4  # 1 train + 1 test lap per direction
    assert {p.split("/")[-1] for p in res["train_laps"] + res["test_laps"]} == {p.name for p in frames}
    assert res["metrics"]["test_frames"] > 0 and res["task"] == 1
    run = MlflowClient(tracking_uri=f"sqlite:///{out}/mlflow.db").get_run(res["run_id"])
    assert run.data.params["data.source"] == "sim" and "test_mse" in run.data.metrics

    stamps = {p: p.stat().st_mtime_ns for p in laps + frames}
    train_data._PREPARED.clear()  # as a fresh process would: check the folder again
    again = _files(validate(compose("train", overrides)))
    assert sorted(again) == sorted(root / "frames" / p.name for p in frames)
    assert {p: p.stat().st_mtime_ns for p in laps + frames} == stamps  # nothing recorded or edited again


def _files(cfg):
    return train_data.frames_files(cfg.data, cfg.paths.data_dir, progress=bool(cfg.trainer.progress))


@pytest.mark.slow  # make test-slow (keeps make test under 15 minutes on 2 cores)
def test_a_list_of_seeds_is_one_dataset_per_seed_each_split_on_its_own(tmp_path):
    data = tmp_path / "data"
    common = [f"paths.data_dir={data}", "+data.sim.frame_rate=5", "data.train_laps_per_direction=1",
              "data.test_laps_per_direction=1", "trainer.progress=false"]
    both = validate(compose("train", ["model=srn_zone1", "data.seed=[3,5]", *common]))
    files = _files(both)
    assert sorted({p.parent.parent.name for p in files}) == sorted(
        train_data.sim_dataset_dir(both.data, data, s).name for s in (3, 5))
    splits = split_data(both.data, files)
    singles = [split_data(c.data, _files(c)) for c in (
        validate(compose("train", ["model=srn_zone1", f"data.seed={s}", *common])) for s in (3, 5))]
    # test laps: seed 3's, then seed 5's; training laps: one from each seed in turn (base laps span both)
    assert splits[2] == singles[0][2] + singles[1][2] and len(splits[2]) == 4
    assert splits[0] == [singles[0][0][0], singles[1][0][0], singles[0][0][1], singles[1][0][1]]
    assert splits[1] == []
    with pytest.raises(ConfigError, match="say which seed"):
        train_data.sim_dataset_dir(both.data, data)
    for bad, shown in (("[3,3]", "[3, 3]"), ("[]", "[]"), ("x", "'x'")):
        with pytest.raises(ConfigError, match=r"data.seed: must be an integer or a list of distinct integers, got "
                                              + re.escape(shown)):
            validate(compose("train", ["model=srn_zone1", f"data.seed={bad}", *common]))


def test_a_servant_trains_on_the_expert_steering_and_is_tested_on_the_recorded(tmp_path):
    """trainer.target=expert: the training label is each frame's noise-free expert steering; val_target picks
    the validation figure's (the kept epoch, smoothing=auto's fit); the test figure stays the recorded one."""
    data, out = tmp_path / "data", tmp_path / "runs"
    common = ["model=srn_zone1", "model.input=[6,47,84]", f"paths.data_dir={data}", f"paths.output_dir={out}",
              "+data.sim.frame_rate=5", "data.train_laps_per_direction=1", "data.val_laps_per_direction=1",
              "data.test_laps_per_direction=1", "trainer.epochs=1", "trainer.progress=false",
              "trainer.label_lead=1"]
    job = Job(validate(compose("train", [*common, "trainer.target=expert", "trainer.val_target=steering"])))
    by_name = {}
    for p in job.train_laps + job.val_laps + job.test_laps:
        with FramesFile(p) as f:
            by_name[p] = (f.expert_steering.copy(), lead_steering(f.steering, 1))
    assert all(np.array_equal(a, by_name[p][0]) for p, a in zip(job.train_ds.paths, job.train_ds.steering))
    assert not np.array_equal(*by_name[job.train_laps[0]])  # the two labels differ
    for sets in (job.val_sets, job.test_sets):  # validated (as asked) and tested on the recorded steering, led
        assert all(np.array_equal(ds.steering[0], by_name[p][1]) for p, _, ds in sets)
    job = Job(validate(compose("train", [*common, "trainer.val_target=expert"])))
    assert all(np.array_equal(a, by_name[p][1]) for p, a in zip(job.train_ds.paths, job.train_ds.steering))
    assert all(np.array_equal(ds.steering[0], by_name[p][0]) for p, _, ds in job.val_sets)

    # smoothing=auto fits the low-pass against the validation target
    job.smoothing_spec = "auto"
    want = fit_smoothing(*zip(*[(r[1], r[2]) for r in lap_outputs(job, job.val_laps, "expert")]))[1]
    other = fit_smoothing(*zip(*[(r[1], r[2]) for r in lap_outputs(job, job.val_laps, "steering")]))[1]
    assert choose_smoothing(job)["val_mse_by_smoothing"] == want != other

    res = train(compose("train", [*common, "trainer.val_target=expert"]))
    assert trained_val_target(res["checkpoint"]) == "expert"  # what evaluate's handover fit scores against
    with pytest.raises(ConfigError, match=r"trainer.target: must be steering or expert, got 'human'"):
        validate(compose("train", [*common, "trainer.target=human"]))

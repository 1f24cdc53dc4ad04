"""Training: real Hydra composition, real HDF5 laps, a real MLflow SQLite store read back through
MlflowClient. The laps are small synthetic hmt-frames files (tests/train_synth.py) and the models run
at half resolution (model.input=[6,47,84]) to keep every run to a few seconds on 2 cores."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

import pytest
import torch
from mlflow.tracking import MlflowClient
from train_synth import make_frames_folder

from hmt_core.models.checkpoint import load_checkpoint, read_checkpoint_meta
from hmt_core.config import compose
from hmt_core.errors import ConfigError
from hmt_core.train import LrSchedule, TrainState, WeightAverage, make_optimizer, objective_value, train
from hmt_core.train.finalize import stalled
from hmt_core.train.laps import choose_base_laps, choose_epochs, schedule_entry
from hmt_core.config.schema import validate


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory):
    return make_frames_folder(tmp_path_factory.mktemp("frames"), laps_per_direction=3, n_frames=112)


def small(frames_dir, out, *extra) -> list[str]:
    return ["data=frames", f"data.frames_dir={frames_dir}", "data.train_laps_per_direction=2",
            "data.test_laps_per_direction=1", f"paths.output_dir={out}", "model.input=[6,47,84]",
            "trainer.progress=false", *extra]


def client_for(out) -> MlflowClient:
    return MlflowClient(tracking_uri=f"sqlite:///{out}/mlflow.db")


def test_classifier_trains_and_logs_to_mlflow(frames_dir, tmp_path):
    out = tmp_path
    res = train(compose("train", small(frames_dir, out, "model=mcn", "trainer.epochs=3")))
    hist = res["history"]
    assert len(hist) == 3 and res["role"] == "classifier"
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    assert min(h["val_loss"] for h in hist) < hist[0]["val_loss"]
    m = res["metrics"]
    for key in ("test_accuracy", "test_accuracy_cw", "test_accuracy_ccw", "test_loss"):
        assert 0.0 <= m[key] <= (1.0 if "accuracy" in key else 10.0)
    assert m["test_accuracy"] > 0.4  # 5 zones: chance is 0.2

    c = client_for(out)
    run = c.get_run(res["run_id"])
    assert run.info.status == "FINISHED"
    p, mt = run.data.params, run.data.metrics
    assert p["model.name"] == "mcn" and p["trainer.optimizer.name"] == "adam"
    assert p["model.layers.1.op"] == "conv2d" and p["derived.laps_hash"] == res["laps_hash"]
    assert mt["n_params"] == res["n_params"] and mt["step_macs"] > 0
    assert mt["test_accuracy_cw"] == pytest.approx(m["test_accuracy_cw"])
    assert [x.step for x in c.get_metric_history(res["run_id"], "train_loss")] == [1, 2, 3]
    arts = {a.path for a in c.list_artifacts(res["run_id"])}
    assert {"summary.txt", "config.yaml", "confusion_matrix.png", "confusion_matrix.json", "checkpoint"} <= arts
    assert [a.path for a in c.list_artifacts(res["run_id"], "checkpoint")] == ["checkpoint/mcn.safetensors"]
    exp = c.get_experiment(run.info.experiment_id)
    assert exp.artifact_location.startswith("file://") and "mlartifacts" in exp.artifact_location
    assert (out / "mlartifacts").is_dir()
    png = next((out / "mlartifacts").rglob("confusion_matrix.png"))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "total parameters" in next((out / "mlartifacts").rglob("summary.txt")).read_text()


def test_recurrent_servant_trains_and_its_checkpoint_round_trips(frames_dir, tmp_path):
    out = tmp_path
    res = train(compose("train", small(frames_dir, out, "model=srn_zone2", "trainer.epochs=4",
                                       "trainer.segment_len=8", "trainer.batch_size=16")))
    hist = res["history"]
    assert res["role"] == "servant" and res["task"] == 2
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    assert math.isclose(hist[0]["train_loss"] * 2, hist[0]["train_mse"], rel_tol=1e-6)  # l2_loss = mse / 2
    m = res["metrics"]
    assert {"test_mse", "test_mse_cw", "test_mse_ccw"} <= set(m)
    c = client_for(out)
    arts = {a.path for a in c.list_artifacts(res["run_id"])}
    assert {"predictions.png", "summary.txt"} <= arts
    assert c.get_run(res["run_id"]).data.tags["hmt.task"] == "2"

    # the checkpoint rebuilds the network from its own metadata (no YAML) with the trained weights
    model, meta = load_checkpoint(res["checkpoint"])
    assert model.name == "srn_zone2" and model.history == 20 and model.input_shape == (6, 47, 84)
    assert meta["task"] == 2 and meta["laps_hash"] == res["laps_hash"]
    assert [t["name"] for t in meta["tasks"]][:2] == ["straightaway", "swerve"]
    assert meta["metrics"]["test_mse"] == pytest.approx(res["metrics"]["test_mse"])
    assert meta["model"]["history"] == 20 and meta["model_config"]["layers"][4]["op"] == "rnn"
    assert read_checkpoint_meta(res["checkpoint"])["model"]["n_params"] == model.n_params
    # same outputs as a model rebuilt by hand with the same weights
    from hmt_core.models.builder import build_model

    again = build_model("srn_zone2", input_shape=(6, 47, 84))
    again.load_state_dict(model.state_dict())
    x = torch.randint(0, 255, (2, 20, 6, 47, 84), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(model(x), again.eval()(x))


def test_validation_laps_select_the_epoch_and_the_test_laps_only_report(frames_dir, tmp_path):
    """With data.val_laps_per_direction the per-epoch metrics (early stopping, the kept weights) come
    from the validation laps; the test laps are seen once, at the end. Without, the test laps do both."""
    common = ["model=srn_zone1", "trainer.epochs=3", "data.train_laps_per_direction=1",
              "trainer.augment.mirror=0.5", "trainer.augment.brightness=0.1"]
    res = train(compose("train", small(frames_dir, tmp_path / "val", *common, "data.val_laps_per_direction=1")))
    meta = read_checkpoint_meta(res["checkpoint"])["laps"]
    assert len(meta["validation"]) == 2 and len(meta["test"]) == 2 and len(meta["train"]) == 2
    assert not set(meta["validation"]) & (set(meta["test"]) | set(meta["train"]))
    best = res["history"][res["metrics"]["best_epoch"] - 1]
    assert best["val_mse"] != pytest.approx(res["metrics"]["test_mse"])
    res0 = train(compose("train", small(frames_dir, tmp_path / "noval", *common)))
    assert read_checkpoint_meta(res0["checkpoint"])["laps"]["validation"] == []
    assert read_checkpoint_meta(res0["checkpoint"])["laps"]["test"] == meta["test"]  # same test laps
    best0 = res0["history"][res0["metrics"]["best_epoch"] - 1]
    assert best0["val_mse"] == pytest.approx(res0["metrics"]["test_mse"], rel=1e-5)


def test_smoothing_is_fitted_on_validation_laps_and_travels_in_the_checkpoint(frames_dir, tmp_path):
    """trainer.smoothing=auto picks the low-pass with the lowest validation MSE; the checkpoint carries
    it, the dispatcher applies it, and the reported test MSE is that of the filtered steering."""
    import numpy as np

    from hmt_core.models.builder import build_model
    from hmt_core.models.dispatcher import Dispatcher, low_pass, run_starts
    from hmt_core.data.frames import FramesFile
    from hmt_core.tasks import get_tasks

    common = ["model=srn_zone1", "trainer.epochs=2", "data.train_laps_per_direction=1", "data.val_laps_per_direction=1"]
    res = train(compose("train", small(frames_dir, tmp_path / "auto", *common, "trainer.smoothing=auto")))
    meta = read_checkpoint_meta(res["checkpoint"])
    table = {float(k): v for k, v in meta["smoothing"]["val_mse_by_smoothing"].items()}
    chosen = meta["smoothing"]["smoothing"]
    assert len(table) == 9 and chosen == min(table, key=lambda k: (round(table[k], 6), k))
    assert meta["model_config"]["smoothing"] == chosen and load_checkpoint(res["checkpoint"])[0].smoothing == chosen

    fixed = train(compose("train", small(frames_dir, tmp_path / "fixed", *common, "trainer.smoothing=0.6")))
    m = fixed["metrics"]
    model, _ = load_checkpoint(fixed["checkpoint"])
    assert model.smoothing == 0.6 and m["smoothing"] == 0.6 and m["test_mse"] != pytest.approx(m["test_mse_raw"])
    # the same figure as the dispatcher's filtered steering over each run of zone-1 frames of the test laps
    models = {"mcn": build_model("mcn", input_shape=(6, 47, 84)), **{t.servant: model for t in get_tasks()}}
    d = Dispatcher.from_registry(models)
    err = []
    by_name = {p.name: p for p in frames_dir.rglob("*.h5")}
    for name in read_checkpoint_meta(fixed["checkpoint"])["laps"]["test"]:
        with FramesFile(by_name[name]) as f:
            x, gt, z = f.x[:], np.asarray(f.steering[:]), np.asarray(f.zone[:])
        x = torch.nn.functional.interpolate(torch.as_tensor(x).float(), size=(47, 84), mode="area").round().clamp(0, 255).to(torch.uint8)
        rows = np.flatnonzero(z == 1)
        raw = d.servant_lap(1, x.numpy(), rows=rows, smooth=False)
        assert np.allclose(d.servant_lap(1, x.numpy(), rows=rows), low_pass(raw, 0.6, run_starts(rows)), atol=1e-4)
        err.append((d.servant_lap(1, x.numpy(), rows=rows) - gt[rows]) ** 2)
    assert m["test_mse"] == pytest.approx(float(np.concatenate(err).mean()), rel=1e-4)
    with pytest.raises(ConfigError, match="trainer.smoothing"):
        train(compose("train", small(frames_dir, tmp_path / "bad", *common, "trainer.smoothing=1.5")))


def test_checkpoint_refuses_pickles_and_other_files(tmp_path):
    import pickle

    from hmt_core.models.builder import build_model
    from hmt_core.models.checkpoint import save_checkpoint, save_training_state
    from hmt_core.errors import CheckpointError

    model = build_model("srn_zone1", input_shape=(6, 47, 84))
    save_checkpoint(model, tmp_path / "ok.safetensors", meta={"task": 1})
    assert load_checkpoint(tmp_path / "ok.safetensors")[1]["task"] == 1
    save_training_state(tmp_path / "state.safetensors", model, torch.optim.Adam(model.parameters()), {"epoch": 0})
    torch.save(model.state_dict(), tmp_path / "model.pt")
    (tmp_path / "legacy.pkl").write_bytes(pickle.dumps({"a": 1}))
    (tmp_path / "junk.safetensors").write_bytes(b"hello world, not a checkpoint at all")
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(tmp_path / "plain.safetensors"))
    for name, words in [("model.pt", "torch.save"), ("legacy.pkl", "pickle"), ("junk.safetensors", "not a safetensors"),
                        ("plain.safetensors", "not an hmt-checkpoint"), ("missing.safetensors", "no such")]:
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(tmp_path / name)
        assert words in str(e.value) and "\n" not in str(e.value)
    # the resume file is a different kind of safetensors file: refused as a model checkpoint
    with pytest.raises(CheckpointError, match="hmt-train-state"):
        load_checkpoint(tmp_path / "state.safetensors")


def test_seed_repeats_exactly_and_resume_continues(frames_dir, tmp_path):
    base = small(frames_dir, tmp_path, "model=srn_zone1", "trainer.batch_size=16", "seed=3")
    full = train(compose("train", base + ["trainer.epochs=3", "tracking.enabled=false"]))
    # the same seed repeats the run exactly: two epochs of a second run are the first two of the first
    part = train(compose("train", base + ["trainer.epochs=2"]))
    for x, y in zip(full["history"], part["history"], strict=False):
        assert (x["train_loss"], x["val_loss"], x["lr"]) == (y["train_loss"], y["val_loss"], y["lr"])
    # resuming the two-epoch run for a third epoch gives the three-epoch run, in the same MLflow run
    rest = train(compose("train", base + ["trainer.epochs=3", f"trainer.resume={part['state']}"]))
    assert rest["run_id"] == part["run_id"] and len(rest["history"]) == 3
    for x, y in zip(full["history"], rest["history"], strict=True):
        assert x["train_loss"] == y["train_loss"] and x["val_loss"] == y["val_loss"]
    wa, wr = load_checkpoint(full["checkpoint"])[0].state_dict(), load_checkpoint(rest["checkpoint"])[0].state_dict()
    assert all(torch.equal(wa[k], wr[k]) for k in wa)  # bit for bit
    assert rest["metrics"]["test_mse"] == full["metrics"]["test_mse"]
    steps = [m.step for m in client_for(tmp_path).get_metric_history(rest["run_id"], "train_loss")]
    assert steps == [1, 2, 3]


def test_train_state_round_trips_through_the_resume_file(tmp_path):
    """TrainState -> resume file -> TrainState gives the same state; the file keeps the key names that
    older resume files have, and a file from before the weight average (no ema keys) still reads."""
    from hmt_core.models.checkpoint import load_training_state, save_training_state

    def resumed(path):
        model = torch.nn.Linear(3, 2)
        st = load_training_state(path, model, torch.optim.Adam(model.parameters()))
        return TrainState.from_tensors(st, st.pop("extra_tensors")), st

    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters())
    weights = {k: v.detach().clone() for k, v in model.state_dict().items()}
    state = TrainState(
        model="lin", epoch=4, history=[{"epoch": e + 1, "lr": 1e-3 / (e + 1), "train_loss": 1.0 / 3 + e,
                                        "val_loss": 0.1 * e} for e in range(5)],
        lr_schedule={"factor": 0.25, "best": 0.3, "bad": 1}, early_stopping={"best": 0.2, "best_epoch": 2, "bad": 2},
        best={k: v + 1 for k, v in weights.items()}, ema={k: v * 0.5 for k, v in weights.items()}, ema_steps=15,
        mlflow_run_id="abc123")
    save_training_state(tmp_path / "a.safetensors", model, opt, *state.to_tensors())
    back, st = resumed(tmp_path / "a.safetensors")
    for f in ("model", "epoch", "history", "lr_schedule", "early_stopping", "ema_steps", "mlflow_run_id"):
        assert getattr(back, f) == getattr(state, f), f
    for f in ("best", "ema"):
        a, b = getattr(state, f), getattr(back, f)
        assert set(a) == set(b) == set(weights) and all(torch.equal(a[k], b[k]) for k in a), f
    assert list(st) == ["epoch", "history", "lr_schedule", "early_stopping", "mlflow_run_id", "model",
                        "best_weights", "ema_steps"] and st["best_weights"] is True
    assert back.to_tensors()[0] == state.to_tensors()[0]

    # an older resume file: no weight average, no MLflow run, no kept weights yet
    old = {"epoch": 0, "history": [{"epoch": 1, "lr": 0.01}], "lr_schedule": {"factor": 1.0, "best": None, "bad": 0},
           "early_stopping": {"best": None, "best_epoch": -1, "bad": 0}}
    save_training_state(tmp_path / "old.safetensors", model, opt, old)
    back, _ = resumed(tmp_path / "old.safetensors")
    assert (back.epoch, back.history, back.best, back.ema, back.ema_steps, back.mlflow_run_id) == (
        0, old["history"], None, {}, 0, None)
    assert back.lr_schedule == old["lr_schedule"] and back.early_stopping == old["early_stopping"]
    fresh = TrainState()
    assert (fresh.epoch, fresh.lr_schedule, fresh.early_stopping) == (-1, old["lr_schedule"], old["early_stopping"])


def test_weight_average_is_the_running_mean_then_an_exponential_average():
    m = torch.nn.Linear(2, 1)
    ws = [torch.full_like(m.weight, v) for v in (1.0, 2.0, 6.0, 10.0)]
    avg = WeightAverage(m, epochs=1.5, steps_per_epoch=2)  # horizon 3 steps: decay 2/3
    for w in ws:
        with torch.no_grad():
            m.weight.copy_(w)
        avg.update(m)
    # steps 1-3: the plain mean (1, 1.5, 3); step 4: 2/3 * 3 + 1/3 * 10
    assert torch.allclose(avg.avg["weight"], torch.full_like(m.weight, 2 / 3 * 3 + 10 / 3))
    with avg.swapped_in(m):
        assert torch.equal(m.weight, avg.avg["weight"])
    assert torch.equal(m.weight, ws[-1])  # the trained weights are back


def test_ema_weights_are_validated_kept_and_resumed(frames_dir, tmp_path):
    """With trainer.ema_epochs the checkpoint holds the averaged weights of the kept epoch, not the
    trained ones, and a resumed run continues the average bit for bit."""
    from hmt_core.models.builder import build_model
    from hmt_core.models.checkpoint import load_training_state

    base = small(frames_dir, tmp_path, "model=srn_zone1", "trainer.batch_size=16", "seed=3",
                 "trainer.ema_epochs=2", "tracking.enabled=false",
                 "trainer.early_stopping.monitor=epoch", "trainer.early_stopping.mode=max")  # keep the last epoch
    full = train(compose("train", base + ["trainer.epochs=3"]))
    model = build_model(load_checkpoint(full["checkpoint"])[0].cfg)
    st = load_training_state(full["state"], model, make_optimizer(compose("train", base).trainer.optimizer,
                                                                   list(model.parameters())))
    kept, raw = load_checkpoint(full["checkpoint"])[0].state_dict(), model.state_dict()
    assert all(torch.equal(kept[k], st["extra_tensors"][f"ema/{k}"]) for k in kept)
    assert not all(torch.equal(kept[k], raw[k]) for k in kept)
    assert st["ema_steps"] > 0 and st["ema_steps"] % 3 == 0  # every step of the three epochs
    part = train(compose("train", base + ["trainer.epochs=2"]))
    rest = train(compose("train", base + ["trainer.epochs=3", f"trainer.resume={part['state']}"]))
    wr = load_checkpoint(rest["checkpoint"])[0].state_dict()
    assert all(torch.equal(kept[k], wr[k]) for k in kept)
    assert rest["metrics"]["test_mse"] == full["metrics"]["test_mse"]
    plain = train(compose("train", base + ["trainer.epochs=3", "trainer.ema_epochs=0"]))
    assert plain["history"][-1]["train_loss"] == full["history"][-1]["train_loss"]  # training itself unchanged
    assert plain["history"][-1]["val_mse"] != full["history"][-1]["val_mse"]  # validation saw other weights


def test_config_errors_are_one_line(frames_dir, tmp_path):
    cases = [
        (["+trainer.epoch=3"], "trainer.epoch: unknown key (did you mean 'epochs'?"),
        (["trainer.epochs=abc"], "trainer.epochs: Value 'abc'"),
        (["+data.laps=3"], "data.laps: unknown key"),
        (["+trainer.optimizer.lrate=1"], "trainer.optimizer.lrate: unknown key (did you mean 'lr'?"),
        (["trainer.optimizer.name=adamax"], "trainer.optimizer.name: must be one of"),
        (["+tracking.url=x"], "tracking.url: unknown key (did you mean 'uri'?"),
        (["data.base_laps=3"], "data.base_laps: must be an even number"),
        (["data.base_laps=10"], "wants 10 base laps but the training split has 4"),
        (["trainer.device=tpu"], "trainer.device: must be"),
        (["trainer.zone_margin=-2"], "trainer.zone_margin: must be >= 0 frames"),
        (["trainer.label_lead=-1"], "trainer.label_lead: must be >= 0 frames"),
        (["trainer.ema_epochs=-1"], "trainer.ema_epochs: must be a number of epochs >= 0"),
    ]
    for extra, msg in cases:
        with pytest.raises(ConfigError) as e:
            train(compose("train", small(frames_dir, tmp_path, "model=srn_zone1", "tracking.enabled=false", *extra)))
        assert msg in str(e.value), (extra, str(e.value))
        assert "\n" not in str(e.value)


def test_paper_schedule_and_scale():
    cfg = validate(compose("train", ["model=srn_zone4", "experiment=paper_schedule"]))
    want = {"mcn": (20, 100), "srn_zone1": (8, 200), "srn_zone2": (20, 200), "srn_zone3": (20, 200),
            "srn_zone4": (8, 300), "srn_zone5": (8, 200), "pilotnet": (20, 100)}
    for name, (laps, epochs) in want.items():
        assert schedule_entry(cfg, name) == (laps, epochs)
    assert cfg.data.train_laps_per_direction == 10 and cfg.data.test_laps_per_direction == 4
    small_cfg = validate(compose("train", ["model=srn_zone4", "experiment=paper_schedule", "schedule.scale=0.05",
                                           "schedule.lap_scale=0.25"]))
    assert schedule_entry(small_cfg, "srn_zone4") == (2, 15) and schedule_entry(small_cfg, "mcn") == (6, 5)
    assert small_cfg.data.train_laps_per_direction == 3 and small_cfg.data.test_laps_per_direction == 1
    model = {"name": "srn_zone4"}
    assert choose_epochs(small_cfg, model) == 15 and choose_base_laps(small_cfg, model) == 2
    over = validate(compose("train", ["experiment=paper_schedule", "trainer.epochs=7", "data.base_laps=4"]))
    assert choose_epochs(over, {"name": "mcn"}) == 7 and choose_base_laps(over, {"name": "mcn"}) == 4
    plain = validate(compose("train", []))
    assert choose_epochs(plain, {"name": "mcn"}) == 10 and choose_base_laps(plain, {"name": "mcn"}) is None


def test_a_sweep_never_scores_on_the_test_laps():
    """The objective reads validation figures only: a trial whose test laps changed scores the same, and
    an objective or search metric on test laps is refused with one line."""
    cfg = compose("train", ["objective=shallow"])  # search's defaults: metric val_mse, bound 20
    a = {"metrics": {"val_mse": 12.0, "test_mse": 3.0, "test_mse_cw": 2.0}, "n_params": 5000, "step_macs": 9}
    b = {"metrics": {"val_mse": 12.0, "test_mse": 30.0, "test_mse_cw": 50.0}, "n_params": 5000, "step_macs": 9}
    assert objective_value(cfg, a) == objective_value(cfg, b)
    for overrides, key in ((["objective=test_mse"], "objective"),
                           (["objective=shallow", "+search={metric: test_mse}"], "search.metric")):
        with pytest.raises(ConfigError) as e:
            objective_value(compose("train", overrides), a)
        assert str(e.value).startswith(f"{key}: 'test_mse' is a test-lap figure")
    with pytest.raises(ConfigError, match="no validation laps"):
        objective_value(cfg, {"metrics": {"test_mse": 3.0}, "n_params": 5000})


def test_objective_and_lr_schedule():
    cfg = compose("train", ["objective=shallow", "+search={metric: val_mse, bound: 20.0, penalty: 10.0}"])
    small_ok = objective_value(cfg, {"metrics": {"val_mse": 15.0}, "n_params": 1000})
    big_ok = objective_value(cfg, {"metrics": {"val_mse": 5.0}, "n_params": 10**6})
    small_bad = objective_value(cfg, {"metrics": {"val_mse": 21.0}, "n_params": 100})
    worse_bad = objective_value(cfg, {"metrics": {"val_mse": 40.0}, "n_params": 100})
    assert small_ok == pytest.approx(3.0) and big_ok == pytest.approx(6.0)
    assert small_ok < big_ok < small_bad < worse_bad
    cfg2 = compose("train", ["objective=val_mse"])
    assert objective_value(cfg2, {"metrics": {"val_mse": 4.5, "test_mse": 9.0}, "n_params": 1}) == 4.5
    mcn = compose("train", ["objective=shallow", "+search={metric: val_accuracy, bound: 0.98, cost: macs}"])
    ok = objective_value(mcn, {"metrics": {"val_accuracy": 0.99}, "n_params": 10, "step_macs": 10**5})
    miss = objective_value(mcn, {"metrics": {"val_accuracy": 0.97}, "n_params": 10, "step_macs": 10})
    assert ok == pytest.approx(5.0) and miss > ok  # MACs are the cost; an accuracy must reach its bound
    t = validate(compose("train", ["trainer.scheduler.name=step", "trainer.scheduler.step_size=2",
                                   "trainer.scheduler.warmup_epochs=1"])).trainer
    s = LrSchedule(t.scheduler, 1.0, 10)
    assert [round(s.lr(e), 4) for e in range(6)] == [0.1, 1.0, 1.0, 0.1, 0.1, 0.01]


def test_two_process_gloo_matches_single_process(frames_dir, tmp_path):
    """trainer.nproc=2 spawns two gloo processes (DistributedSampler shards, averaged gradients)."""
    base = small(frames_dir, tmp_path, "model=srn_zone2", "trainer.epochs=2", "trainer.segment_len=8",
                 "trainer.batch_size=16", "tracking.enabled=false", "trainer.num_threads=1")
    one = train(compose("train", base))
    two = train(compose("train", base + ["trainer.nproc=2"]))
    assert two["metrics"]["test_mse"] == pytest.approx(one["metrics"]["test_mse"], rel=1e-3)
    for a, b in zip(one["history"], two["history"]):
        assert b["train_loss"] == pytest.approx(a["train_loss"], rel=1e-3)
    w1, w2 = load_checkpoint(one["checkpoint"])[0].state_dict(), load_checkpoint(two["checkpoint"])[0].state_dict()
    for k in w1:
        assert torch.allclose(w1[k], w2[k], rtol=1e-3, atol=1e-4), k


def test_label_lead_trains_and_scores_against_the_later_steering(frames_dir, tmp_path):
    """trainer.label_lead=k: the checkpoint records k, and its held-out MSE is that of the network's
    outputs against the steering recorded k frames after each input frame, not the frame's own."""
    import numpy as np

    from hmt_core.data.datasets import lead_steering
    from hmt_core.data.frames import FramesFile
    from hmt_core.models.dispatcher import servant_outputs
    from hmt_core.train.job import fit_input

    res = train(compose("train", small(frames_dir, tmp_path, "model=srn_zone1", "trainer.epochs=1", "seed=2",
                                       "trainer.label_lead=3", "tracking.enabled=false")))
    model, meta = load_checkpoint(res["checkpoint"])
    assert meta["config"]["trainer"]["label_lead"] == 3
    model.eval()
    errs = {0: [], 3: []}
    for name in meta["laps"]["test"]:
        with FramesFile(frames_dir / name) as f:
            zone, gt, x = f.zone[:], f.steering[:], f.x[:]
        rows = np.flatnonzero(zone == 1)
        pred = servant_outputs(model, fit_input(torch.as_tensor(x), model.input_shape), rows, "cpu")
        for k in errs:
            errs[k].append((pred - lead_steering(gt, k)[rows]) ** 2)
    led, same = (float(np.concatenate(errs[k]).mean()) for k in (3, 0))
    assert math.isclose(res["metrics"]["test_mse"], led, rel_tol=1e-4) and not math.isclose(led, same, rel_tol=1e-3)


def test_a_servant_steering_one_constant_is_called_stalled():
    from_label = np.linspace(-60, 60, 500)
    note = stalled(from_label, np.full(500, -0.7) + 0.01 * np.sin(np.arange(500)))
    assert note is not None and "the training stalled" in note and "\n" not in note
    assert f"~ the label's variance {from_label.var():.4g}" in note
    assert stalled(from_label, from_label * 0.5) is None  # it steers: too timid, not stalled
    assert stalled(np.zeros(500), np.zeros(500)) is None  # nothing to follow


def test_init_from_copies_and_freezes_a_trained_models_layers(frames_dir, tmp_path):
    """trainer.init_from: the MCN's stem starts (and, frozen, stays) a servant's; a wrong layer is one line."""
    mcn = train(compose("train", small(frames_dir, tmp_path / "mcn", "model=mcn", "trainer.epochs=1",
                                       "tracking.enabled=false")))["checkpoint"]
    src, _ = load_checkpoint(mcn)
    stem = {k: v.clone() for k, v in src.mods["conv2d1"].state_dict().items()}
    # srn_zone1's first convolution has the paper MCN's shape (24 kernels 5x5, stride 2)
    frozen = train(compose("train", small(frames_dir, tmp_path / "frozen", "model=srn_zone1", "trainer.epochs=2",
                                          "tracking.enabled=false", f"trainer.init_from.checkpoint={mcn}",
                                          "trainer.init_from.layers={conv2d1: conv2d1}",
                                          "trainer.init_from.freeze=[conv2d1]")))
    model, meta = load_checkpoint(frozen["checkpoint"])
    for k, v in model.mods["conv2d1"].state_dict().items():
        assert torch.equal(v, stem[k]), k
    assert meta["config"]["trainer"]["init_from"]["checkpoint"] == str(mcn)  # the checkpoint says where it began
    # not frozen: it starts from the stem and trains on; the layers not copied train from random weights
    free = train(compose("train", small(frames_dir, tmp_path / "free", "model=srn_zone1", "trainer.epochs=2",
                                        "tracking.enabled=false", f"trainer.init_from.checkpoint={mcn}",
                                        "trainer.init_from.layers={conv2d1: conv2d1}")))
    moved, _ = load_checkpoint(free["checkpoint"])
    assert not torch.equal(moved.mods["conv2d1"].state_dict()["0.weight"], stem["0.weight"])
    assert not torch.equal(moved.mods["conv2d2"].state_dict()["0.weight"], model.mods["conv2d2"].state_dict()["0.weight"])

    cases = [
        (["trainer.init_from.layers={conv9: conv2d1}"], "init_from: the model has no layer 'conv9'"),
        (["trainer.init_from.layers={conv2d1: conv7}"], "init_from: the checkpoint has no layer 'conv7'"),
        (["trainer.init_from.layers={conv2d2: conv2d1}"], "init_from: layer 'conv2d2'"),
        (["trainer.init_from.layers={conv2d1: conv2d1}", "trainer.init_from.freeze=[conv2d2]"],
         "init_from: cannot freeze 'conv2d2'"),
    ]
    for extra, msg in cases:
        with pytest.raises(ConfigError) as e:
            train(compose("train", small(frames_dir, tmp_path / "bad", "model=srn_zone1", "tracking.enabled=false",
                                         f"trainer.init_from.checkpoint={mcn}", *extra)))
        assert msg in str(e.value) and str(mcn) in str(e.value) and "\n" not in str(e.value), (extra, str(e.value))


def test_distill_a_classifier_from_a_teacher(frames_dir, tmp_path):
    """trainer.distill: the lean MCN learns the MCN's softened probabilities; weight 0 is plain training;
    a servant teacher, or a servant student, is one line."""
    def run(name, *extra):
        return train(compose("train", small(frames_dir, tmp_path / name, "trainer.epochs=2", "tracking.enabled=false",
                                            *extra)))
    teacher = run("teacher", "model=mcn")["checkpoint"]
    plain = run("plain", "model=lean_mcn")
    off = run("off", "model=lean_mcn", f"trainer.distill.teacher={teacher}", "trainer.distill.weight=0")
    on = run("on", "model=lean_mcn", f"trainer.distill.teacher={teacher}", "trainer.distill.weight=1",
             "trainer.distill.temperature=4")
    # weight 0: the teacher runs but does not count, the same weights bit for bit as without it
    a, _ = load_checkpoint(plain["checkpoint"])
    b, _ = load_checkpoint(off["checkpoint"])
    assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())
    # weight 1: the training loss is the KL divergence to the teacher alone (not cross-entropy), validation's stays CE
    c, _ = load_checkpoint(on["checkpoint"])
    assert not all(torch.equal(v, c.state_dict()[k]) for k, v in a.state_dict().items())
    assert on["history"][0]["train_loss"] != pytest.approx(plain["history"][0]["train_loss"])
    assert on["history"][0]["train_loss"] >= 0.0

    servant = run("servant", "model=srn_zone1")["checkpoint"]
    for extra, msg, where in [
        (["model=lean_mcn", f"trainer.distill.teacher={servant}"], "trainer.distill.teacher: not a task classifier",
         str(servant)),
        (["model=srn_zone1", f"trainer.distill.teacher={teacher}"], "trainer.distill: only a classifier", "srn_zone1"),
        (["model=lean_mcn", f"trainer.distill.teacher={teacher}", "trainer.distill.weight=1.5"],
         "trainer.distill.weight: must be in [0, 1]", "1.5"),
    ]:
        with pytest.raises(ConfigError) as e:
            run("bad", *extra)
        assert msg in str(e.value) and where in str(e.value) and "\n" not in str(e.value), (extra, str(e.value))


def test_two_trainings_in_the_same_second_get_two_run_folders(frames_dir, tmp_path, monkeypatch):
    """Without paths.run_dir or Hydra, each training gets a folder of its own (the clock's second and the pid
    alone named the same folder twice, and the second run overwrote the first one's checkpoint)."""
    import hmt_core.train.run as run_mod

    monkeypatch.setattr(run_mod.time, "strftime", lambda fmt, *a: "2026-12-25/00-00-00")
    base = small(frames_dir, tmp_path, "model=srn_zone1", "trainer.epochs=1", "tracking.enabled=false")
    a = train(compose("train", base + ["seed=1"]))
    b = train(compose("train", base + ["seed=2"]))
    assert a["run_dir"] != b["run_dir"] and Path(a["checkpoint"]).is_file() and Path(b["checkpoint"]).is_file()
    wa, wb = load_checkpoint(a["checkpoint"])[0].state_dict(), load_checkpoint(b["checkpoint"])[0].state_dict()
    assert not all(torch.equal(wa[k], wb[k]) for k in wa)  # each folder keeps its own run's weights

"""The training command line: one-line config errors, a 2-job multirun under ONE MLflow parent run,
the run listing, and an Optuna architecture search (real subprocesses, real SQLite store)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from mlflow.tracking import MlflowClient
from train_synth import make_frames_folder

from hmt_core.models.checkpoint import read_checkpoint_meta

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory):
    return make_frames_folder(tmp_path_factory.mktemp("frames"), laps_per_direction=3, n_frames=112)


def small(frames_dir, out, *extra, train_laps: int = 2) -> list[str]:
    return ["data=frames", f"data.frames_dir={frames_dir}", f"data.train_laps_per_direction={train_laps}",
            "data.test_laps_per_direction=1", f"paths.output_dir={out}", "model.input=[6,47,84]",
            "trainer.progress=false", "trainer.num_threads=1", *extra]


def run(module: str, *args: str, timeout: int = 240) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout, check=False)


def test_cli_config_errors_end_with_one_line(tmp_path):
    p = run("hmt_core.train", "trainer.optimiser.lr=0.1", f"paths.output_dir={tmp_path}")
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: trainer.optimiser: unknown key (did you mean 'optimizer'?")
    p = run("hmt_core.train", "trainer.epochs=many", "data.source=frames", "data.frames_dir=/nonexistent",
            f"paths.output_dir={tmp_path}", "hydra/job_logging=disabled", "hydra/hydra_logging=disabled")
    assert p.returncode == 2
    want = "error: trainer.epochs: Value 'many' of type 'str' could not be converted to int"
    assert p.stderr.strip().splitlines() == [want]


def test_a_trainer_key_on_the_command_line_wins_over_the_schedule_entrys(frames_dir, tmp_path):
    # the entry sets erasing and a learning rate for this model; the command line names erasing only
    entry = "+schedule={name: cli, models: {srn_zone1: {trainer: {augment: {erase: 0.3}, optimizer: {lr: 0.002}}}}}"
    p = run("hmt_core.train", "model=srn_zone1", entry, "trainer.augment.erase=0.1",
            *small(frames_dir, tmp_path, "trainer.epochs=1", "tracking.enabled=false"))
    assert p.returncode == 0, p.stderr[-3000:]
    ckpt = p.stdout.split("checkpoint=")[1].split()[0]
    trainer = read_checkpoint_meta(ckpt)["config"]["trainer"]
    assert trainer["augment"]["erase"] == 0.1 and trainer["optimizer"]["lr"] == 0.002


@pytest.mark.slow  # make test-slow (keeps make test under 15 minutes on 2 cores)
def test_multirun_is_one_parent_with_a_child_per_job(frames_dir, tmp_path):
    p = run("hmt_core.train", "-m", "model=srn_zone1", "model.layers.1.out=4,8",
            *small(frames_dir, tmp_path, "trainer.epochs=1"))
    assert p.returncode == 0, p.stderr[-3000:]
    c = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    exp = c.get_experiment_by_name("hmt")
    runs = c.search_runs([exp.experiment_id])
    parents = [r for r in runs if r.data.tags.get("hmt.kind") == "multirun"]
    children = [r for r in runs if r.data.tags.get("hmt.kind") == "train"]
    assert len(parents) == 1 and len(children) == 2
    parent = parents[0]
    assert parent.info.status == "FINISHED"
    assert all(r.data.tags["mlflow.parentRunId"] == parent.info.run_id for r in children)
    assert sorted(r.data.params["model.layers.1.out"] for r in children) == ["4", "8"]
    assert sorted(r.info.run_name for r in children) == ["srn_zone1#0", "srn_zone1#1"]
    sweep_dirs = list((tmp_path / "multirun").rglob("mlflow_parent.json"))
    assert len(sweep_dirs) == 1
    # the listing shows the parent and, under it, its two children
    p = run("hmt_core.runs", f"paths.output_dir={tmp_path}")
    assert p.returncode == 0, p.stderr
    out = p.stdout
    assert parent.info.run_id in out and all(r.info.run_id in out for r in children)
    assert "test_mse=" in out and "srn_zone1#0" in out


def test_optuna_search_runs_and_is_listed(frames_dir, tmp_path):
    p = run("hmt_core.train", "hparams_search=srn_shallow", "hydra.sweeper.n_trials=3",
            "hydra.sweeper.sampler.n_startup_trials=3", *small(frames_dir, tmp_path, "trainer.epochs=1",
                                                                "trainer.segment_len=8", "trainer.batch_size=16",
                                                                train_laps=1))
    assert p.returncode == 0, p.stderr[-3000:]
    results = list((tmp_path / "multirun").rglob("optimization_results.yaml"))
    assert len(results) == 1 and "best_params" in results[0].read_text()
    c = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    runs = c.search_runs([c.get_experiment_by_name("hmt").experiment_id])
    parent = [r for r in runs if r.data.tags.get("hmt.kind") == "multirun"]
    trials = [r for r in runs if r.data.tags.get("hmt.kind") == "train"]
    assert len(parent) == 1 and len(trials) == 3
    assert "best_objective" in parent[0].data.metrics
    assert all("objective" in r.data.metrics for r in trials)
    # each trial is scored on its validation laps (the bundle adds one per direction), never the test laps
    assert all(r.data.metrics["val_frames"] > 0 and "val_mse" in r.data.metrics for r in trials)
    # the search space includes the rnn cell: Optuna reports it among the best parameters, and every
    # trial records the one it ran with
    best = yaml.safe_load(results[0].read_text())["best_params"]
    assert best["model.layers.4.cell"] in ("elman", "gru")
    assert {r.data.params["model.layers.4.cell"] for r in trials} <= {"elman", "gru"}
    assert min(r.data.metrics["objective"] for r in trials) == pytest.approx(parent[0].data.metrics["best_objective"])
    p = run("hmt_core.runs", f"paths.output_dir={tmp_path}", "format=markdown")
    assert p.returncode == 0 and "best_objective=" in p.stdout

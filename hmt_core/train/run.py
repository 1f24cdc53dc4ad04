"""`train(cfg)`: one training run from a composed ``train`` config, in this process or in
``trainer.nproc`` local data-parallel ones; `run_training(cfg)`: one process's share of it, that is
set-up (`Job`, a fresh or resumed `TrainState`, MLflow), `fit` and `finalize`."""
from __future__ import annotations

import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from hmt_core.config.schema import validate
from hmt_core.models.summary import summary_table
from . import distributed as ddp
from .finalize import finalize
from .job import Job
from .laps import frames_files
from .loop import TrainState, epoch_bar, fit, resume_state
from .tracking import Tracker, flatten, multirun_parent_id

log = logging.getLogger("hmt_core.train")


def train(cfg: DictConfig) -> dict:
    """Train one network from a composed training config (``compose("train", overrides)``).

    Returns a dict with ``metrics`` (final held-out metrics: ``test_loss``, ``test_accuracy[_cw|_ccw]``
    or ``test_mse[_cw|_ccw]``, ``best_epoch``, ...), ``checkpoint`` (the safetensors model file),
    ``state`` (the resume file), ``run_id`` (MLflow, None with tracking off), ``run_dir``, ``model``,
    ``role``, ``task``, ``n_params``, ``history`` (per-epoch metrics) and the laps used.
    With ``trainer.nproc > 1`` it spawns that many local data-parallel processes and returns rank 0's.
    """
    cfg = prepare(cfg)
    if int(cfg.trainer.nproc) > 1 and not ddp.in_distributed_env():
        return ddp.spawn_local(run_training, cfg, int(cfg.trainer.nproc))
    return run_training(cfg)


def prepare(cfg: DictConfig) -> DictConfig:
    """Validate the config and pin what must be decided once, in the launching process: the run folder,
    the MLflow parent run (a multirun's), and the data (recorded now if absent)."""
    cfg = validate(cfg)
    cfg.paths.run_dir = str(_run_dir(cfg))
    if cfg.tracking.parent_run_id is None:
        cfg.tracking.parent_run_id = multirun_parent_id()
    if cfg.tracking.run_name is None:
        cfg.tracking.run_name = _default_run_name(cfg)
    if not ddp.in_distributed_env() or ddp.env_info().is_main:
        frames_files(cfg.data, cfg.paths.data_dir, progress=bool(cfg.trainer.progress))  # record and edit the simulated laps once, before any worker starts
    return cfg


@dataclass
class _Resources:
    """What `run_training` must release whatever happens."""

    tracker: Any
    job: Job | None = None
    bar: Any = None


def run_training(cfg: DictConfig) -> dict:
    """One process's share of a run (all of it without data parallelism). `cfg` is validated.
    Whatever happens, the MLflow run is closed (FINISHED, FAILED or KILLED), the process group torn
    down and torch's global settings (deterministic algorithms, threads) restored."""
    t0 = time.time()
    prev_det = torch.are_deterministic_algorithms_enabled()
    prev_threads = torch.get_num_threads()
    if cfg.trainer.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
    res = _Resources(tracker=Tracker.disabled())
    status = "FINISHED"
    try:
        job = res.job = Job(cfg, started=t0)
        state = resume_state(cfg.trainer.resume, job) if cfg.trainer.resume else TrainState(model=job.model.name)
        res.tracker = _open_tracker(job, state.mlflow_run_id)
        state.mlflow_run_id = res.tracker.run_id
        _log_start(job, res.tracker)
        res.bar = epoch_bar(job, state)
        stop_reason = fit(job, state, res.tracker, res.bar)
        return finalize(job, state, res.tracker, stop_reason)
    except BaseException:
        status = "KILLED" if isinstance(sys.exc_info()[1], KeyboardInterrupt) else "FAILED"
        raise
    finally:
        if res.bar is not None:
            res.bar.close()
        res.tracker.end(status)
        ddp.teardown(res.job.created_pg if res.job is not None else torch.distributed.is_initialized())
        torch.use_deterministic_algorithms(prev_det)
        torch.set_num_threads(prev_threads)


def _open_tracker(job: Job, resume_run_id: str | None) -> Tracker:
    """Rank 0's MLflow run with ``tracking.enabled`` (`resume_run_id`: a resumed run's), else a no-op tracker."""
    cfg = job.cfg
    if not (job.info.is_main and cfg.tracking.enabled):
        return Tracker.disabled()
    return Tracker.start(cfg.tracking, run_name=str(cfg.tracking.run_name or _default_run_name(cfg)),
                         parent_run_id=cfg.tracking.parent_run_id, resume_run_id=resume_run_id, tags={
                             "hmt.kind": "train", "hmt.model": job.model.name, "hmt.role": job.role,
                             "hmt.task": "" if job.task is None else str(job.task),
                             "hmt.run_dir": str(job.run_dir)})


def _log_start(job: Job, tracker: Tracker) -> None:
    """The config, the derived facts and the model summary to MLflow, and the start line to the log."""
    cfg, model = job.cfg, job.model
    if not job.info.is_main:
        return
    if cfg.tracking.enabled:
        params = flatten(OmegaConf.to_container(cfg, resolve=True))
        params.update({
            "derived.task": str(job.task), "derived.epochs": str(job.epochs),
            "derived.base_laps": str(len(job.train_laps)), "derived.test_laps": str(len(job.test_laps)),
            "derived.val_laps": str(len(job.val_laps)),
            "derived.train_items": str(len(job.train_ds)), "derived.laps_hash": job.laps_hash,
            "derived.world_size": str(job.info.world), "derived.device": str(job.device),
            "derived.n_params": str(model.n_params), "derived.step_macs": str(model.step_macs()),
            "derived.window_macs": str(model.window_macs()),
        })
        tracker.log_params(params)
        tracker.log_metrics({"n_params": model.n_params, "step_macs": model.step_macs(),
                             "window_macs": model.window_macs()})
        tracker.log_text(summary_table(model), "summary.txt")
        tracker.log_text(OmegaConf.to_yaml(cfg), "config.yaml")
    pilot = sum("-pilot" in p.parent.parent.name for p in job.train_laps)  # DAgger's laps (data.pilot_laps)
    log.info("training %s (%s%s) on %d base laps%s, %d held-out laps (%s), %d items, %d epochs, device %s%s",
             model.name, job.role, "" if job.task is None else f", task {job.task}",
             len(job.train_laps) - pilot, f" and {pilot} laps the hierarchy drove" if pilot else "", len(job.test_laps),
             f"{len(job.val_laps)} validation laps" if job.val_laps else "they also validate",
             len(job.train_ds), job.epochs, job.device,
             f", {job.info.world} processes" if job.info.active else "")


def _run_dir(cfg: DictConfig) -> Path:
    if cfg.paths.run_dir:
        return Path(str(cfg.paths.run_dir))
    if HydraConfig.initialized():
        return Path(HydraConfig.get().runtime.output_dir)
    # a run of its own: two trainings started in the same second by one process (the API, a test) get two
    # folders, so that the second never overwrites the first one's checkpoint
    base = Path(str(cfg.paths.output_dir)) / "train" / f"{time.strftime('%Y-%m-%d/%H-%M-%S')}_{cfg.model.name}_{os.getpid()}"
    base.parent.mkdir(parents=True, exist_ok=True)
    k = 1
    while True:
        run = base if k == 1 else base.with_name(f"{base.name}-{k}")
        try:
            run.mkdir()
            return run
        except FileExistsError:
            k += 1


def _default_run_name(cfg: DictConfig) -> str:
    if HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN:
        return f"{cfg.model.name}#{HydraConfig.get().job.num}"
    return str(cfg.model.name)

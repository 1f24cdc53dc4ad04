"""The epoch loop (`fit`) and the state it carries from epoch to epoch (`TrainState`), which is also
what the resume file stores besides the weights, the optimizer and the RNG states."""
from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from hmt_core.errors import ConfigError
from hmt_core.models.checkpoint import load_training_state, save_training_state
from . import distributed as ddp
from .job import Job
from .optim import EarlyStopping, LrSchedule

log = logging.getLogger("hmt_core.train")


def state_path(run_dir: str | Path) -> Path:
    """Where a training run in `run_dir` writes its resume file."""
    return Path(run_dir) / "checkpoints" / "last.state.safetensors"


@dataclass
class TrainState:
    """A run's progress: what `fit` updates after every epoch, and, through `to_tensors` and
    `from_tensors`, the training-state part of the resume file (its key names are the file format).

    `epoch`: the last finished epoch, counted from 0 (-1 before the first); `history`: one row of
    metrics per finished epoch; `lr_schedule` and `early_stopping`: the `LrSchedule` and
    `EarlyStopping` states; `best`: the weights of the epoch early stopping keeps (CPU), None before
    one; `ema` and `ema_steps`: the weight average (`WeightAverage.state()`) and its step count, as of
    the last save (empty and 0 without one); `mlflow_run_id`: the run a resumed run continues."""

    model: str = ""
    epoch: int = -1
    history: list[dict] = field(default_factory=list)
    lr_schedule: dict = field(default_factory=LrSchedule.initial_state)
    early_stopping: dict = field(default_factory=EarlyStopping.initial_state)
    best: dict[str, torch.Tensor] | None = None
    ema: dict[str, torch.Tensor] = field(default_factory=dict)
    ema_steps: int = 0
    mlflow_run_id: str | None = None

    def to_tensors(self) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
        """(the JSON-able state, the extra tensors) as `save_training_state` takes them."""
        st = {"epoch": self.epoch, "history": self.history, "lr_schedule": self.lr_schedule,
              "early_stopping": self.early_stopping, "mlflow_run_id": self.mlflow_run_id,
              "model": self.model, "best_weights": self.best is not None, "ema_steps": self.ema_steps}
        extra = {f"best/{k}": v for k, v in (self.best or {}).items()}
        extra.update({f"ema/{k}": v for k, v in self.ema.items()})
        return st, extra

    @classmethod
    def from_tensors(cls, st: dict[str, Any], extra: dict[str, torch.Tensor]) -> TrainState:
        """The inverse of `to_tensors` (``st`` as `load_training_state` returns it); files written before
        the weight average or MLflow resumption existed lack their keys and read as without them."""
        best = {k[len("best/"):]: v for k, v in extra.items() if k.startswith("best/")}
        return cls(model=str(st.get("model", "")), epoch=int(st["epoch"]), history=st["history"],
                   lr_schedule=st["lr_schedule"], early_stopping=st["early_stopping"], best=best or None,
                   ema={k[len("ema/"):]: v for k, v in extra.items() if k.startswith("ema/")},
                   ema_steps=int(st.get("ema_steps", 0)), mlflow_run_id=st.get("mlflow_run_id"))


def save_state(path: str | Path, job: Job, state: TrainState) -> Path:
    """The resume file: the job's weights, optimizer and RNG states, and `state` (with the job's
    current weight average, or none)."""
    state.ema, state.ema_steps = (job.ema.state(), job.ema.steps) if job.ema is not None else ({}, 0)
    return save_training_state(path, job.model, job.opt, *state.to_tensors())


def resume_state(path: str | Path, job: Job) -> TrainState:
    """Load a resume file into `job` (weights, optimizer, RNG states, weight average); returns its state."""
    st = load_training_state(path, job.model, job.opt, job.device)
    state = replace(TrainState.from_tensors(st, st.pop("extra_tensors")), model=job.model.name)
    if job.ema is not None:
        job.ema.load(state.ema, state.ema_steps)
    log.info("resumed from %s at epoch %d", path, state.epoch + 2)
    return state


def epoch_bar(job: Job, state: TrainState):
    """The progress bar over the epochs still to run (shown with ``trainer.progress`` on rank 0)."""
    from tqdm import tqdm

    start = state.epoch + 1
    return tqdm(range(start, job.epochs), desc=f"train {job.model.name}", dynamic_ncols=True, file=sys.stderr,
                disable=not (job.cfg.trainer.progress and job.info.is_main), initial=start, total=job.epochs)


def fit(job: Job, state: TrainState, tracker, bar) -> str:
    """Train `job` over the epochs of `bar` (`epoch_bar`), continuing `state`, until the last epoch,
    early stopping or ``trainer.max_minutes``. After every epoch `state` holds its metrics and the best
    weights so far; rank 0 writes the resume file every ``trainer.save_every`` epochs and at the end.
    Returns why it stopped."""
    t = job.cfg.trainer
    sched = LrSchedule(t.scheduler, t.optimizer.lr, job.epochs, state.lr_schedule)
    stopper = EarlyStopping(t.early_stopping, state.early_stopping)
    monitor = str(t.early_stopping.monitor)
    for epoch in bar:
        te = time.time()
        lr = sched.lr(epoch)
        row = {"epoch": epoch + 1, "lr": lr}
        row.update(job.train_epoch(epoch, lr))
        # validation, early stopping and the kept epoch see the averaged weights when there are some
        with job.averaged():
            val = job.evaluate(shard=True, sets=job.val_sets)
            row.update({f"val_{k}": v for k, v in val.items() if k != "frames"})
            if monitor not in row:
                raise ConfigError(f"trainer.early_stopping.monitor: no per-epoch metric {monitor!r} "
                                  f"(have: {', '.join(sorted(row))})")
            if stopper.update(float(row[monitor]), epoch):
                state.best = job.weights()
        sched.observe(row["val_loss"])
        row["epoch_seconds"] = time.time() - te
        _log_epoch(job, row)
        state.epoch = epoch
        state.history.append(row)
        tracker.log_metrics({k: v for k, v in row.items() if k != "epoch"}, step=epoch + 1)
        bar.set_postfix({k: f"{row[k]:.4g}" for k in ("train_loss", "val_loss") if k in row})
        last = epoch == job.epochs - 1 or stopper.should_stop
        over_time = t.max_minutes is not None and (time.time() - job.started) / 60.0 > float(t.max_minutes)
        over_time = ddp.all_sum([float(over_time)])[0] > 0  # every rank stops at the same epoch
        if job.info.is_main and ((epoch + 1) % int(t.save_every) == 0 or last or over_time):
            save_state(state_path(job.run_dir), job, state)
        if stopper.should_stop:
            return f"early stopping (best epoch {stopper.state['best_epoch'] + 1})"
        if over_time:
            return f"max_minutes {t.max_minutes}"
    return "epochs"


def _log_epoch(job: Job, row: dict) -> None:
    """One line per epoch on rank 0 when there is no progress bar."""
    if job.info.is_main and not job.cfg.trainer.progress:
        log.info("epoch %d/%d %s (%.1f s)", row["epoch"], job.epochs, " ".join(
            f"{k} {row[k]:.4g}" for k in ("train_loss", "train_mse", "val_loss", "val_mse", "val_accuracy")
            if k in row), row["epoch_seconds"])

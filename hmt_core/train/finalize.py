"""After the epoch loop: the kept weights back in the model, the steering low-pass, the final held-out
metrics (always on laps the network never trained on: accuracy and confusion matrices per direction for
classifiers, MSE per direction for servants), the checkpoint, the plots, the MLflow artifacts and the
run's result dict."""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hmt_core.data.datasets import steering_target
from hmt_core.data.frames import FramesFile
from hmt_core.models.checkpoint import save_checkpoint
from hmt_core.models.dispatcher import fit_smoothing, low_pass, run_starts, servant_outputs
from hmt_core.models.summary import summary_table
from . import distributed as ddp
from .job import Job, by_direction, fit_input
from .loop import TrainState, state_path
from .metrics import headline_metric
from .plots import confusion_matrix, plot_confusion, plot_predictions

log = logging.getLogger("hmt_core.train")


def checkpoint_path(run_dir: str | Path, model_name: str) -> Path:
    """Where a training run in `run_dir` writes its model checkpoint."""
    return Path(run_dir) / f"{model_name}.safetensors"


def finalize(job: Job, state: TrainState, tracker, stop_reason: str) -> dict:
    """Every rank: the kept epoch's weights back in the model. Rank 0: smoothing, final metrics,
    checkpoint, plots and artifacts; returns the result dict (empty on the other ranks)."""
    ddp.barrier()
    if state.best is not None:
        job.load_weights(state.best)
    result: dict[str, Any] = {}
    if job.info.is_main:
        smoothing = choose_smoothing(job)
        metrics, extra = final_metrics(job)
        metrics.update(validation_metrics(job))
        metrics["best_epoch"] = state.early_stopping["best_epoch"] + 1
        metrics["epochs_run"] = len(state.history)
        metrics["train_minutes"] = (time.time() - job.started) / 60.0
        ckpt = checkpoint_path(job.run_dir, job.model.name)
        save_checkpoint(job.model, ckpt, job.cfg, checkpoint_meta(job, state, metrics, tracker.run_id, smoothing))
        artifacts = write_artifacts(job, extra)
        tracker.log_metrics(metrics)
        for p in artifacts:
            tracker.log_artifact(p)
        if job.cfg.tracking.log_checkpoint:
            tracker.log_artifact(ckpt, "checkpoint")
        tracker.set_tags({"hmt.checkpoint": str(ckpt), "hmt.stop_reason": stop_reason})
        result = {
            "model": job.model.name, "role": job.role, "task": job.task, "metrics": metrics,
            "checkpoint": str(ckpt), "state": str(state_path(job.run_dir)), "run_id": tracker.run_id,
            "experiment_id": tracker.experiment_id, "run_dir": str(job.run_dir), "n_params": job.model.n_params,
            "step_macs": job.model.step_macs(), "history": state.history, "stop_reason": stop_reason,
            "train_laps": [str(p) for p in job.train_laps], "test_laps": [str(p) for p in job.test_laps],
            "laps_hash": job.laps_hash,
        }
        key = headline_metric(job.role)
        log.info("%s: %s %.4g on %d held-out frames (%s%s); checkpoint %s", job.model.name, key, metrics[key],
                 metrics["test_frames"], stop_reason,
                 f"; steering low-pass {job.model.smoothing:g}, unfiltered {metrics['test_mse_raw']:.4g}"
                 if "test_mse_raw" in metrics else "", ckpt)
    ddp.barrier()
    return result


def checkpoint_meta(job: Job, state: TrainState, metrics: dict, run_id: str | None,
                    smoothing: dict | None) -> dict[str, Any]:
    """What the checkpoint stores besides the model and the config."""
    return {
        "task": job.task, "metrics": metrics, "history": state.history,
        "laps": {"train": [p.name for p in job.train_laps], "test": [p.name for p in job.test_laps],
                 "validation": [p.name for p in job.val_laps]},
        "laps_hash": job.laps_hash, "mlflow_run_id": run_id,
        **({"smoothing": smoothing} if smoothing else {}),
    }


def write_artifacts(job: Job, extra: dict) -> list[Path]:
    """The plots (and a classifier's confusion matrices as JSON) and the model summary in the run
    folder; returns the files to log to MLflow."""
    run_dir, name = job.run_dir, job.model.name
    files = []
    if job.role == "classifier":
        classes = [x.name for x in job.tasks]
        files.append(plot_confusion(extra["confusion"], classes, run_dir / "confusion_matrix.png",
                                    title=f"{name}, held-out laps"))
        cm_json = {k: v.tolist() for k, v in extra["confusion"].items()}
        (run_dir / "confusion_matrix.json").write_text(json.dumps({"classes": classes, "matrices": cm_json},
                                                                  indent=1))
        files.append(run_dir / "confusion_matrix.json")
    else:
        files.append(plot_predictions(extra["series"], run_dir / "predictions.png",
                                      title=f"{name}: predicted vs ground-truth steering, held-out laps"))
    (run_dir / "summary.txt").write_text(summary_table(job.model) + "\n")
    return files


@torch.no_grad()
def lap_outputs(job: Job, laps, target: str = "steering") -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(direction, raw steering, ground truth) for every contiguous run of the servant's task frames in
    `laps` (every frame of a lap without a task), each output from its own window as the dispatcher
    computes it on the car; the ground truth is `target`'s (`hmt_core.data.datasets.steering_target`)."""
    model = job.model.eval()
    runs = []
    for p in laps:
        with FramesFile(p) as f:
            zones, direction = np.asarray(f.zone[:]), f.direction
            gt = steering_target(f, target, job.lead)
            rows = np.arange(len(zones)) if job.task is None else np.flatnonzero(zones == int(job.task))
            if not len(rows):
                continue
            x = f.x[:]
        if tuple(x.shape[1:]) != tuple(model.input_shape):
            x = fit_input(torch.as_tensor(x), model.input_shape)
        pred = servant_outputs(model, x, rows, job.device)
        cut = np.flatnonzero(run_starts(rows))[1:]
        runs += [(direction, a, b) for a, b in zip(np.split(pred, cut), np.split(gt[rows], cut))]
    return runs


def choose_smoothing(job: Job) -> dict[str, Any] | None:
    """Apply ``trainer.smoothing`` to a trained servant: null keeps the model config's `smoothing`; a
    number sets it; ``auto`` fits it on the validation laps (the test laps without them), each run of
    the servant's frames filtered from its start (`hmt_core.models.dispatcher.fit_smoothing`). The value goes
    into the model config the checkpoint stores, so the dispatcher applies it. Returns what was chosen
    (with the validation MSE of each candidate for auto), or None."""
    v = job.smoothing_spec
    if v is None or job.role != "servant":
        return None
    table = None
    if v == "auto":
        runs = lap_outputs(job, job.val_laps, job.val_target) if job.val_laps else lap_outputs(job, job.test_laps)
        value, table = fit_smoothing([r[1] for r in runs], [r[2] for r in runs])
    else:
        value = v
    job.model.smoothing = value
    job.model.cfg["smoothing"] = value
    return {"smoothing": value, **({"val_mse_by_smoothing": table} if table else {})}


def validation_metrics(job: Job) -> dict[str, Any]:
    """The kept model's figures on the validation laps (``val_loss``, ``val_frames`` and ``val_accuracy``
    or ``val_mse``, the network's own output without the low-pass), what a sweep may choose on; empty
    without validation laps (``data.val_laps_per_direction=0``)."""
    if not job.val_laps:
        return {}
    res = job.evaluate(shard=False, sets=job.val_sets)
    out = {"val_loss": res["loss"], "val_frames": res["frames"]}
    out.update({"val_accuracy": res["accuracy"]} if job.role == "classifier" else {"val_mse": res["mse"]})
    return out


def final_metrics(job: Job) -> tuple[dict[str, Any], dict]:
    """The held-out metrics of the model as it is (overall and by direction; a smoothed servant's of its
    low-passed steering, the unfiltered MSE as ``test_mse_raw``) and the data for the plots
    (``confusion`` or ``series``)."""
    res = job.evaluate(shard=False, keep=True)
    metrics: dict[str, Any] = {"test_loss": res["loss"], "test_frames": res["frames"]}
    extra: dict[str, Any] = {}
    if job.role == "classifier":
        metrics["test_accuracy"] = res["accuracy"]
        n = len(job.tasks)
        cms = {}
        for d, (y, p) in res["by_direction"].items():
            cm = confusion_matrix(y, p, n)
            cms[d] = cm
            metrics[f"test_accuracy_{d}"] = float(np.trace(cm) / max(1, cm.sum()))
        if len(cms) > 1:
            cms["all"] = sum(cms.values())
        extra["confusion"] = cms
        return metrics, extra
    metrics["test_mse"] = res["mse"]
    for d, (y, p) in res["by_direction"].items():
        metrics[f"test_mse_{d}"] = float(np.mean((y - p) ** 2)) if len(y) else float("nan")
    extra["series"] = res["by_direction"]
    if res["by_direction"]:
        y, p = (np.concatenate(v) for v in zip(*res["by_direction"].values()))
        if note := stalled(y, p):
            log.warning("%s: %s", job.model.name, note)
    if job.role == "servant" and job.model.smoothing:
        smoothed, extra["series"] = smoothed_metrics(job)
        metrics.update({"test_mse_raw": metrics["test_mse"], **smoothed})
    return metrics, extra


STALLED_STD = 0.02  # a servant whose steering varies less than this share of its label's has stopped learning


def stalled(target: np.ndarray, pred: np.ndarray) -> str | None:
    """A line saying that a servant steers (nearly) one constant value over held-out frames whose label varies,
    which is what a stalled training leaves (its MSE is then the label's variance); None otherwise."""
    t, p = float(np.std(target)), float(np.std(pred))
    if len(target) < 2 or t == 0 or p >= STALLED_STD * t:
        return None
    return (f"its steering is constant on the held-out frames (std {p:.3g} against the label's {t:.3g}, MSE "
            f"{float(np.mean((target - pred) ** 2)):.4g} ~ the label's variance {t * t:.4g}): the training stalled; "
            "try trainer.scheduler.warmup_epochs=1 or a lower trainer.optimizer.lr")


def smoothed_metrics(job: Job) -> tuple[dict[str, float], dict[str, tuple[np.ndarray, np.ndarray]]]:
    """(the held-out MSEs of a smoothed servant's low-passed steering, and the series to plot: ground
    truth and low-passed output by direction)."""
    by_dir: dict[str, tuple[list, list]] = {}
    for d, pred, gt in lap_outputs(job, job.test_laps):
        by_dir.setdefault(d, ([], []))
        by_dir[d][0].append(gt)
        by_dir[d][1].append(low_pass(pred, job.model.smoothing))
    series = {d: (np.concatenate(y), np.concatenate(p)) for d, (y, p) in by_direction(by_dir)}
    err = np.concatenate([(p - y) ** 2 for y, p in series.values()])
    mse = float(err.mean())
    metrics = {"test_mse": mse, "test_loss": 0.5 * mse}
    for d, (y, p) in series.items():
        metrics[f"test_mse_{d}"] = float(np.mean((y - p) ** 2))
    metrics["smoothing"] = job.model.smoothing
    return metrics, series

"""The laps an evaluation reads (the training split's test and validation laps) and the dispatcher's
settings fitted on the validation laps: the handover at a task switch (``handover=auto``) and the task
filter of the MCN's probabilities (``task_filter=auto``)."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from omegaconf import DictConfig

from hmt_core.data.datasets import steering_target
from hmt_core.data.frames import FramesFile
from hmt_core.errors import ConfigError
from hmt_core.models.checkpoint import (TASK_FILTER_FILE, load_handover_fit, load_task_filter_fit, save_handover_fit,
                                       save_task_filter_fit)
from hmt_core.config.schema import handover_value, task_filter_value
from hmt_core.models.dispatcher import Dispatcher
from hmt_core.data.splits import Splits
from hmt_core.train.laps import data_splits

from .offline import zone_routed

log = logging.getLogger("hmt_core.evaluate")


def _splits(cfg: DictConfig) -> Splits:
    progress = bool((cfg.get("trainer") or {}).get("progress", True))
    return data_splits(cfg, progress=progress)


def test_laps(cfg: DictConfig) -> list[Path]:
    """The held-out test laps of the data config: the same split training made (base laps play no part)."""
    return _splits(cfg).test


def val_laps(cfg: DictConfig) -> list[Path]:
    """The validation laps of the same split (each model's kept epoch and low-pass; ``handover=auto``)."""
    return _splits(cfg).val


def set_handover(dispatcher: Dispatcher, value, cfg: DictConfig, checkpoints: Path | None = None,
                 names: list[str] = (), lead: int = 0, target: str = "steering") -> dict | None:
    """Apply a config's ``handover`` to `dispatcher`: a number of frames, or ``auto``: the value of
    `HANDOVER_GRID` with the lowest whole-lap MSE on the data config's validation laps (the laps that
    chose each model's kept epoch and low-pass; never the test laps). With `checkpoints` (the folder of
    the hierarchy's models `names`) the fit is saved there (``handover.json``), and laps with no
    validation split (another simulator seed, all held out) use the saved fit. `lead`: the servants'
    ``trainer.label_lead``; the fit scores against the target they were trained on (`lead_steering`), or, with
    ``target="expert"`` (servants validated against it: ``trainer.val_target``), against the simulator's
    noise-free expert (`steering_target`). Returns the fit, or None."""
    w = handover_value(value, allow_auto=True)
    if w != "auto":
        dispatcher.handover = w
        return None
    laps = val_laps(cfg)
    if not laps:
        if checkpoints is None:
            raise ConfigError("handover=auto fits the handover on the validation laps, and the data config has none "
                              "(data.val_laps_per_direction=0): give a number of frames")
        fit = load_handover_fit(checkpoints, list(names))
        dispatcher.handover = fit["chosen"]
        log.info("handover=auto: %d frames, as fitted on %d validation laps (%s)", dispatcher.handover,
                 len(fit.get("laps") or []), Path(checkpoints) / "handover.json")
        return fit

    def read():
        for lap in laps:
            with FramesFile(lap) as f:
                yield f.x[:], steering_target(f, target, lead)

    dispatcher.handover, mse = dispatcher.fit_handover(read())
    routed = zone_routed_mse(dispatcher, laps, target, lead)
    log.info("handover=auto: %d frames (whole-lap MSE on %d validation laps: %s; routed by the ground-truth zone: %.3f)",
             dispatcher.handover, len(laps), ", ".join(f"{k} {v:.3f}" for k, v in mse.items()), routed)
    fit = {"chosen": dispatcher.handover, "mse": mse, "zone_routed_mse": routed, "laps": [p.name for p in laps],
           "label_lead": int(lead), "target": target}
    if checkpoints is not None:
        save_handover_fit(checkpoints, list(names), fit)
    return fit


def zone_routed_mse(dispatcher: Dispatcher, laps: list[Path], target: str = "steering", lead: int = 0) -> float:
    """The whole-lap MSE over `laps` with every frame routed by its ground-truth zone (`offline.zone_routed`, the
    report's ground-truth routing) against the same target as the handover fit: set beside the fit's figures, it
    says whether the MCN's routing costs or gains on the laps that chose it."""
    err, n = 0.0, 0
    for lap in laps:
        with FramesFile(lap) as f:
            x, gt, zones = f.x[:], steering_target(f, target, lead), np.asarray(f.zone[:], dtype=np.int64)
        # the hierarchy's own steering only fills the frames of no task's zone: run it only where there are any
        rest = (dispatcher.run_lap(x)["steering"] if (dispatcher.tasks.labels(zones) < 0).any()
                else np.zeros(len(zones), dtype=np.float32))
        routed, _ = zone_routed(dispatcher, x, zones, rest)
        err += float(np.sum((routed - np.asarray(gt, dtype=np.float32)) ** 2))
        n += len(gt)
    return err / max(1, n)


def set_task_filter(dispatcher: Dispatcher, value, cfg: DictConfig, checkpoints: Path | None = None,
                    names: list[str] = ()) -> dict | None:
    """Apply a config's ``task_filter`` to `dispatcher`: a stay probability (0: off), or ``auto``: the value of
    `TASK_FILTER_GRID` whose decisions name the labelled task on the most validation frames (never the test
    laps). With `checkpoints` (the folder of the hierarchy's models `names`) the fit is saved there
    (``task_filter.json``); laps with no validation split use the saved fit. Returns the fit, or None."""
    v = task_filter_value(value, allow_auto=True)
    if v != "auto":
        dispatcher.task_filter = v
        return None
    laps = val_laps(cfg)
    if not laps:
        if checkpoints is None:
            raise ConfigError("task_filter=auto fits the filter on the validation laps, and the data config has none "
                              "(data.val_laps_per_direction=0): give a stay probability")
        fit = load_task_filter_fit(checkpoints, list(names))
        dispatcher.task_filter = fit["chosen"]
        log.info("task_filter=auto: %g, as fitted on %d validation laps (%s)", dispatcher.task_filter,
                 len(fit.get("laps") or []), Path(checkpoints) / TASK_FILTER_FILE)
        return fit
    def read():
        for lap in laps:
            with FramesFile(lap) as f:
                yield f.x[:], dispatcher.tasks.labels(f.zone[:])

    dispatcher.task_filter, acc = dispatcher.fit_task_filter(read())
    log.info("task_filter=auto: %g (MCN accuracy on %d validation laps: %s)", dispatcher.task_filter, len(laps),
             ", ".join(f"{k:g} {v:.4f}" for k, v in acc.items()))
    fit = {"chosen": dispatcher.task_filter, "accuracy": {f"{k:g}": v for k, v in acc.items()},
           "laps": [p.name for p in laps]}
    if checkpoints is not None:
        save_task_filter_fit(checkpoints, list(names), fit)
    return fit

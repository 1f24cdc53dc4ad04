"""Training one network (`hmt train`, ``python -m hmt_core.train model=<name>``): the laps it needs, the
loop, the finalization, tracking.

Config: ``conf/train.yaml`` with groups ``model``, ``paths``, ``data``, ``trainer``, ``tracking``,
``experiment`` (``paper_schedule``: the paper's Table 1) and ``hparams_search`` (Optuna); see
``docs/training.md``. `train(cfg)` trains from a composed ``train`` config and returns its result dict
(metrics, checkpoint, MLflow run id); `prepare(cfg)` pins what must be decided once before workers
start; `run_training(cfg)` is one process's training.

Modules, by job: `optim` (device, seeds, optimizer, LR schedule, early stopping, weight average),
`job` (the model, data and steps of one run), `loop` (`TrainState` and the epoch loop `fit`),
`finalize` (final metrics, checkpoint, plots, result), `objective` (the sweeper's value), `run`
(`train`, `prepare`, `run_training`), `laps` (which laps), `distributed`, `tracking` (MLflow),
`augment`, `plots`, `metrics`.
"""
from __future__ import annotations

from .finalize import checkpoint_path
from .loop import TrainState, fit
from .metrics import headline_metric
from .objective import objective_value
from .optim import EarlyStopping, LrSchedule, WeightAverage, make_optimizer
from .run import prepare, run_training, train

__all__ = ["EarlyStopping", "LrSchedule", "TrainState", "WeightAverage", "checkpoint_path", "fit",
           "headline_metric", "make_optimizer", "objective_value", "prepare", "run_training", "train"]

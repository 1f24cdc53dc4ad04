"""Training one network (`hmt train`): the laps it needs, the loop, the finalization, tracking.

`train(cfg)` trains from a composed ``train`` config and returns its result dict; `prepare(cfg)` pins
what must be decided once before workers start; `run_training(cfg)` is one process's training.
"""
from __future__ import annotations

from .core import checkpoint_path, objective_value, prepare, run_training, train
from .metrics import headline_metric

__all__ = ["checkpoint_path", "headline_metric", "objective_value", "prepare", "run_training", "train"]

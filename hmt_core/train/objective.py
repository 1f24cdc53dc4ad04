"""What a training run returns to a hyper-parameter sweeper (``objective``).

A sweep chooses among its trials, so it may only look at figures of the validation laps: an objective
or a search metric on the test laps (``test_*``) is refused, since the test laps are for the final
figure of the chosen model only.
"""
from __future__ import annotations

import math

from omegaconf import DictConfig, OmegaConf

from hmt_core.errors import ConfigError

COSTS = ("params", "macs")


def _check_metric(key: str, name: str, metrics: dict) -> float:
    if name.startswith("test_"):
        raise ConfigError(f"{key}: {name!r} is a test-lap figure; a sweep chooses on validation laps only "
                          f"(val_mse, val_accuracy, with data.val_laps_per_direction >= 1)")
    if name not in metrics:
        hint = " (the run had no validation laps: set data.val_laps_per_direction >= 1)" if name.startswith("val_") else ""
        raise ConfigError(f"{key}: no final metric named {name!r}{hint} "
                          f"(have: {', '.join(sorted(k for k in metrics if not k.startswith('test_')))})")
    return float(metrics[name])


def objective_value(cfg: DictConfig, result: dict) -> float | None:
    """What the app returns to a sweeper (``objective``):

    - null: nothing;
    - a validation metric name (``val_mse``, ``val_accuracy``, ``val_loss``): that metric of the kept model;
    - ``shallow``: the architecture-search objective, lower is better, with ``cost`` the log10 of the
      network's parameters (``search.cost: params``) or of its MACs per live step (``macs``):
      ``cost`` when ``search.metric`` is within ``search.bound`` (below it for an error such as the
      paper's MSE bound of 20; at or above it for an accuracy), else ``cost + penalty * (1 + miss)``
      with ``miss`` the relative distance to the bound. With ``penalty`` (10) above any log10 cost,
      every network within the bound beats every network outside it; among those within it the
      cheapest wins, among those outside it the closest to the bound.
    """
    obj = cfg.get("objective")
    if obj is None:
        return None
    m = result["metrics"]
    if obj != "shallow":
        return _check_metric("objective", str(obj), m)
    s = cfg.get("search") or OmegaConf.create({})
    metric = str(s.get("metric", "val_mse"))
    bound, penalty, cost = float(s.get("bound", 20.0)), float(s.get("penalty", 10.0)), str(s.get("cost", "params"))
    if cost not in COSTS:
        raise ConfigError(f"search.cost: must be one of {COSTS}, got {cost!r}")
    value = _check_metric("search.metric", metric, m)
    size = math.log10(max(1, int(result["n_params"] if cost == "params" else result["step_macs"])))
    higher_is_better = metric.endswith("accuracy")
    within = value >= bound if higher_is_better else value < bound
    if math.isfinite(value) and within:
        return size
    over = abs(value - bound) / bound if math.isfinite(value) else 1e3
    return size + penalty * (1.0 + over)

"""What a training run returns to a hyper-parameter sweeper (``objective``)."""
from __future__ import annotations

import math

from omegaconf import DictConfig, OmegaConf

from hmt_core.errors import ConfigError


def objective_value(cfg: DictConfig, result: dict) -> float | None:
    """What the app returns to a sweeper (``objective``):

    - null: nothing;
    - a metric name (``test_mse``, ``test_accuracy``, ...): that final held-out metric;
    - ``shallow``: the architecture-search objective, lower is better:
      ``log10(parameters)`` when ``search.metric`` < ``search.bound`` (the paper's MSE bound of 20),
      else ``log10(parameters) + penalty * (1 + (metric - bound) / bound)``. With ``penalty`` (10) above
      any log10 parameter count, every network under the bound beats every network over it; among those
      under it the smallest wins, among those over it the closest to the bound.
    """
    obj = cfg.get("objective")
    if obj is None:
        return None
    m = result["metrics"]
    if obj != "shallow":
        if obj not in m:
            raise ConfigError(f"objective: no final metric named {obj!r} (have: {', '.join(sorted(m))})")
        return float(m[obj])
    s = cfg.get("search") or OmegaConf.create({"metric": "test_mse", "bound": 20.0, "penalty": 10.0})
    value = float(m[s.metric])
    size = math.log10(max(1, int(result["n_params"])))
    if math.isfinite(value) and value < s.bound:
        return size
    over = (value - s.bound) / s.bound if math.isfinite(value) else 1e3
    return size + float(s.penalty) * (1.0 + over)

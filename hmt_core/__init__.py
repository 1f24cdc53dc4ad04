"""hmt: hierarchical multi-task end-to-end driving (Solomon & Charette).

The public API, for plugins and notebooks (everything else may move between releases):

- plugins: `hookimpl` (decorate hook functions; the hooks are documented in `hmt_core.hookspecs`),
  `DrivingTask`, `TaskRegistry`, `get_tasks`, and for new layer ops `Op`, `TensorInfo`, `OpError`;
- models: `build_model`, `list_models`, `load_checkpoint`, `Dispatcher`, `SingleServant`;
- errors: `HmtError` (every error hmt reports as one line), `ConfigError`.

Names are imported on first use, so ``import hmt_core`` stays light (no torch).
"""
from __future__ import annotations

import importlib

from .hookspecs import hookimpl

__version__ = "0.1.0"

_EXPORTS = {
    "DrivingTask": "hmt_core.tasks", "TaskRegistry": "hmt_core.tasks", "get_tasks": "hmt_core.tasks",
    "DIRECTIONS": "hmt_core.tasks",
    "Op": "hmt_core.models.ops", "TensorInfo": "hmt_core.models.ops", "OpError": "hmt_core.models.ops",
    "build_model": "hmt_core.models.builder", "list_models": "hmt_core.models.builder",
    "load_checkpoint": "hmt_core.models.checkpoint",
    "Dispatcher": "hmt_core.models.dispatcher", "SingleServant": "hmt_core.models.dispatcher",
    "HmtError": "hmt_core.errors", "ConfigError": "hmt_core.errors",
}

__all__ = ["__version__", "hookimpl", *_EXPORTS]


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

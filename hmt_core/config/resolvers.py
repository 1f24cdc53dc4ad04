"""The OmegaConf resolvers hmt's YAML files use:

- ``${hmt.project:}``: the project folder: the checkout holding ``conf/`` (when ``pyproject.toml`` sits
  beside it), otherwise the current directory (an installed wheel);
- ``${hmt.scaled:n,scale[,minimum]}``: ``max(minimum, round(n * scale))`` (halves round up), used by the
  paper schedule to scale lap counts for small machines.
"""
from __future__ import annotations

import math

from omegaconf import OmegaConf

from .paths import project_dir


def scaled(n, scale, minimum=1) -> int:
    return max(int(minimum), math.floor(float(n) * float(scale) + 0.5))  # half rounds up


def register_resolvers() -> None:
    """Register the resolvers with OmegaConf; idempotent."""
    if not OmegaConf.has_resolver("hmt.project"):
        OmegaConf.register_new_resolver("hmt.project", lambda: str(project_dir()))
    if not OmegaConf.has_resolver("hmt.scaled"):
        OmegaConf.register_new_resolver("hmt.scaled", scaled)

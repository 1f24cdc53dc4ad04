"""Where hmt's configs live: its own ``conf/`` folder and the config folders of the loaded plugins."""
from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from hmt_core.plugins import get_manager

CONF_DIR = Path(str(files("hmt_core.conf")))  # conf/ in a checkout, hmt_core/conf in a wheel
VERSION_BASE = "1.3"


def search_dirs(kind: str | None = None) -> list[Path]:
    """hmt's config folder, then every loaded plugin's (hook ``hmt_config_dirs``), in that order; with
    `kind` (a config group such as ``model`` or ``sim/track``), that group's folder inside each one that
    has it."""
    roots = [CONF_DIR, *get_manager().config_dirs()]
    if kind is None:
        return roots
    return [r / kind for r in roots if (r / kind).is_dir()]


def project_dir() -> Path:
    """The checkout (the folder holding conf/ and pyproject.toml), else the current directory."""
    root = CONF_DIR.parent
    if (root / "pyproject.toml").is_file() and CONF_DIR.name == "conf":
        return root
    return Path.cwd()


def to_plain(x):
    """An OmegaConf node (or anything) as plain Python containers, interpolations resolved."""
    from omegaconf import DictConfig, ListConfig, OmegaConf

    if isinstance(x, (DictConfig, ListConfig)):
        return OmegaConf.to_container(x, resolve=True)
    return x

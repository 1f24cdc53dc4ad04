"""Configuration: hmt's conf/ folder, Hydra app glue, the OmegaConf resolvers and the schemas.

- `paths`: `CONF_DIR`, `search_dirs(kind)` (hmt's and every plugin's config folders), `to_plain`;
- `resolvers`: ``${hmt.project:}`` and ``${hmt.scaled:...}``;
- `schema`: the training schemas (dataclasses), `validate`, `check_overrides`, `sim_seeds`;
- `app`: `hydra_app` (the decorator every command uses) and `compose`.

Importing this package registers the resolvers, the schemas (Hydra ConfigStore group ``schema``) and the
plugins' config search path, once.
"""
from __future__ import annotations

from .app import compose, forward_overrides, hydra_app, register_search_path
from .paths import CONF_DIR, VERSION_BASE, project_dir, search_dirs, to_plain
from .resolvers import register_resolvers
from .schema import register_schemas

__all__ = ["CONF_DIR", "VERSION_BASE", "compose", "forward_overrides", "hydra_app", "project_dir",
           "search_dirs", "to_plain"]


def _register() -> None:
    register_resolvers()
    register_schemas()
    register_search_path()


_register()

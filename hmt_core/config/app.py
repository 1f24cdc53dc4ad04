"""Hydra glue shared by every `python -m hmt_core.<verb>` app.

- `HmtSearchPathPlugin` appends every loaded plugin's config folder (hook ``hmt_config_dirs``), so
  ``model=srn_zone5`` finds YAML shipped by a plugin package. It is registered with Hydra
  with Hydra once, by `hmt_core.config` (no namespace-package scanning needed).
- `hydra_app(config_name, check_schema=..., forwards=...)` is the decorator every app uses: Hydra main
  + one-line errors. ``check_schema=True`` (train) checks the command line's ``trainer.``/``data.``/...
  keys against the training schema first, so a mistyped key is one line and exit 2. An app that
  forwards such keys to the training configs it composes (the demo, the data-efficiency study), or
  reads them from an experiment bundle (evaluate), names those sections in `forwards`: they are checked
  the same way and set whether or not the app's own YAML holds the key (``trainer.ema_epochs=2`` acts
  as ``++trainer.ema_epochs=2``).
- `compose(config_name, overrides)` is the same composition for tests and library code.
"""
from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

import hydra
from hydra.core.config_search_path import ConfigSearchPath
from hydra.core.plugins import Plugins
from hydra.plugins.search_path_plugin import SearchPathPlugin

from hmt_core.errors import cli_errors
from hmt_core.plugins import ENV_VAR, configure_from_cfg, get_manager

from .paths import CONF_DIR, VERSION_BASE
from .schema import check_overrides


class HmtSearchPathPlugin(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        for d in get_manager().config_dirs():
            search_path.append(provider="hmt-plugin", path=f"file://{Path(d).resolve()}")


def register_search_path() -> None:
    """Register `HmtSearchPathPlugin` with Hydra; idempotent."""
    if HmtSearchPathPlugin not in Plugins.instance().discover(SearchPathPlugin):
        Plugins.instance().register(HmtSearchPathPlugin)


def forward_overrides(args: list[str], sections: tuple[str, ...]) -> list[str]:
    """`args` with each plain ``<section>.key=value`` override (section among `sections`) made a force-add
    (``++``), after checking every one against the training schema (ConfigError on an unknown key).
    Other arguments, and ``+``/``++``/``~`` ones, pass unchanged."""
    check_overrides(args)
    out = []
    for a in args:
        head = a.split("=", 1)[0]
        if "=" in a and "." in head and head.split(".", 1)[0] in sections:
            a = "++" + a
        out.append(a)
    return out


def hydra_app(config_name: str, check_schema: bool = False, forwards: tuple[str, ...] = ()):
    """Decorator: a Hydra main over hmt's config folder whose bad input ends in one line, exit 2.
    `check_schema`: check the command line's schema keys first (`schema.check_overrides`);
    `forwards`: also the config sections whose keys the app passes on to training configs
    (`forward_overrides`, which checks them too)."""

    def deco(fn):
        @functools.wraps(fn)
        def task(cfg):
            with cli_errors():
                configure_from_cfg(cfg)
                return fn(cfg)

        hydra_main = hydra.main(version_base=VERSION_BASE, config_path=str(CONF_DIR), config_name=config_name)(task)

        @functools.wraps(fn)
        def entry(*args, **kwargs):
            # `plugins=...` on the command line must act before Hydra builds its search path
            # (plugin config folders), so it is applied to the environment first.
            for arg in sys.argv[1:]:
                if arg.startswith("plugins=") and arg.split("=", 1)[1] not in ("", "null"):
                    os.environ[ENV_VAR] = arg.split("=", 1)[1].strip("[]'\"")
            if check_schema or forwards:
                with cli_errors():
                    sys.argv[1:] = forward_overrides(sys.argv[1:], forwards)
            return hydra_main(*args, **kwargs)

        return entry

    return deco


def compose(config_name: str, overrides: list[str] | None = None, return_hydra_config: bool = False):
    """Compose a config exactly as the app would (for tests and library code)."""
    from hydra import compose as _compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():  # inside a running app (the demo composes train configs)
        return _compose(config_name, overrides=overrides or [], return_hydra_config=return_hydra_config)
    with initialize_config_dir(version_base=VERSION_BASE, config_dir=str(CONF_DIR)):
        return _compose(config_name, overrides=overrides or [], return_hydra_config=return_hydra_config)

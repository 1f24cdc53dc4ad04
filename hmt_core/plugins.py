"""The plugin manager: loads the built-in plugins and the ``hmt`` entry points (filtered), and hands out
each hook's results attributed to the plugin that returned them. It knows nothing of what the hooks mean:
the consumers (`hmt_core.tasks.get_tasks`, `hmt_core.models.builder.layer_ops`, `hmt_core.config`) do."""
from __future__ import annotations

import difflib
import importlib
import os
import re
from functools import lru_cache
from importlib.metadata import entry_points
from pathlib import Path

import pluggy

from . import hookspecs
from .errors import ConfigError
from .hookspecs import hookimpl  # noqa: F401  (kept importable from here)

# The core's own features, loaded by module name as datasette does (no import of them here).
DEFAULT_PLUGINS = {"core": "hmt_core.models.ops", "decision": "hmt_core.decision"}
# Third-party packages a default plugin may need that a car install (hmt-core[car]: a deploy bundle on
# onnxruntime) does not have: without them the plugin is not registered (`unavailable` says why), and
# what needs its hooks fails at its own import of the package.
OPTIONAL_FOR_DEFAULTS = ("torch",)
ENV_VAR = "HMT_PLUGINS"
GROUP = "hmt"


def _selection(spec: str | list[str] | None) -> tuple[set[str] | None, set[str]]:
    """Parse an allow/deny list: 'a,b' allows only a and b; '-c' denies c; empty = all."""
    if spec is None:
        return None, set()
    items = [s.strip() for s in (spec.split(",") if isinstance(spec, str) else spec) if str(s).strip()]
    allow = {s for s in items if not s.startswith("-")}
    deny = {s[1:] for s in items if s.startswith("-")}
    return (allow or None), deny


class HmtPluginManager:
    def __init__(self, select: str | list[str] | None = None):
        self.pm = pluggy.PluginManager("hmt")
        self.pm.add_hookspecs(hookspecs)
        self.unavailable: dict[str, str] = {}
        for name, module in DEFAULT_PLUGINS.items():
            try:
                self.pm.register(importlib.import_module(module), name=name)
            except ModuleNotFoundError as e:
                if (e.name or "").split(".")[0] not in OPTIONAL_FOR_DEFAULTS:
                    raise
                self.unavailable[name] = f"{module} needs {e.name}, which is not installed"
        allow, deny = _selection(select if select is not None else os.environ.get(ENV_VAR))
        self.skipped: list[str] = []
        for ep in sorted(entry_points(group=GROUP), key=lambda e: e.name):
            if (allow is not None and ep.name not in allow) or ep.name in deny:
                self.skipped.append(ep.name)
                continue
            if self.pm.has_plugin(ep.name):
                raise ConfigError(f"two installed plugins use the entry-point name {ep.name!r}")
            self.pm.register(ep.load(), name=ep.name)
        if allow:
            missing = allow - {n for n, _ in self.pm.list_name_plugin()}
            if missing:
                raise ConfigError(f"{ENV_VAR}/plugins names plugins that are not installed: {sorted(missing)}")
        self._check_pending()

    def _check_pending(self) -> None:
        """A hookimpl with no hookspec (a misspelled hook name) is a ConfigError naming the plugin."""
        try:
            self.pm.check_pending()
        except pluggy.PluginValidationError as e:
            name = self.pm.get_name(e.plugin)
            self.pm.unregister(e.plugin)
            hooks = sorted(h for h in dir(hookspecs) if h.startswith("hmt_"))
            m = re.search(r"unknown hook '([^']+)'", str(e))
            hook = m.group(1) if m else "?"
            close = difflib.get_close_matches(hook, hooks, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise ConfigError(f"plugin {name!r} implements an unknown hook {hook!r} ({hint}hmt's hooks: "
                              f"{', '.join(hooks)})") from None

    def register(self, plugin, name: str) -> None:
        """Register a plugin object in-process (tests, notebooks); the same rules as entry points."""
        if self.pm.has_plugin(name):
            raise ConfigError(f"a plugin named {name!r} is already registered")
        self.pm.register(plugin, name=name)
        self._check_pending()

    # --- collection helpers ----------------------------------------------------------------------
    def results(self, hook_name: str) -> list[tuple[str, object]]:
        """(plugin name, result) for every implementation of a hook, in a stable order."""
        hook = getattr(self.pm.hook, hook_name)
        out = []
        for impl in hook.get_hookimpls():
            res = impl.function()
            if res is not None:
                out.append((impl.plugin_name, res))
        return sorted(out, key=lambda t: (t[0] != "core", t[0]))

    @property
    def names(self) -> list[str]:
        return sorted(n for n, _ in self.pm.list_name_plugin())

    def config_dirs(self) -> list[Path]:
        dirs = []
        for _plugin, items in self.results("hmt_config_dirs"):
            dirs.extend(Path(d) for d in items)
        return dirs


@lru_cache(maxsize=8)
def _manager(select: str | None) -> HmtPluginManager:
    return HmtPluginManager(select)


def get_manager(select: str | list[str] | None = None) -> HmtPluginManager:
    """The process-wide manager for a selection (default: $HMT_PLUGINS, else every installed plugin)."""
    if isinstance(select, (list, tuple)):
        select = ",".join(select)
    if select is None:
        select = os.environ.get(ENV_VAR)
    return _manager(select)


def configure_from_cfg(cfg) -> None:
    """Apply a Hydra config's ``plugins`` key (list or comma string) to the process environment, so
    every later ``get_manager()`` in this process uses that selection."""
    sel = cfg.get("plugins") if hasattr(cfg, "get") else None
    if sel:
        os.environ[ENV_VAR] = sel if isinstance(sel, str) else ",".join(str(s) for s in sel)

"""The plugin manager: loads the ``hmt`` entry points (filtered), and collects what they register."""
from __future__ import annotations

import os
from functools import lru_cache
from importlib.metadata import entry_points
from pathlib import Path

import pluggy

from . import hookspecs
from .errors import ConfigError

hookimpl = pluggy.HookimplMarker("hmt")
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
        from . import ops

        self.pm.register(ops, name="core")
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

    def register(self, plugin, name: str) -> None:
        """Register a plugin object in-process (tests, notebooks); the same rules as entry points."""
        if self.pm.has_plugin(name):
            raise ConfigError(f"a plugin named {name!r} is already registered")
        self.pm.register(plugin, name=name)

    # --- collection helpers ----------------------------------------------------------------------
    def _results(self, hook_name: str):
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

    def tasks(self):
        from .tasks import DrivingTask, TaskRegistry

        owners: dict = {}
        tasks = []
        for plugin, items in self._results("hmt_driving_tasks"):
            for item in items:
                t = item if isinstance(item, DrivingTask) else DrivingTask(**dict(item))
                for key in (("id", t.id), ("name", t.name)):
                    if key in owners:
                        raise ConfigError(
                            f"driving task {key[0]} {key[1]!r} is registered twice: by plugin "
                            f"{owners[key]!r} and by plugin {plugin!r}"
                        )
                    owners[key] = plugin
                tasks.append(t)
        return TaskRegistry(tasks)

    def config_dirs(self) -> list[Path]:
        dirs = []
        for _plugin, items in self._results("hmt_config_dirs"):
            dirs.extend(Path(d) for d in items)
        return dirs

    def layer_ops(self) -> dict:
        ops: dict = {}
        owner: dict = {}
        for plugin, mapping in self._results("hmt_layer_ops"):
            for name, cls in mapping.items():
                if name in ops:
                    raise ConfigError(
                        f"layer op {name!r} is registered twice: by plugin {owner[name]!r} and by plugin {plugin!r}"
                    )
                ops[name], owner[name] = cls, plugin
        return ops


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

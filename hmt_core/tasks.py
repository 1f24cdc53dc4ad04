"""Driving tasks (zones) as data. Plugins register them; the MCN has one class per registered task."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .errors import ConfigError
from .plugins import HmtPluginManager, get_manager

DIRECTIONS = ("cw", "ccw")  # the two ways round a track; every per-direction table uses this order


@dataclass(frozen=True)
class DrivingTask:
    id: int
    name: str
    throttle: float
    color: str
    servant: str

    def __post_init__(self):
        if not isinstance(self.id, int) or self.id < 1:
            raise ConfigError(f"driving task {self.name!r}: id must be an integer >= 1, got {self.id!r}")
        if not 0.0 <= float(self.throttle) <= 1.0:
            raise ConfigError(f"driving task {self.name!r}: throttle must be in [0, 1], got {self.throttle!r}")


class TaskRegistry:
    """All registered tasks sorted by id. Index i of the MCN's output is ``tasks[i]``."""

    def __init__(self, tasks):
        self.tasks: list[DrivingTask] = sorted(tasks, key=lambda t: t.id)

    def __len__(self):
        return len(self.tasks)

    def __iter__(self):
        return iter(self.tasks)

    def __getitem__(self, i) -> DrivingTask:
        return self.tasks[i]

    @property
    def ids(self) -> list[int]:
        return [t.id for t in self.tasks]

    def by_id(self, task_id: int) -> DrivingTask:
        for t in self.tasks:
            if t.id == task_id:
                return t
        raise ConfigError(f"no registered driving task has id {task_id} (registered: {self.ids})")

    def by_name(self, name: str) -> DrivingTask:
        for t in self.tasks:
            if t.name == name:
                return t
        raise ConfigError(f"no registered driving task is named {name!r} (registered: {[t.name for t in self.tasks]})")

    def index_of(self, task_id: int) -> int:
        """Class index of a zone id in the MCN output."""
        return self.ids.index(self.by_id(task_id).id)

    def servants(self) -> list[str]:
        """The servant model name of every task, in class order."""
        return [t.servant for t in self.tasks]

    def with_servants(self, servants=None) -> TaskRegistry:
        """This registry with other servants for some tasks (a zoo's ``servants``: task name -> servant
        model name, conf/zoo/); an unknown task name is a ConfigError naming the registered ones."""
        servants = dict(servants or {})
        names = [t.name for t in self.tasks]
        unknown = sorted(set(servants) - set(names))
        if unknown:
            raise ConfigError(f"servants: no driving task named {', '.join(map(repr, unknown))} (registered: {names})")
        return TaskRegistry([replace(t, servant=str(servants.get(t.name, t.servant))) for t in self.tasks])

    def label_map(self):
        """numpy lookup array: zone id -> class index (-1 for unknown ids)."""
        lut = np.full(max(self.ids) + 2, -1, dtype=np.int64)
        for i, t in enumerate(self.tasks):
            lut[t.id] = i
        return lut

    def labels(self, zones) -> np.ndarray:
        """Each frame's class index from its zone id (`label_map`): -1 where the zone is no registered task
        (negative, unlabelled, or beyond the registry's ids)."""
        z = np.asarray(zones, dtype=np.int64)
        lut = self.label_map()
        return np.where((z >= 0) & (z < len(lut)), lut[np.clip(z, 0, len(lut) - 1)], -1)


def get_tasks(select=None) -> TaskRegistry:
    """The registry of every task the selected plugins register (hook ``hmt_driving_tasks``); a task id
    or name registered twice is a ConfigError naming both plugins. `select`: a plugin selection (see
    `hmt_core.plugins.get_manager`) or a manager."""
    pm = select if isinstance(select, HmtPluginManager) else get_manager(select)
    owners: dict = {}
    tasks = []
    for plugin, items in pm.results("hmt_driving_tasks"):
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

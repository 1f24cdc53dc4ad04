"""The decision engine (the paper's Figure 2): from the MCN's probabilities, and where the road forks, the
user's intent, the driving task to hand to a servant.

The MCN names the driving tasks it sees as *options*: every task whose probability reaches the task's
threshold (`DEFAULT_THRESHOLD`, or per task, fitted on validation laps: ``hmt evaluate`` writes
``options.json`` beside the checkpoints). Where the road forks, the options hold the first task of each
route the car can still take; a decision engine weighs them against the user's intent.

Engines are plugins: the hook ``hmt_decision_engines`` returns ``name -> factory``; this module is the
core's plugin and registers the two built-in ones through that same hook:

- ``argmax`` (the default): the most probable task, whatever the options (the paper's MCN; `ArgmaxEngine`).
- ``intent``: `IntentEngine`, with an intent queue: one entry per fork passage, in driving order (a route
  name, ``left``, ``right``, or ``any``), or ``random`` (a seeded draw per passage), or a destination (a
  route or a named segment) that `plan` turns into such a queue. At a fork, once the MCN's options have
  held two or more of the fork's routes' tasks for `ENGAGE` frames in a row, it hands over the intended
  route's task until the options have held at most one of them for `RELEASE` frames (the car has
  committed); then the passage's intent is consumed. Where one route task gives way to another (the end of
  a swerve, merging into the straightaway after it), both are options for a frame or two: that is a zone
  boundary, not a fork, and `ENGAGE` keeps it from taking an intent. With nothing queued it is `argmax`,
  bit for bit.

A factory is called as ``factory(task_ids, route_map, **options)`` with ``task_ids`` the MCN's outputs'
task ids in order, ``route_map`` the forks in driving order (`route_map` of ``hmt_core.sim.track.Track``:
``[{"name", "routes": {route: {"task": id, "side": "left"|"right"|"middle"}}}]``, [] on a track without
forks or on a car without a track file) and the config's ``decision`` keys; it returns an object with
``__call__(probs) -> output index``, ``reset()`` and ``log`` (one dict per fork passage decided).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .errors import ConfigError
from .hookspecs import hookimpl
from .plugins import get_manager

DEFAULT_THRESHOLD = 0.2  # an output at or above this probability is an option (before a fit)
OPTIONS_FILE = "options.json"  # the fitted thresholds, beside the checkpoints (hmt evaluate) and in a bundle
ENGAGE = 3  # frames in a row with two or more of a fork's route tasks among the options: the fork is here
RELEASE = 5  # frames with at most one of the fork's route tasks among the options: the passage is over
SIDES = ("left", "right")
ANY = "any"


class ArgmaxEngine:
    """The most probable task (the default; what the MCN alone does)."""

    def __init__(self, task_ids=(), route_map=(), **_):
        self.log: list[dict] = []

    def reset(self) -> None:
        self.log = []

    def __call__(self, probs) -> int:
        return int(np.argmax(probs))


def _route_names(route_map) -> list[str]:
    return sorted({r for f in route_map for r in f["routes"]})


def resolve_intent(intent: str, fork: dict) -> str | None:
    """An intent at one fork -> the route it names (None for ``any``); ValueError if it names none there."""
    if intent == ANY:
        return None
    if intent in fork["routes"]:
        return intent
    if intent in SIDES:
        for r, info in fork["routes"].items():
            if info["side"] == intent:
                return r
    raise ValueError(intent)


def check_intents(intents, route_map, key: str = "intents") -> list[str]:
    """An intent queue, each entry checked against the fork it will be used at (the k-th entry at the k-th
    fork passage, forks in driving order, lap after lap); one line naming the first bad entry."""
    if intents is None:
        return []
    if isinstance(intents, str):
        intents = [intents]
    out = [str(i) for i in intents]
    if out and not route_map:
        raise ConfigError(f"{key}: the track has no forks, so there is no route to choose (got {out})")
    for k, intent in enumerate(out):
        fork = route_map[k % len(route_map)]
        try:
            resolve_intent(intent, fork)
        except ValueError:
            known = ", ".join([*fork["routes"], *SIDES, ANY])
            raise ConfigError(f"{key}: entry {k + 1} ({intent!r}) is not a route of fork {fork['name']!r}, where "
                              f"it would be used (one of: {known})") from None
    return out


def plan(destination: str, route_map, segments: dict[str, str | None] | None = None, key: str = "destination"
         ) -> list[str]:
    """A destination -> the intent queue that reaches it from the start line: ``any`` at every fork before
    the one whose route leads there, then that route. `destination`: a route name (``fork.route`` or a
    route's own name when it is unique) or a named segment (`segments`: segment name -> the route it is on,
    None on the main loop, which every route reaches: an empty queue). One line when it is not on the track."""
    segments = segments or {}
    forks = list(route_map)
    fork_name, _, route = str(destination).rpartition(".")
    hits = [(k, f) for k, f in enumerate(forks) if (not fork_name or f["name"] == fork_name) and route in f["routes"]]
    if not hits and destination in segments:
        on = segments[destination]
        if on is None:
            return []
        hits = [(k, f) for k, f in enumerate(forks) if on in f["routes"]]
        route = on
    if not hits:
        known = [f"{f['name']}.{r}" for f in forks for r in f["routes"]] + sorted(segments)
        raise ConfigError(f"{key}: {destination!r} is not on the track (routes and named segments: "
                          f"{', '.join(known) or 'none'})")
    if len(hits) > 1:
        raise ConfigError(f"{key}: {destination!r} is a route of {len(hits)} forks "
                          f"({', '.join(f['name'] for _, f in hits)}); say which: <fork>.{route}")
    k, _ = hits[0]
    return [ANY] * k + [route]


class IntentEngine:
    """Hands over the intended route's task at each fork (see the module docstring)."""

    def __init__(self, task_ids, route_map, intents=None, destination=None, segments=None, seed: int = 0,
                 thresholds=None, **_):
        self.task_ids = [int(t) for t in task_ids]
        self.route_map = list(route_map or [])
        self.random = intents == "random"
        if destination is not None and intents is not None:
            raise ConfigError("decision: give intents or a destination, not both")
        if destination is not None:
            queue = plan(destination, self.route_map, segments)
        elif self.random:
            if not self.route_map:
                raise ConfigError("intents: random: the track has no forks, so there is no route to choose")
            queue = []
        else:
            queue = check_intents(intents, self.route_map)
        self.queue0 = list(queue)
        thr = DEFAULT_THRESHOLD if thresholds is None else thresholds
        self.thresholds = np.broadcast_to(np.asarray(thr, dtype=np.float64), (len(self.task_ids),)).copy()
        self.seed = int(seed)
        self.reset()

    def reset(self) -> None:
        self.queue = list(self.queue0)
        self.rng = np.random.default_rng([self.seed, 31])
        self.k = 0  # fork passages decided so far
        self.engaged: str | None = None  # the route handed over at the fork under way
        self.ahead = 0  # frames in a row, not engaged, with two or more of the fork's route tasks as options
        self.quiet = 0
        self.log: list[dict] = []

    def push(self, intent: str) -> None:
        """Queue one more intent (a key, a transmitter channel, the live page): for the next fork not yet
        decided. One line when no fork of the track has such a route."""
        intent = str(intent)
        known = {*_route_names(self.route_map), *SIDES, ANY}
        if intent not in known:
            raise ConfigError(f"intent: {intent!r} is not a route of this track (one of: {', '.join(sorted(known))})")
        self.random = False
        self.queue.append(intent)

    def _index(self, task: int) -> int | None:
        return self.task_ids.index(task) if task in self.task_ids else None

    def _intent(self, fork: dict) -> str | None:
        if self.random:
            names = list(fork["routes"])
            return names[int(self.rng.integers(len(names)))]
        if not self.queue:
            return None
        return resolve_intent(self.queue[0], fork)

    def options(self, probs) -> list[int]:
        """Output indices whose probability reaches their threshold."""
        return [int(i) for i in np.flatnonzero(np.asarray(probs) >= self.thresholds)]

    def __call__(self, probs) -> int:
        if not self.route_map or (not self.random and not self.queue and self.engaged is None):
            return int(np.argmax(probs))
        fork = self.route_map[self.k % len(self.route_map)]
        route_idx = {r: self._index(info["task"]) for r, info in fork["routes"].items()}
        seen = [r for r, i in route_idx.items() if i is not None and i in self.options(probs)]
        if self.engaged is None:
            self.ahead = self.ahead + 1 if len(seen) >= 2 else 0
            if self.ahead < ENGAGE:
                return int(np.argmax(probs))
            self.ahead = 0
            route = self._intent(fork)
            self.engaged = route or ""
            self.quiet = 0
            self.log.append({"passage": self.k, "fork": fork["name"], "intended": route})
        if len(seen) <= 1:
            self.quiet += 1
            if self.quiet >= RELEASE:
                self.engaged = None
                self.k += 1
                if self.queue and not self.random:
                    self.queue.pop(0)
        else:
            self.quiet = 0
        i = route_idx.get(self.engaged) if self.engaged else None
        return int(np.argmax(probs)) if i is None else int(i)


def read_thresholds(folder, names: list[str]) -> list[float] | None:
    """The option thresholds ``hmt evaluate`` fitted (``<folder>/options.json``), in the order of `names`
    (the MCN's tasks); None where there is no such file (the engine then uses `DEFAULT_THRESHOLD`)."""
    path = Path(str(folder)) / OPTIONS_FILE
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
        return [float(doc["thresholds"].get(n, DEFAULT_THRESHOLD)) for n in names]
    except (ValueError, KeyError, TypeError, AttributeError):
        raise ConfigError("not an options file of hmt evaluate ({thresholds: {task: value}})", path) from None


@hookimpl
def hmt_decision_engines():
    return {"argmax": ArgmaxEngine, "intent": IntentEngine}


def engine_names(pm=None) -> dict[str, object]:
    """Every registered engine: name -> factory (one line when two plugins register one name)."""
    out: dict[str, object] = {}
    for plugin, engines in (pm or get_manager()).results("hmt_decision_engines"):
        for name, factory in dict(engines).items():
            if name in out:
                raise ConfigError(f"decision engine {name!r} is registered twice (again by plugin {plugin!r})")
            out[name] = factory
    return out


def make_engine(name: str, task_ids, route_map=(), pm=None, **options):
    """The engine `name` (``decision.engine``) for an MCN whose outputs are `task_ids`."""
    engines = engine_names(pm)
    if name not in engines:
        raise ConfigError(f"decision.engine: unknown engine {name!r} (registered: {', '.join(sorted(engines))})")
    return engines[name](list(task_ids), list(route_map), **options)

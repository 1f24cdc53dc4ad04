"""The hmt plugin API. Every hook here is how a plugin adds something to hmt.

A plugin is a Python module (or object) with functions named like the hooks below, decorated with
`hmt_core.hookimpl` (defined here, re-exported by ``hmt_core``), and published under the entry-point group ``hmt`` in its package metadata::

    [project.entry-points.hmt]
    my_task = "my_package.plugin"

hmt's own features use the very same hooks: the paper's networks and five driving tasks come from the
bundled plugin ``hmt_zoo`` (``plugins/hmt_zoo``), and the builder's layer ops from the core's built-in
plugin ``hmt_core.models.ops`` (loaded by name, as ``core``). Nothing is special-cased.

Which plugins load can be limited with the environment variable ``HMT_PLUGINS`` (a comma-separated
allow-list of entry-point names; ``-name`` entries deny instead) or the Hydra key ``plugins`` in any
app's config. The built-in ``core`` plugin always loads.

Names must be unique across plugins: two plugins registering the same task id, task name or layer op
end with an error naming both plugins. A plugin function decorated with `hookimpl` whose name is not a
hook below (a misspelling) is an error when the plugin loads, not silently ignored.
"""
from __future__ import annotations

import pluggy

hookspec = pluggy.HookspecMarker("hmt")
hookimpl = pluggy.HookimplMarker("hmt")


@hookspec
def hmt_driving_tasks():
    """Return a list of driving tasks (``hmt_core.tasks.DrivingTask`` or plain dicts with the same keys).

    A task has:
      - ``id`` (int >= 1): the zone label written into lap logs; the MCN's classes are all
        registered tasks sorted by id, so the order is stable whatever the plugin load order;
      - ``name`` (str): a short unique name (``straightaway``, ``swerve``, ...);
      - ``throttle`` (float in [0, 1]): the throttle the car drives at while in this task;
      - ``color`` (str): a matplotlib colour for plots;
      - ``servant`` (str): the model config (``conf/model/<servant>.yaml`` on the search path) of the
        Servant Regression Network that drives this task.
    """


@hookspec
def hmt_config_dirs():
    """Return a list of folders (str or Path) holding Hydra configs to put on the search path.

    A folder is laid out like hmt's own ``conf/``: ``model/<name>.yaml`` adds a model,
    ``sim/track/<name>.yaml`` a track, ``experiment/<name>.yaml`` an experiment bundle, and so on.
    """


@hookspec
def hmt_layer_ops():
    """Return a mapping ``op name -> op class`` for the layer builder.

    An op class subclasses ``hmt_core.Op``: it is built from the layer's YAML keys, is told the
    shapes of its inputs, and reports its output shape, its ``torch.nn.Module``, and its
    multiply-accumulates. See ``hmt_core/models/ops.py`` for the built-in ops (conv2d, linear, rnn, ...).
    """


@hookspec
def hmt_segment_generators():
    """Return a mapping ``task name (or id) -> generator``: how `hmt sim generate` draws one piece of
    that driving task's road on a procedural track (``hmt_core.sim.generate``, docs/tracks.md).

    A generator is called as ``generator(rng, limits)`` with ``rng`` a seeded ``numpy.random.Generator``
    (draw every random number from it: the same seed gives byte-identical tracks) and ``limits`` a
    mapping of what the car and the track allow:
      - ``lane_width`` (m): this track's lane, between the two cone rows;
      - ``cone_radius`` (m);
      - ``min_radius``, ``max_radius`` (m): the arc radii it may use (``min_radius`` is at least what
        the vehicle can turn, with margin, and leaves the inner cone row room);
      - ``straight`` (m): ``(shortest, longest)`` straight;
      - ``min_turn_radius`` (m): the vehicle's own minimum turning radius;
      - ``ranges``: the generated set's ``ranges`` for this task, ``{key: (low, high)}`` (often empty):
        read them as ``limits["ranges"].get("radius", (1.5, 2.0))`` so that a set can move the task's draws;
        a key a set gives and the generator never reads is an error naming the keys it does read.
    It returns the piece: a list of segments in the track schema without ``zone`` (the generator adds
    it), ``{"straight": length}`` or ``{"arc": {"radius": r, "angle_deg": a}}``. Tracks are composed as
    counter-clockwise loops: a positive angle turns with the loop (left), a negative one against it.
    To close the loop the generator may scale the arc angles of pieces that turn (together, by at most
    25 %), lengthen or shorten straight segments (within ``limits["straight"]``, up to 1.5 times its
    longest), change the radius of an arc of 60 deg or more (by at most 25 %, within the radius limits)
    and put a straight of the straight-only task between two curved pieces; every track is then checked
    by the track validator and the vehicle's drivability check.
    A task without a generator does not appear on generated tracks; two plugins generating the same
    task end with an error naming both.
    """


@hookspec
def hmt_decision_engines():
    """Return a mapping ``engine name -> factory``: the decision engines ``decision.engine=<name>`` picks
    (``hmt_core.decision``; the core registers ``argmax`` and ``intent`` through this hook).

    A factory is called as ``factory(task_ids, route_map, **options)``: ``task_ids`` the MCN's outputs'
    task ids in order; ``route_map`` the track's forks in driving order, each
    ``{"name": fork, "routes": {route: {"task": first task id, "side": "left" | "right" | "middle"}}}``
    ([] without forks); ``options`` the config's ``decision`` keys (``intents``, ``destination``,
    ``seed``, ``thresholds``, ``segments`` and any of the engine's own). It returns an object with
    ``__call__(probs) -> output index`` (``probs``: the MCN's probabilities, one per output), ``reset()``
    (a new run) and ``log``, a list with one dict per fork passage it decided
    (``{"passage", "fork", "intended"}``).
    """

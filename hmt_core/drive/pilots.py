"""Pilots for the drive loop by name: the simulator's expert, a deploy bundle, or trained checkpoints.

A deploy bundle (a folder with ``bundle.json``, written by ``hmt export``) runs on numpy and onnxruntime
(`hmt_core.export.runtime.BundlePilot`): the car's path, which needs no torch. Checkpoints run on torch
(`Dispatcher`, `SingleServant`); on a car install without torch (``pip install hmt-core[car]``) that
side is absent and a checkpoint pilot is one line saying to export a bundle.
"""
from __future__ import annotations

from pathlib import Path

from hmt_core.config.schema import handover_value, smoothing_value, task_filter_value
from hmt_core.errors import ConfigError
from hmt_core.export.runtime import BUNDLE_FILE, BundlePilot
from hmt_core.sim.expert import ExpertPilot
from hmt_core.tasks import get_tasks

try:  # the torch side (training installs); a car install has only the bundle runtime
    from hmt_core.models.checkpoint import load_checkpoint, load_handover_fit, load_models, load_task_filter_fit
    from hmt_core.models.dispatcher import Dispatcher, SingleServant, set_smoothing
except ModuleNotFoundError as e:
    if e.name != "torch":
        raise
    load_checkpoint = load_handover_fit = load_models = load_task_filter_fit = None
    Dispatcher = SingleServant = set_smoothing = None

__all__ = ["is_bundle", "load_models", "load_pilot"]


def is_bundle(spec: str | Path) -> bool:
    """Whether `spec` names a deploy bundle folder (it holds ``bundle.json``)."""
    return str(spec) != "expert" and (Path(str(spec)) / BUNDLE_FILE).is_file()


def _needs_torch(p: Path) -> None:
    if Dispatcher is None:
        raise ConfigError("a checkpoint pilot runs on torch, which this install lacks (a car install: "
                          "hmt-core[car]); export the checkpoints with `hmt export checkpoints=<folder> "
                          "out=<bundle>` and drive pilot=<bundle>", path=p)


def load_pilot(spec: str | Path, classifier: str = "mcn", throttle: float = 0.5, track=None, vehicle=None,
               seed: int = 0, eager: bool = False, smoothing: float | None = None, handover: int | str | None = 0,
               threads: int = 1, providers=None, warm: float | None = None, routes=None, servants=None,
               fuse: bool = False, task_filter: float | str | None = None):
    """``expert`` (needs the simulator's track and vehicle; `routes`: its route at each fork, `Expert`), a
    deploy bundle folder, a folder of
    checkpoints (the hierarchy if it holds the classifier, else its single servant), or one servant
    checkpoint file.
    `eager`: the pilot encodes each frame for every servant (constant latency, see Dispatcher); `warm`:
    else the servants of the tasks the MCN gives at least this probability encode ahead of a switch;
    `smoothing`: overrides every servant's steering low-pass (None: each model's own; 0: off);
    `handover`: frames from a task switch on in which the outgoing and the incoming servant share the
    steering (a number; ``auto``: the fitted value, a checkpoint folder's ``handover.json`` or the
    bundle's own; None: the bundle's own, a hard switch for checkpoints); `task_filter`: the stay probability
    of the dispatcher's filter of the MCN's probabilities over time (``auto``: the checkpoint folder's
    ``task_filter.json`` or the bundle's own; None: the bundle's own, off for checkpoints);
    `threads`: onnxruntime's intra-op threads per network of a bundle; `providers`: its onnxruntime
    execution providers in order of preference (None: the CPU's); `servants`: a checkpoint folder's
    zoo, task name -> servant model (conf/zoo/; a bundle records its own); `fuse`: a checkpoint
    folder's live step runs the first layers its models share in one call (`Dispatcher`)."""

    if str(spec) == "expert":
        if track is None or vehicle is None:
            raise ConfigError("pilot=expert drives the simulator only (it reads the simulator's privileged state)")

        return ExpertPilot(track=track, vehicle=vehicle, seed=seed, routes=routes)
    p = Path(str(spec))
    if is_bundle(p):
        h = None if handover is None else handover_value(handover, allow_auto=True)
        sm = None if smoothing is None else smoothing_value(smoothing, "smoothing (null keeps the bundle's)")
        if int(threads) < 0:
            raise ConfigError(f"threads must be >= 0 (0: onnxruntime's default), got {threads}")
        tf = None if task_filter is None else task_filter_value(task_filter, allow_auto=True)
        return BundlePilot(p, eager=eager, handover=None if h == "auto" else h, smoothing=sm, threads=int(threads),
                           tasks=get_tasks(), providers=list(providers) if providers else None, warm=warm,
                           task_filter=None if tf == "auto" else tf)
    if p.is_dir():
        _needs_torch(p)
        models = load_models(p)
        set_smoothing(models, smoothing)
        if classifier in models:
            tasks = get_tasks().with_servants(servants)
            if handover_value(handover, allow_auto=True) == "auto":
                handover = load_handover_fit(p, [classifier, *tasks.servants()])["chosen"]
            if task_filter_value(task_filter, allow_auto=True) == "auto":
                task_filter = load_task_filter_fit(p, [classifier, *tasks.servants()])["chosen"]
            return Dispatcher.from_registry(models, classifier=classifier, tasks=tasks, eager=eager, handover=handover,
                                            warm=warm, fuse=fuse, task_filter=task_filter)
        servants = [m for m in models.values() if m.role == "servant"]
        if len(servants) == 1:
            return SingleServant(servants[0], throttle=throttle)
        raise ConfigError(f"folder has no classifier {classifier!r} and {len(servants)} servants "
                          f"({sorted(models)}); cannot tell which model drives", path=p)
    if p.is_file():
        _needs_torch(p)
        model, _ = load_checkpoint(p)
        if model.role != "servant":
            raise ConfigError(f"model {model.name!r} is a {model.role}; a single checkpoint must be a servant", path=p)
        set_smoothing({model.name: model}, smoothing)
        return SingleServant(model, throttle=throttle)
    raise ConfigError(f"pilot must be 'expert', a deploy bundle, a folder of checkpoints or a checkpoint file; "
                      f"{str(spec)!r} is none")

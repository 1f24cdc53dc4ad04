"""Pilots for the drive loop by name: the simulator's expert, or trained models from checkpoints."""
from __future__ import annotations

from pathlib import Path

from hmt_core.errors import ConfigError
from hmt_core.models.checkpoint import load_checkpoint, load_handover_fit, load_models
from hmt_core.models.dispatcher import Dispatcher, SingleServant, handover_value, set_smoothing
from hmt_core.sim.expert import ExpertPilot
from hmt_core.tasks import get_tasks

__all__ = ["load_models", "load_pilot"]


def load_pilot(spec: str | Path, classifier: str = "mcn", throttle: float = 0.5, track=None, vehicle=None,
               seed: int = 0, eager: bool = False, smoothing: float | None = None, handover: int | str = 0):
    """``expert`` (needs the simulator's track and vehicle), a folder of checkpoints (the hierarchical
    model if it holds the classifier, else its single servant), or one servant checkpoint file.
    `eager`: the dispatcher encodes each frame for every servant (constant latency, see Dispatcher);
    `smoothing`: overrides every servant's steering low-pass (None: each checkpoint's own; 0: off);
    `handover`: the dispatcher's handover frames at a task switch (0: a hard switch; ``auto``: the
    value evaluate fitted for these checkpoints, from the folder's ``handover.json``)."""

    if str(spec) == "expert":
        if track is None or vehicle is None:
            raise ConfigError("pilot=expert drives the simulator only (it reads the simulator's privileged state)")

        return ExpertPilot(track=track, vehicle=vehicle, seed=seed)
    p = Path(str(spec))
    if p.is_dir():
        models = load_models(p)
        set_smoothing(models, smoothing)
        if classifier in models:
            if handover_value(handover, allow_auto=True) == "auto":

                handover = load_handover_fit(p, [classifier, *get_tasks().servants()])["chosen"]
            return Dispatcher.from_registry(models, classifier=classifier, eager=eager, handover=handover)
        servants = [m for m in models.values() if m.role == "servant"]
        if len(servants) == 1:
            return SingleServant(servants[0], throttle=throttle)
        raise ConfigError(f"folder has no classifier {classifier!r} and {len(servants)} servants "
                          f"({sorted(models)}); cannot tell which model drives", path=p)
    if p.is_file():

        model, _ = load_checkpoint(p)
        if model.role != "servant":
            raise ConfigError(f"model {model.name!r} is a {model.role}; a single checkpoint must be a servant", path=p)
        set_smoothing({model.name: model}, smoothing)
        return SingleServant(model, throttle=throttle)
    raise ConfigError(f"pilot must be 'expert', a folder of checkpoints or a checkpoint file; {str(spec)!r} is none")

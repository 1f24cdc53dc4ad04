"""With checkpoints: what the hierarchy would have done on a recorded lap, frame by frame.

The lap's frames become the network input exactly as on the car (`stereo_to_input`), the `Dispatcher`
runs the lap in order (the MCN's task and probabilities, the hierarchy's steering as `step` would give
it), and every servant steers every frame from its own window (`servant_lap`), so the page can overlay
each against the recorded steering. A frame is "wrong" where the log (or the zone spec) has a
registered zone and the MCN's task differs from it.
"""
from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from hmt_core.data.preprocess import stereo_to_input
from hmt_core.models.checkpoint import load_models
from hmt_core.models.dispatcher import Dispatcher
from hmt_core.tasks import get_tasks

from .laps import open_lap


class Overlays:
    """The checkpoints of one folder, loaded once, and the overlay of each lap, computed once."""

    def __init__(self, folder, classifier: str = "mcn", servants: dict | None = None):
        self.folder = Path(str(folder))
        tasks = get_tasks().with_servants(servants)  # a zoo's task -> servant names (conf/zoo/)
        models = load_models(self.folder, [classifier, *tasks.servants()])
        self.dispatcher = Dispatcher.from_registry(models, classifier=classifier, tasks=tasks)
        self.tasks = tasks
        self._cache: dict[tuple[str, tuple], dict] = {}
        self._lock = threading.Lock()

    def lap(self, path: Path, zones: np.ndarray) -> dict:
        key = (str(path), tuple(int(z) for z in zones))
        with self._lock:  # one lap at a time: torch uses the cores, and a second request waits for the first
            if key not in self._cache:
                self._cache[key] = self._compute(path, np.asarray(zones))
            return self._cache[key]

    def _compute(self, path: Path, zones: np.ndarray) -> dict:
        with open_lap(path) as lap:
            x = np.stack([stereo_to_input(f["left"], f["right"]) for f in lap]) if len(lap) else np.zeros((0, 6, 94, 168), np.uint8)
        d = self.dispatcher
        if len(x) == 0:
            return {"task_id": [], "probs": [], "steering": [], "servants": {}, "wrong": [], "accuracy": None}
        run = d.run_lap(x)
        task = np.asarray(run["task_id"], dtype=np.int64)
        servants = {str(t.id): np.round(d.servant_lap(t.id, x), 3).tolist() for t in self.tasks}
        known = np.isin(zones, [t.id for t in self.tasks])
        wrong = known & (task != zones)
        return {"task_id": task.tolist(), "probs": np.round(run["probs"], 4).tolist(),
                "steering": np.round(run["steering"], 3).tolist(), "servants": servants,
                "wrong": np.flatnonzero(wrong).tolist(),
                "accuracy": float(1.0 - wrong[known].mean()) if known.any() else None}

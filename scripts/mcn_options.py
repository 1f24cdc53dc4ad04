"""The option-set figures of a trained MCN alone (no servants needed): thresholds fitted on the experiment's
validation laps, precision and recall on its test laps, at forks and away (`hmt_core.evaluate.options`,
what `hmt evaluate` reports for a whole hierarchy). docs/results.md, "the fork track".

    python scripts/mcn_options.py runs/fork/checkpoints experiment=fork
"""
from __future__ import annotations

import json
import sys

import numpy as np
import torch

from hmt_core.config import compose
from hmt_core.config.schema import validate
from hmt_core.evaluate.options import fit_thresholds, lap_options, option_metrics
from hmt_core.models.checkpoint import load_models
from hmt_core.tasks import get_tasks
from hmt_core.train.laps import data_splits


class Classifier:
    """The classifier half of a Dispatcher: what `lap_options` needs."""

    def __init__(self, model, tasks):
        self.model, self.tasks = model, list(tasks)

    @torch.no_grad()
    def classify_lap(self, x):
        out = []
        for a in range(0, len(x), 256):
            feats = self.model.encode(torch.as_tensor(np.asarray(x[a:a + 256])))
            out.append(torch.softmax(self.model.decode({k: v[:, None] for k, v in feats.items()}), 1).numpy())
        return np.concatenate(out)


def main(folder: str, *overrides: str) -> None:
    cfg = validate(compose("train", ["model=mcn", "trainer.progress=false", *overrides]))
    _, val, test = data_splits(cfg)
    tasks = get_tasks()
    mcn = Classifier(load_models(folder, ["mcn"])["mcn"], tasks)
    v, t = lap_options(mcn, val), lap_options(mcn, test)
    thr = fit_thresholds(v)
    print(json.dumps({"thresholds": dict(zip([x.name for x in tasks], thr)), "validation_laps": len(v),
                      "test_laps": len(t), "fitted": option_metrics(t, thr)}, indent=1))
    for th in (0.2, 0.1, 0.05):
        m = option_metrics(t, [th] * len(tasks))
        print(f"every threshold {th}: " + "; ".join(
            f"{d} fork recall {m[d]['fork']['recall']:.3f}, away precision {m[d]['away']['precision']:.3f}" for d in m))


if __name__ == "__main__":
    main(*sys.argv[1:])

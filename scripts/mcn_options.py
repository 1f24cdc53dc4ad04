"""A trained MCN alone (no servants needed) on an experiment's test laps: its task accuracy per direction,
split into the laps of test-only tracks (`data.test_tracks`: tracks no training saw) and those of the
training tracks; and its option sets: thresholds fitted on the validation laps, precision and recall at
forks and away (`hmt_core.evaluate.options`, what `hmt evaluate` reports for a whole hierarchy); and, on the
validation laps, how many frames in a row the options name two or more of a fork's route tasks, at the fork
and elsewhere (a zone boundary's overlap: what the intent engine's `ENGAGE` must outlast, `hmt_core.decision`).
docs/results.md, "the fork track" and "tracks never seen".

    python scripts/mcn_options.py runs/fork/checkpoints experiment=fork
    python scripts/mcn_options.py runs/generalize/checkpoints experiment=generalize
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
from hmt_core.sim.track import Track
from hmt_core.tasks import get_tasks
from hmt_core.data.frames import FramesFile
from hmt_core.train.laps import data_splits, held_out_dirs


class Classifier:
    """The classifier half of a Dispatcher: what `lap_options` needs."""

    def __init__(self, model, tasks):
        self.model, self.tasks = model, list(tasks)

    @torch.no_grad()
    def classify_lap(self, x):
        out = []
        for a in range(0, len(x), 256):
            feats = self.model.encode(torch.as_tensor(np.asarray(x[a:a + 256])))
            out.append(self.model.probabilities(self.model.decode({k: v[:, None] for k, v in feats.items()})).numpy())
        return np.concatenate(out)


def main(folder: str, *overrides: str) -> None:
    cfg = validate(compose("train", ["model=mcn", "trainer.progress=false", *overrides]))
    _, val, test = data_splits(cfg)
    tasks = get_tasks()
    name = str(cfg.get("classifier") or "mcn")  # the experiment's classifier (experiment=fork: mcn_options)
    mcn = Classifier(load_models(folder, [name])[name], tasks)
    print(f"classifier {name} ({mcn.model.head} head)")
    v, t = lap_options(mcn, val), lap_options(mcn, test)
    unseen = {str(d.resolve()) for d in held_out_dirs(cfg.data, cfg.paths.data_dir)}
    ids = np.array([x.id for x in tasks])
    hits: dict = {}
    for lap, d in zip(test, t):
        with FramesFile(lap) as f:
            zone = np.asarray(f.zone[:], dtype=np.int64)
        known = np.isin(zone, ids)
        group = ("unseen tracks" if str(lap.parent.resolve()) in unseen else "training tracks", d["direction"])
        ok = ids[np.argmax(d["probs"], 1)][known] == zone[known]
        hits.setdefault(group, []).append(ok)
    for (group, direction), oks in sorted(hits.items()):
        ok = np.concatenate(oks)
        print(f"MCN accuracy, {group}, {direction}: {100 * ok.mean():.1f}% of {len(ok)} frames ({len(oks)} laps)")
    thr = fit_thresholds(v)
    print(json.dumps({"thresholds": dict(zip([x.name for x in tasks], thr)), "validation_laps": len(v),
                      "test_laps": len(t), "fitted": option_metrics(t, thr)}, indent=1))
    forks = Track.load(str(cfg.data.track)).route_map() if cfg.data.source == "sim" else []
    cols = [[int(np.flatnonzero(ids == r["task"])[0]) for r in f["routes"].values()] for f in forks]
    runs: dict = {"at forks": [], "elsewhere": []}
    for d in v:
        for c in cols:
            several = (d["probs"][:, c] >= np.asarray(thr)[c]).sum(1) >= 2
            edges = np.diff(np.r_[0, several.astype(int), 0])
            for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
                runs["at forks" if (d["truth"][a:b].sum(1) >= 2).any() else "elsewhere"].append(int(b - a))
    print("validation laps, runs of frames whose options hold two or more of a fork's route tasks: "
          + "; ".join(f"{k}: {len(r)} runs, {min(r, default=0)}-{max(r, default=0)} frames" for k, r in runs.items()))
    for th in (0.2, 0.1, 0.05):
        m = option_metrics(t, [th] * len(tasks))
        if any(m[d]["fork_frames"] for d in m):
            print(f"every threshold {th}: " + "; ".join(
                f"{d} fork recall {m[d]['fork']['recall']:.3f}, away precision {m[d]['away']['precision']:.3f}" for d in m))


if __name__ == "__main__":
    main(*sys.argv[1:])

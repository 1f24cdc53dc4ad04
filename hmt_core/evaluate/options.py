"""The MCN's option set (issue 30): which driving tasks it names as available, against the recorded option
sets (``options`` of the hmt-frames files: at a fork, the first task of every route the car can still take).

An output is an option where its probability reaches its task's threshold. `fit_thresholds` picks each
task's threshold on the validation laps (the F1 of "is this task an option" over the grid), never on the
test laps; `option_metrics` reports precision and recall of the option sets per direction, at forks (frames
with two or more recorded options) and away from them; the thresholds are saved beside the checkpoints
(``options.json``) for the decision engine (`hmt_core.decision`).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hmt_core.data.frames import FramesFile
from hmt_core.decision import DEFAULT_THRESHOLD, OPTIONS_FILE
from hmt_core.tasks import DIRECTIONS

GRID = tuple(np.round(np.arange(0.05, 0.96, 0.05), 2))


def lap_options(dispatcher, laps) -> list[dict]:
    """Per lap: its direction, the MCN's probabilities (N, T) and the recorded option sets as an (N, T) bool
    matrix over the MCN's outputs."""
    ids = [t.id for t in dispatcher.tasks]
    out = []
    for lap in laps:
        with FramesFile(lap) as f:
            x, masks, direction = f.x[:], np.asarray(f.options[:], dtype=np.int64), f.direction
        probs = dispatcher.classify_lap(x)
        truth = np.stack([(masks >> t) & 1 for t in ids], 1).astype(bool)
        out.append({"lap": Path(lap).name, "direction": direction, "probs": probs, "truth": truth})
    return out


def fit_thresholds(data: list[dict], grid=GRID) -> list[float]:
    """Each output's threshold with the best F1 of option membership over `data` (validation laps); the
    default where a task is never an option there."""
    if not data:
        return []
    probs = np.concatenate([d["probs"] for d in data])
    truth = np.concatenate([d["truth"] for d in data])
    out = []
    for j in range(probs.shape[1]):
        if not truth[:, j].any():
            out.append(DEFAULT_THRESHOLD)
            continue
        best = max(grid, key=lambda g: _f1(probs[:, j] >= g, truth[:, j]))
        out.append(float(best))
    return out


def _f1(pred: np.ndarray, truth: np.ndarray) -> float:
    tp = float(np.sum(pred & truth))
    return 2 * tp / max(float(pred.sum() + truth.sum()), 1.0)


def _pr(pred: np.ndarray, truth: np.ndarray) -> dict:
    tp = int(np.sum(pred & truth))
    return {"frames": int(len(pred)), "precision": tp / int(pred.sum()) if pred.sum() else None,
            "recall": tp / int(truth.sum()) if truth.sum() else None}


def option_metrics(data: list[dict], thresholds) -> dict:
    """Per direction: option-set precision and recall over all (frame, task) pairs, at forks (two or more
    recorded options) and away from them."""
    out = {}
    thr = np.asarray(thresholds, dtype=np.float64)
    for d in DIRECTIONS:
        laps = [x for x in data if x["direction"] == d]
        if not laps:
            continue
        probs = np.concatenate([x["probs"] for x in laps])
        truth = np.concatenate([x["truth"] for x in laps])
        pred = probs >= thr
        fork = truth.sum(1) >= 2
        out[d] = {"all": _pr(pred.ravel(), truth.ravel()), "fork": _pr(pred[fork].ravel(), truth[fork].ravel()),
                  "away": _pr(pred[~fork].ravel(), truth[~fork].ravel()), "fork_frames": int(fork.sum())}
        for k in ("fork", "away", "all"):
            out[d][k]["frames"] = int(fork.sum()) if k == "fork" else int((~fork).sum()) if k == "away" else len(fork)
    return out


def option_report(dispatcher, val_laps, test_laps, checkpoints: Path) -> dict:
    """Thresholds fitted on `val_laps` (the default everywhere without them), written to
    ``<checkpoints>/options.json``, and the test laps' option-set figures with them."""
    val = lap_options(dispatcher, val_laps)
    thresholds = fit_thresholds(val) if val else [DEFAULT_THRESHOLD] * len(dispatcher.tasks)
    doc = {"thresholds": dict(zip([t.name for t in dispatcher.tasks], thresholds)),
           "fitted_on": [d["lap"] for d in val]}
    try:
        (Path(checkpoints) / OPTIONS_FILE).write_text(json.dumps(doc, indent=1) + "\n")
    except OSError:
        pass  # a read-only checkpoint folder: the report still has them
    return {"thresholds": thresholds, "fitted_on_validation_laps": len(val),
            "directions": option_metrics(lap_options(dispatcher, test_laps), thresholds)}

"""Which laps train, which validate, which test: a split by lap (never frames of one lap on both sides),
per direction, per dataset folder; and the fingerprint of a set of laps."""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import NamedTuple

import h5py
import numpy as np

from .datasets import split_laps3


class Splits(NamedTuple):
    train: list[Path]
    val: list[Path]
    test: list[Path]


def laps_per_direction(dcfg) -> tuple[int, int, int]:
    """(training, validation, test) laps per direction of a data config (validation: 0 if not given)."""
    return (int(dcfg.train_laps_per_direction), int(dcfg.get("val_laps_per_direction") or 0),
            int(dcfg.test_laps_per_direction))


def _round_robin(parts: list[list[Path]]) -> list[Path]:
    """One list from several, taking one from each in turn (so the first n laps span every folder)."""
    out, k = [], 0
    while any(k < len(p) for p in parts):
        out += [p[k] for p in parts if k < len(p)]
        k += 1
    return out


def split_data(dcfg, files: list[Path], held_out=(), val_only=(), extra_val=(), extra_train=()) -> Splits:
    """(training, validation, test) laps of a data config (``cfg.data``); validation laps are empty unless asked for.
    Each folder of `files` (one per simulator track and seed; a frames folder is one) is split on its own
    with the config's lap counts; the laps of a folder in `held_out` (a test-only track's) are all test laps,
    those of one in `val_only` (a validation-only track's) all validation laps, and with `val_only` given the
    other folders give no validation laps; those of one in `extra_val` (a validation seed's, ``data.val_seeds``)
    are all validation laps too, beside the other folders' own (whose split they do not move), and those of one
    in `extra_train` (a training seed's, ``data.train_seeds``) all training laps, after every other folder's.
    The test split is the union in the folders' order (the test laps of ``data.seed=[1,2]`` are those of
    ``data.seed=1`` followed by those of ``data.seed=2``); the training and validation splits take one lap
    from each folder in turn, so that a model's base laps (the first n of them, `base_laps`) span every track."""
    groups: dict[Path, list[Path]] = {}
    for p in files:
        groups.setdefault(Path(p).parent, []).append(Path(p))
    held = {Path(h).resolve() for h in held_out}
    val = {Path(v).resolve() for v in val_only}
    extra = {Path(v).resolve() for v in extra_val}
    more = {Path(t).resolve() for t in extra_train}
    train_n, val_n, test_n = laps_per_direction(dcfg)
    counts = (train_n, 0 if val else val_n, test_n)
    parts = [([], [], list(g)) if folder.resolve() in held else
             ([], list(g), []) if folder.resolve() in val | extra else
             split_laps3(g, *counts, seed=int(dcfg.split_seed)) for folder, g in groups.items()
             if folder.resolve() not in more]
    added = [list(g) for folder, g in groups.items() if folder.resolve() in more]
    if not parts and not added:
        return Splits([], [], [])
    return Splits(_round_robin([p[0] for p in parts]) + _round_robin(added), _round_robin([p[1] for p in parts]),
                  [x for p in parts for x in p[2]])


def laps_hash(paths: list[Path]) -> str:
    """SHA-256 over the laps' file names, steering and zone labels (cheap: no frames are read)."""
    h = hashlib.sha256()
    for p in sorted(Path(q) for q in paths):
        h.update(p.name.encode())
        with h5py.File(p, "r") as f:
            for key in ("steering", "zone"):
                if key in f:
                    h.update(np.ascontiguousarray(f[key][:]).tobytes())
    return h.hexdigest()

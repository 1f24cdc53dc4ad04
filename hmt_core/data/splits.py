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


def split_data(dcfg, files: list[Path]) -> Splits:
    """(training, validation, test) laps of a data config (``cfg.data``); validation laps are empty unless asked for.
    Each folder of `files` (one per simulator seed; a frames folder is one) is split on its own with the
    config's lap counts, and each split is the union, in the folders' order: the test laps of
    ``data.seed=[1,2]`` are those of ``data.seed=1`` followed by those of ``data.seed=2``."""
    groups: dict[Path, list[Path]] = {}
    for p in files:
        groups.setdefault(Path(p).parent, []).append(Path(p))
    parts = [split_laps3(g, *laps_per_direction(dcfg), seed=int(dcfg.split_seed)) for g in groups.values()]
    return Splits(*([p for part in parts for p in part[i]] for i in range(3))) if parts else Splits([], [], [])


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

"""Training data from hmt-frames files: lap splits, base laps, and the three torch datasets.

Splits are by lap, never by frame: `split_laps` puts each lap (file) on exactly one side, balancing
clockwise and counter-clockwise laps; `base_laps` picks a model's base laps from the training side
(paper, Table 1: some SRNs train on 8 base laps, others on 20), half per direction, in the training
list's order, so a smaller base set is a subset of a larger one.

- `ClassifierDataset`: every frame whose zone is a registered task -> (x (1, 6, H, W) uint8, class index).
- `ServantDataset`: the frames of one zone (or every frame: PilotNet) -> (x (history, 6, H, W) uint8 =
  the frame and its history - 1 predecessors from the same lap, oldest first, y steering float32). The
  history may reach back across a zone boundary; before a lap's first frame, the first frame repeats.
  ``margin=m`` (training, ``trainer.zone_margin``) adds the m frames either side of each run of the zone.
  ``lead=k`` (``trainer.label_lead``): the target is the steering recorded k frames later in the same lap
  (`lead_steering`), the driver's reaction lag taken out of the labels. ``target="expert"``
  (``trainer.target``): the target is the frame's ``expert_steering`` instead, the simulator's noise-free
  expert at that pose (no lag, so never shifted); a file without it is one error naming the file.
- `SegmentDataset`: runs of up to `segment_len` consecutive frames of one zone, with their history
  prepended once, for fast recurrent training: window j = x[j : j + history] has target y[j], exactly
  the `ServantDataset` item of that frame.

File handles: the constructor reads only the small arrays (zone, steering) and closes every file; each
process (each DataLoader worker) opens its own h5py handles lazily on first read, keyed by its pid, so
no handle is ever shared across a fork. ``cache=True`` reads the needed frames into memory once at
construction (forked workers share those pages); ``cache="auto"`` (``data.cache``'s default) does so
when they take at most a quarter of the memory available at that moment (`cache_fits`), else reads
each item from its file. A cached item is the same array as a read one; only the time differs (reading
one frame from an lzf-chunked file costs about a millisecond, more than a shallow network's step).
"""
from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from hmt_core.errors import ConfigError, HmtError
from .frames import CHANNELS, FramesFile
from hmt_core.tasks import DIRECTIONS, TaskRegistry


# --- splits ----------------------------------------------------------------------------------------
def _lap_info(paths) -> list[tuple[Path, str, tuple]]:
    """(path, direction, lap identity) per file; identity = the source lap's recording attributes."""
    out = []
    for p in paths:
        with FramesFile(p) as f:
            a = f.attrs
            ident = (a.get("created_utc"), a.get("track"), a.get("vehicle"), a.get("camera"), a["direction"])
            if a.get("created_utc") is None:  # not from a recorded lap: the file is its own identity
                ident = (str(Path(p).resolve()),)
            out.append((Path(p), f.direction, ident))
    return out


def _interleave(cw: list, ccw: list) -> list:
    out = []
    for i in range(max(len(cw), len(ccw))):
        out += cw[i:i + 1] + ccw[i:i + 1]
    return out


def split_laps(frames_paths, n_train_per_direction: int, n_test_per_direction: int,
               seed: int = 0) -> tuple[list[Path], list[Path]]:
    """Split hmt-frames files by lap into (train, test), n of each per direction (``direction`` attr).

    Laps are shuffled per direction with `seed` (from name order, so the result does not depend on the
    order given); each list alternates cw, ccw. Two files made from the same recorded lap are an error:
    they could otherwise land on both sides."""
    train, _val, test = split_laps3(frames_paths, n_train_per_direction, 0, n_test_per_direction, seed)
    return train, test


def split_laps3(frames_paths, n_train_per_direction: int, n_val_per_direction: int, n_test_per_direction: int,
                seed: int = 0) -> tuple[list[Path], list[Path], list[Path]]:
    """(train, validation, test) laps, as `split_laps`; the test laps are the same whatever the number of
    validation laps (those come after them in the shuffled order)."""
    info = _lap_info(frames_paths)
    seen: dict[tuple, Path] = {}
    for p, _, ident in info:
        if ident in seen:
            raise HmtError(f"{seen[ident].name} and {p.name} are the same lap (same recording); "
                           "a split must not see one lap twice", p)
        seen[ident] = p
    rng = np.random.default_rng(seed)
    train, val, test = {}, {}, {}
    for d in DIRECTIONS:
        laps = sorted((p for p, direction, _ in info if direction == d), key=lambda p: (p.name, str(p)))
        a, b = n_train_per_direction, n_train_per_direction + n_test_per_direction
        need = b + n_val_per_direction
        if len(laps) < need:
            what = f" + {n_val_per_direction} validation" if n_val_per_direction else ""
            raise ConfigError(f"split: {n_train_per_direction} train{what} + {n_test_per_direction} test {d} laps "
                              f"wanted, only {len(laps)} {d} laps given")
        order = [laps[i] for i in rng.permutation(len(laps))]
        train[d], test[d], val[d] = order[:a], order[a:b], order[b:need]
    return (_interleave(train["cw"], train["ccw"]), _interleave(val["cw"], val["ccw"]),
            _interleave(test["cw"], test["ccw"]))


def base_laps(train_paths, n: int | None) -> list[Path]:
    """n base laps from the training laps: the first n/2 clockwise and n/2 counter-clockwise ones in
    the list's order (None: all of them)."""
    paths = [Path(p) for p in train_paths]
    if n is None:
        return paths
    if n < 2 or n % 2:
        raise ConfigError(f"base laps: need an even number >= 2 (half cw, half ccw), got {n}")
    info = _lap_info(paths)
    by = {d: [p for p, direction, _ in info if direction == d] for d in DIRECTIONS}
    for d, laps in by.items():
        if len(laps) < n // 2:
            raise ConfigError(f"base laps: {n} wanted ({n // 2} {d}), the training laps hold {len(laps)} {d}")
    return _interleave(by["cw"][: n // 2], by["ccw"][: n // 2])


# --- datasets --------------------------------------------------------------------------------------
def cache_mode(value) -> bool | str:
    """``data.cache`` as True, False or "auto"; anything else is a one-line ConfigError."""
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.strip().lower() in ("auto", "true", "false"):
        v = value.strip().lower()
        return "auto" if v == "auto" else v == "true"
    raise ConfigError(f"data.cache must be true, false or auto, got {value!r}")


def available_bytes() -> int:
    """Memory the system has available now (Linux: MemAvailable; elsewhere the free physical pages)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def cache_fits(nbytes: int) -> bool:
    """Whether ``cache="auto"`` keeps `nbytes` of frames in memory: at most a quarter of what is available."""
    return nbytes <= available_bytes() // 4


def lead_steering(steering: np.ndarray, lead: int) -> np.ndarray:
    """One lap's steering as a target `lead` frames ahead: frame i gets the steering recorded at frame
    i + lead, the lap's last value repeated past its end. A recorded driver (a person's hands, the
    simulator's expert with its ``hand_tau``) steers a little after the road calls for it; a network fed
    the lagged steering learns the lag, and a recurrent servant, which sees the history, learns it best
    (docs/results.md, "the lag the servants learned"). ``lead=0``: the recorded steering itself."""
    lead = int(lead)
    if lead < 0:
        raise ConfigError(f"trainer.label_lead: must be >= 0 frames, got {lead}")
    s = np.asarray(steering)
    if lead == 0 or len(s) == 0:
        return s
    return np.concatenate([s[lead:], np.repeat(s[-1:], min(lead, len(s)))])[:len(s)]


TARGETS = ("steering", "expert")  # a servant's label: the recorded steering | the noise-free expert's (sim)


def steering_target(f: FramesFile, target: str, lead: int = 0) -> np.ndarray:
    """One lap's servant targets: ``steering``, the recorded steering `lead` frames ahead (`lead_steering`);
    ``expert``, the simulator's noise-free expert at each frame's pose (``expert_steering``: no lag, never
    shifted). A file without the expert's steering (a car's recording, or frames edited before hmt-frames
    version 3) is one `HmtError` naming it."""
    if target == "steering":
        return lead_steering(np.asarray(f.steering, dtype=np.float32), lead)
    if target != "expert":
        raise ConfigError(f"trainer.target: one of {', '.join(TARGETS)}, got {target!r}")
    e = np.asarray(f.expert_steering, dtype=np.float32)
    if len(e) and np.isnan(e).any():
        raise HmtError(f"no expert_steering on {int(np.isnan(e).sum())} of {len(e)} frames (only the simulator "
                       f"records it, from hmt-frames version 3 on); train with trainer.target=steering", f.path)
    return e


class _Frames(Dataset):
    """Shared machinery: per-file metadata, lazy per-process handles, optional in-memory cache."""

    def __init__(self, paths, cache: bool = False, lead: int = 0, target: str = "steering"):
        self.paths = [Path(p) for p in paths]
        if not self.paths:
            raise ConfigError("a dataset needs at least one hmt-frames file")
        self.lead = int(lead)
        self.target = str(target)
        self.zone: list[np.ndarray] = []
        self.steering: list[np.ndarray] = []
        self.direction: list[str] = []
        hw = None
        for p in self.paths:
            with FramesFile(p) as f:
                self.zone.append(f.zone)
                self.steering.append(steering_target(f, self.target, self.lead))
                self.direction.append(f.direction)
                if hw is not None and f.frame_hw != hw:
                    raise HmtError(f"frames are {f.frame_hw[0]}x{f.frame_hw[1]}, the dataset's first file has "
                                   f"{hw[0]}x{hw[1]}", p)
                hw = f.frame_hw
        self.frame_hw = hw
        self.cache = cache_mode(cache)
        self._pid: int | None = None
        self._handles: dict[int, h5py.File] = {}
        self._cached: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # file -> (row of frame or -1, frames)

    # --- reading -------------------------------------------------------------------------------
    def _x(self, fi: int) -> h5py.Dataset:
        if self._pid != os.getpid():  # a fresh process (DataLoader worker): never reuse a parent's handle
            self._pid, self._handles = os.getpid(), {}
        f = self._handles.get(fi)
        if f is None:
            f = self._handles[fi] = h5py.File(self.paths[fi], "r")
        return f["x"]

    def _read(self, fi: int, idx: np.ndarray) -> np.ndarray:
        """Frames `idx` (sorted, may repeat) of file `fi` -> (len(idx), 6, H, W) uint8."""
        if fi in self._cached:
            rows, frames = self._cached[fi]
            return frames[rows[idx]]
        lo, hi = int(idx[0]), int(idx[-1])
        block = self._x(fi)[lo:hi + 1]
        return block if len(block) == len(idx) and lo + len(idx) - 1 == hi else block[idx - lo]

    def _fill_cache(self, needed: dict[int, np.ndarray]) -> None:
        """Read the frames each file needs into memory (contiguous runs read as slices); with
        ``cache="auto"`` only when they fit (`cache_fits`), else `cache` becomes False."""
        needed = {fi: np.unique(idx) for fi, idx in needed.items()}
        if self.cache == "auto":
            frame_bytes = CHANNELS * self.frame_hw[0] * self.frame_hw[1]  # uint8
            self.cache = cache_fits(sum(len(v) for v in needed.values()) * frame_bytes)
            if not self.cache:
                return
        for fi, idx in needed.items():
            if not len(idx):
                continue
            rows = np.full(len(self.zone[fi]), -1, np.int64)
            rows[idx] = np.arange(len(idx))
            with h5py.File(self.paths[fi], "r") as f:
                x = f["x"]
                frames = np.empty((len(idx), *x.shape[1:]), np.uint8)
                breaks = np.flatnonzero(np.diff(idx) != 1) + 1
                for run in np.split(np.arange(len(idx)), breaks):
                    frames[run[0]:run[-1] + 1] = x[idx[run[0]]:idx[run[-1]] + 1]
            self._cached[fi] = (rows, frames)

    def close(self) -> None:
        for f in self._handles.values():
            f.close()
        self._handles = {}

    def __getstate__(self):  # spawn-started workers: pickle without handles
        state = self.__dict__.copy()
        state["_handles"], state["_pid"] = {}, None
        return state

    @staticmethod
    def worker_init_fn(_worker_id: int) -> None:
        """Optional DataLoader worker_init_fn; the per-pid check already gives each worker its handles."""

    # --- bookkeeping ---------------------------------------------------------------------------
    def _item_zones(self) -> np.ndarray:  # zone of each item's target frame
        raise NotImplementedError

    def frames_per_zone(self) -> dict[int, int]:
        """Target frames per zone id in this dataset."""
        z, c = np.unique(self._item_zones(), return_counts=True)
        return {int(a): int(b) for a, b in zip(z, c, strict=True)}


def _zones_at(zone: list[np.ndarray], fis: np.ndarray, idx: np.ndarray) -> np.ndarray:
    out = np.empty(len(idx), np.int64)
    for fi in np.unique(fis):
        sel = fis == fi
        out[sel] = zone[fi][idx[sel]]
    return out


def zone_mask(z: np.ndarray, task_id: int | None, margin: int = 0) -> np.ndarray:
    """Frames of zone `task_id` (None: all) in one lap, widened by `margin` frames either side of each
    run of them (training a servant on the transitions the classifier may hand it)."""
    inside = np.ones(len(z), bool) if task_id is None else (np.asarray(z) == int(task_id))
    if margin > 0 and inside.any():
        m = int(margin)  # "full", then centred: a margin longer than the lap still keeps the lap's length
        inside = np.convolve(inside.astype(np.int32), np.ones(2 * m + 1, np.int32), "full")[m:m + len(inside)] > 0
    return inside


def _history_indices(i: int, history: int) -> np.ndarray:
    """Frame i and its history - 1 predecessors, oldest first, the lap's first frame repeated before 0."""
    return np.clip(np.arange(i - history + 1, i + 1), 0, None)


class ClassifierDataset(_Frames):
    """Every frame whose zone is a registered task: item (x uint8 (1, 6, H, W), label int64 class index
    in the registry's order). Frames of other zones (and unlabelled ones) are skipped. `options`: items
    are (x, label, option targets float32 (n_tasks,)), 1 for every registered task in the frame's recorded
    option set (``options`` of hmt-frames v2; a v1 file's frames: their own zone) and always for the
    label, the targets of a classifier with ``head: options``."""

    def __init__(self, paths, tasks: TaskRegistry, cache: bool = False, options: bool = False):
        super().__init__(paths, cache)
        self.tasks = tasks
        fis, idx, labels, targets = [], [], [], []
        ids = np.asarray(tasks.ids, dtype=np.int64)
        for fi, z in enumerate(self.zone):
            lab = tasks.labels(z)
            keep = np.flatnonzero(lab >= 0)
            fis.append(np.full(len(keep), fi, np.int64))
            idx.append(keep)
            labels.append(lab[keep])
            if options:
                with FramesFile(self.paths[fi]) as f:
                    masks = np.asarray(f.options[:], dtype=np.int64)[keep]
                t = ((masks[:, None] >> ids[None, :]) & 1).astype(np.float32)
                t[np.arange(len(keep)), lab[keep]] = 1.0
                targets.append(t)
        self._fi, self._i, self.labels = np.concatenate(fis), np.concatenate(idx), np.concatenate(labels)
        self.targets = np.concatenate(targets) if options else None
        if self.cache:
            self._fill_cache({fi: self._i[self._fi == fi] for fi in range(len(self.paths))})

    def __len__(self) -> int:
        return len(self._i)

    def __getitem__(self, k: int):
        fi, i = int(self._fi[k]), int(self._i[k])
        x = torch.from_numpy(np.ascontiguousarray(self._read(fi, np.array([i]))))
        label = torch.tensor(self.labels[k], dtype=torch.int64)
        if self.targets is None:
            return x, label
        return x, label, torch.from_numpy(self.targets[k])

    def _item_zones(self) -> np.ndarray:
        return _zones_at(self.zone, self._fi, self._i)


class ServantDataset(_Frames):
    """The frames of zone `task_id` (None: every frame, for PilotNet): item (x uint8 (history, 6, H, W),
    y float32 steering of the newest frame). x is the frame and its history - 1 predecessors in the
    same lap, oldest first; they may belong to other zones; at a lap's start the first frame repeats."""

    def __init__(self, paths, task_id: int | None, history: int, cache: bool = False, margin: int = 0,
                 lead: int = 0, target: str = "steering"):
        super().__init__(paths, cache, lead, target)
        if int(history) < 1 or int(margin) < 0:
            raise ConfigError(f"history must be >= 1 and margin >= 0, got {history} and {margin}")
        self.task_id, self.history = task_id, int(history)
        fis, idx = [], []
        for fi, z in enumerate(self.zone):
            keep = np.flatnonzero(zone_mask(z, task_id, int(margin)))
            fis.append(np.full(len(keep), fi, np.int64))
            idx.append(keep)
        self._fi, self._i = np.concatenate(fis), np.concatenate(idx)
        if self.cache:
            needed = {}
            for fi in range(len(self.paths)):
                own = self._i[self._fi == fi]
                needed[fi] = np.unique(np.clip(own[:, None] - np.arange(self.history)[None, :], 0, None))
            self._fill_cache(needed)

    def __len__(self) -> int:
        return len(self._i)

    def __getitem__(self, k: int):
        fi, i = int(self._fi[k]), int(self._i[k])
        x = self._read(fi, _history_indices(i, self.history))
        return torch.from_numpy(np.ascontiguousarray(x)), torch.tensor(self.steering[fi][i], dtype=torch.float32)

    def _item_zones(self) -> np.ndarray:
        return _zones_at(self.zone, self._fi, self._i)


class SegmentDataset(_Frames):
    """Runs of consecutive frames of zone `task_id` (None: whole laps), cut into segments of up to
    `segment_len` frames. Item: dict ``x`` uint8 (history - 1 + segment_len, 6, H, W) (the segment's
    frames with the history - 1 frames before it prepended, the lap's first frame repeated before 0,
    zeros after a short segment's end), ``y`` float32 (segment_len,), ``mask`` bool (segment_len,)
    (False on padding). Window j is ``x[j : j + history]`` with target ``y[j]``."""

    def __init__(self, paths, task_id: int | None, history: int, segment_len: int, cache: bool = False,
                 margin: int = 0, lead: int = 0, target: str = "steering"):
        super().__init__(paths, cache, lead, target)
        if int(history) < 1 or int(segment_len) < 1 or int(margin) < 0:
            raise ConfigError(f"history and segment_len must be >= 1 and margin >= 0, got {history}, "
                              f"{segment_len} and {margin}")
        self.task_id, self.history, self.segment_len = task_id, int(history), int(segment_len)
        segs = []  # (file, first frame, frames)
        for fi, z in enumerate(self.zone):
            inside = zone_mask(z, task_id, int(margin))
            edges = np.diff(np.concatenate([[0], inside.astype(np.int8), [0]]))
            for start, end in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
                for s in range(start, end, self.segment_len):
                    segs.append((fi, s, min(self.segment_len, end - s)))
        self._segs = np.array(segs, np.int64).reshape(-1, 3)
        if self.cache:
            needed: dict[int, list] = {}
            for fi, s, n in self._segs:
                needed.setdefault(int(fi), []).append(self._indices(int(s), int(n)))
            self._fill_cache({fi: np.concatenate(v) for fi, v in needed.items()})

    def _indices(self, start: int, n: int) -> np.ndarray:
        return np.clip(np.arange(start - self.history + 1, start + n), 0, None)

    def __len__(self) -> int:
        return len(self._segs)

    def __getitem__(self, k: int) -> dict:
        fi, s, n = (int(v) for v in self._segs[k])
        t = self.history - 1 + self.segment_len
        frames = self._read(fi, self._indices(s, n))
        x = np.zeros((t, *frames.shape[1:]), np.uint8)
        x[: len(frames)] = frames
        y = np.zeros(self.segment_len, np.float32)
        y[:n] = self.steering[fi][s:s + n]
        mask = np.zeros(self.segment_len, bool)
        mask[:n] = True
        return {"x": torch.from_numpy(x), "y": torch.from_numpy(y), "mask": torch.from_numpy(mask)}

    @property
    def n_frames(self) -> int:
        """Target frames over all segments (the padding not counted)."""
        return int(self._segs[:, 2].sum()) if len(self._segs) else 0

    def _item_zones(self) -> np.ndarray:
        parts = [self.zone[fi][s:s + n].astype(np.int64) for fi, s, n in self._segs]
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

"""Edited frames (format ``hmt-frames``, version 3): what the editor writes and training reads.

One HDF5 file per lap (spec: ``docs/lap-log.md``): ``x`` (N, 6, 94, 168) uint8 network input (left RGB
then right RGB, one frame per chunk), ``steering`` (N,) float32 in [-100, 100], ``zone`` (N,) int8,
``throttle_pwm`` (N,) uint16, ``frame_rate`` (N,) float32, ``timestamp`` (N,) float64, ``options`` (N,)
uint32 (version 2: the option set, a task bitmask; a version 1 file reads as one option per frame),
``expert_steering`` (N,) float32 (version 3: the simulator's noise-free expert at the frame's pose, NaN where
not known, as on a car; an older file reads as all NaN), and as root attributes the source lap's attributes
plus what the editor did.

`FramesWriter` is atomic: it writes a hidden temporary file in the destination folder and renames it
into place only when complete, so a crash never leaves a half-written file under the real name. It
refuses to replace an existing file unless ``overwrite=True``. A full disk or a file-size limit while
writing (`LapLogFull`) or any other failed write (`LapLogError`, e.g. a read-only folder) removes the
temporary file and raises one error naming the output: nothing is half-written, nothing is left over,
and the process never crashes (a failed HDF5 file is abandoned, never closed twice; see
`hmt_core.data.laplog.abandon`). `FramesFile` validates on open (one `LapLogError` line per problem,
naming the file) and keeps ``x`` lazy.
"""
from __future__ import annotations

import contextlib
import errno
import os
import secrets
from collections.abc import Mapping
from pathlib import Path

import h5py
import numpy as np

from hmt_core.errors import LapLogBusy, LapLogError
from hmt_core.tasks import DIRECTIONS
from .laplog import (ADDED_IN, CLEAN, RESERVE_BYTES, NoSpace, SpaceGuard, _check_attrs, _close_healthy, _H5Reader, abandon,
                     check_dataset, check_size_limit, derive_missing, flush_and_close, open_hdf5, os_fsync,
                     remove_orphans, single_options, write_error)
from .preprocess import NET_HW

FORMAT = "hmt-frames"
VERSION = 3  # 2 added `options`, 3 `expert_steering`
READS = (1, 2, 3)
CHANNELS = 6
SCALARS: dict[str, np.dtype] = {
    "steering": np.dtype(np.float32),
    "zone": np.dtype(np.int8),
    "throttle_pwm": np.dtype(np.uint16),
    "frame_rate": np.dtype(np.float32),
    "timestamp": np.dtype(np.float64),
    "options": np.dtype(np.uint32),
    "expert_steering": np.dtype(np.float32),
}
COMPRESSION = "lzf"
SCALAR_CHUNK = 1024


class FramesWriter:
    """Writes one hmt-frames file atomically. ``with FramesWriter(path, attrs=...) as w: w.append(...)``
    commits on a clean exit and discards the temporary file on an exception.

    `attrs` are the root attributes (at least ``direction``; the editor passes the source lap's
    attributes and its own); ``format`` and ``version`` are set here."""

    def __init__(self, path, *, attrs: Mapping, frame_hw: tuple[int, int] = NET_HW, overwrite: bool = False,
                 compression: str | None = COMPRESSION):
        self.path = Path(path)
        self.overwrite = bool(overwrite)
        if self.path.exists() and not self.overwrite:
            raise LapLogError("exists already; refusing to overwrite it (pass overwrite=True)", self.path)
        if not self.path.parent.is_dir():
            raise LapLogError("the folder does not exist", self.path.parent)
        attrs = dict(attrs)
        if attrs.get("direction") not in DIRECTIONS:
            raise LapLogError(f"attrs: direction must be 'cw' or 'ccw', got {attrs.get('direction')!r}", self.path)
        attrs.update(format=FORMAT, version=np.int64(VERSION))
        self.frame_hw = (int(frame_hw[0]), int(frame_hw[1]))
        self.tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
        remove_orphans(self.path.parent, kinds=("tmp",))  # left by an editor that was killed
        check_size_limit(self.path, 2 * RESERVE_BYTES, "an hmt-frames file")
        self._f = None
        self._guard = None
        self._broken = False  # a write failed: the file can only be abandoned
        self._n = 0
        try:
            self._f = h5py.File(self.tmp, "w", libver="latest")
            self._guard = SpaceGuard(self.tmp, RESERVE_BYTES)
            self._guard.ensure(0)
        except NoSpace as e:
            self.abort()
            raise write_error(e, self.path, "while creating it; nothing was written") from None
        except OSError as e:
            self.abort()
            raise write_error(e, self.path, "while creating it; nothing was written") from None
        try:
            for k, v in attrs.items():
                self._f.attrs[k] = v
            h, w = self.frame_hw
            self._x = self._f.create_dataset("x", shape=(0, CHANNELS, h, w), maxshape=(None, CHANNELS, h, w),
                                             dtype=np.uint8, chunks=(1, CHANNELS, h, w), compression=compression)
            self._s = {name: self._f.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dt,
                                                    chunks=(SCALAR_CHUNK,)) for name, dt in SCALARS.items()}
        except (OSError, RuntimeError) as e:
            self._broken = True
            self.abort()
            raise write_error(e, self.path, "while creating it; nothing was written") from None
        except BaseException:
            self.abort()
            raise

    def __len__(self) -> int:
        return self._n

    def append(self, x, steering, zone, throttle_pwm, frame_rate, timestamp, options=None,
               expert_steering=None) -> None:
        """One frame (x of shape (6, h, w), scalars) or a batch (x (B, 6, h, w), arrays of length B); `options`
        None: each frame's zone alone; `expert_steering` None: not known (NaN)."""
        if self._f is None:
            raise LapLogError("append() after commit() or abort()", self.path)
        x = np.asarray(x)
        if x.ndim == 3:
            x = x[None]
        h, w = self.frame_hw
        if x.ndim != 4 or x.shape[1:] != (CHANNELS, h, w) or x.dtype != np.uint8:
            raise LapLogError(f"x is {x.dtype}{list(x.shape)}, expected uint8 [B, {CHANNELS}, {h}, {w}]", self.path)
        b = x.shape[0]
        if options is None:
            options = single_options(np.atleast_1d(np.asarray(zone)))
        if expert_steering is None:
            expert_steering = np.full(b, np.nan, dtype=np.float32)
        values = {"steering": steering, "zone": zone, "throttle_pwm": throttle_pwm, "frame_rate": frame_rate,
                  "timestamp": timestamp, "options": options, "expert_steering": expert_steering}
        arrays = {}
        for name, v in values.items():
            a = np.atleast_1d(np.asarray(v))
            if a.shape != (b,):
                raise LapLogError(f"{name} has {a.shape[0]} values for {b} frames", self.path)
            arrays[name] = a.astype(SCALARS[name])
        s = arrays["steering"]
        if not np.all(np.isfinite(s)) or np.any(np.abs(s) > 100):
            raise LapLogError("steering must be finite and within [-100, 100]", self.path)
        if np.any(np.abs(arrays["expert_steering"]) > 100):  # NaN compares False; an infinity is > 100
            raise LapLogError("expert_steering must be within [-100, 100] (NaN: not known)", self.path)
        n = self._n
        try:
            self._guard.ensure(x.nbytes + x.nbytes // 8 + 65536)
        except NoSpace as e:
            self.abort()
            raise write_error(e, self.path, f"after {n} frames; nothing was written") from None
        try:
            self._x.resize(n + b, axis=0)
            self._x[n:n + b] = x
            for name, a in arrays.items():
                self._s[name].resize(n + b, axis=0)
                self._s[name][n:n + b] = a
        except (OSError, RuntimeError) as e:
            self._broken = True
            self.abort()
            raise write_error(e, self.path, f"after {n} frames; nothing was written") from None
        self._n = n + b

    def commit(self) -> Path:
        """Close the temporary file and move it into place (atomically). Returns the final path."""
        if self._f is None:
            raise LapLogError("commit() after commit() or abort()", self.path)
        try:
            try:
                try:
                    flush_and_close(self._f)
                except BaseException:
                    self._broken = True
                    raise
                self._f = None
                os_fsync(self.tmp)
            except (OSError, RuntimeError) as e:
                raise write_error(e, self.path, f"after {self._n} frames; nothing was written") from None
            FramesFile(self.tmp).close()  # what we publish must pass our own validation
            if self.overwrite:
                self._publish(os.replace)
            else:
                try:
                    os.link(self.tmp, self.path)  # fails if the path exists: no check-then-write race
                except FileExistsError:
                    raise LapLogError("appeared while writing; refusing to overwrite it", self.path) from None
                except OSError as e:
                    if e.errno not in (errno.EPERM, errno.EXDEV, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK):
                        raise write_error(e, self.path, "while publishing it; nothing was written") from None
                    if self.path.exists():  # no hard links here
                        raise LapLogError("appeared while writing; refusing to overwrite it", self.path) from None
                    self._publish(os.replace)
        finally:
            self.abort()
        return self.path

    def _publish(self, move) -> None:
        try:
            move(self.tmp, self.path)
        except OSError as e:
            raise write_error(e, self.path, "while publishing it; nothing was written") from None

    def abort(self) -> None:
        """Discard the temporary file (nothing is published). Never raises for a failed write."""
        f, self._f = self._f, None
        if f is not None:
            if self._broken:
                abandon(f)  # a write failed: never a plain close (see hmt_core.data.laplog.abandon)
            else:
                _close_healthy(f)  # (the space guard kept headroom for it)
        if self._guard is not None:
            self._guard.release()
            self._guard = None
        with contextlib.suppress(OSError):
            self.tmp.unlink()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def write_frames(path, *, x, steering, zone, throttle_pwm=None, frame_rate=None, timestamp=None,
                 attrs: Mapping, overwrite: bool = False, compression: str | None = COMPRESSION, options=None,
                 expert_steering=None) -> Path:
    """Write a whole hmt-frames file from arrays (x (N, 6, h, w) uint8); missing scalars default to
    throttle 1500 us, 30 fps, timestamps i / 30 and no expert steering (NaN)."""
    x = np.asarray(x)
    n = x.shape[0]
    throttle_pwm = np.full(n, 1500) if throttle_pwm is None else throttle_pwm
    frame_rate = np.full(n, 30.0) if frame_rate is None else frame_rate
    timestamp = np.arange(n) / 30.0 if timestamp is None else timestamp
    with FramesWriter(path, attrs=attrs, frame_hw=x.shape[2:], overwrite=overwrite, compression=compression) as w:
        if n:
            w.append(x, steering, zone, throttle_pwm, frame_rate, timestamp, options, expert_steering)
    return Path(path)


class FramesFile(_H5Reader):
    """A validated hmt-frames file. ``x`` is the lazy h5py dataset (N, 6, h, w) uint8; ``steering``,
    ``zone``, ``throttle_pwm``, ``frame_rate``, ``timestamp`` are numpy arrays (small, read once);
    ``attrs`` the root attributes as plain values (``direction``, the source lap's, the editor's)."""

    def __init__(self, path):
        self.path = Path(path)
        self._f, state = open_hdf5(self.path)
        try:
            if state != CLEAN:
                raise LapLogBusy("marked open for writing (an hmt-frames file is only ever published "
                                 "complete; this one is not)", self.path)
            self._validate()
        except BaseException:
            self._f.close()
            raise

    def _validate(self) -> None:
        f, path = self._f, self.path
        self.attrs = _check_attrs(f, path, FORMAT, READS,
                                  {"hmt-lap": " (this is a raw lap log; run python -m hmt_core.edit on it)"})
        self.version = int(self.attrs["version"])
        if self.attrs.get("direction") not in DIRECTIONS:
            raise LapLogError(f"direction must be 'cw' or 'ccw', got {self.attrs.get('direction')!r}", path)
        self.x = check_dataset(f, path, "x", np.dtype(np.uint8), 4, tail_text=f"(N, {CHANNELS}, H, W)")
        if self.x.shape[1] != CHANNELS:
            raise LapLogError(f"dataset 'x' has shape {self.x.shape}, expected (N, {CHANNELS}, H, W)", path)
        arrays = {name: check_dataset(f, path, name, dt, 1, tail_text="(N,)") for name, dt in SCALARS.items()
                  if self.version >= ADDED_IN.get(name, 1)}
        lengths = {"x": self.x.shape[0], **{k: v.shape[0] for k, v in arrays.items()}}
        if len(set(lengths.values())) != 1:
            raise LapLogError("dataset lengths disagree: " + ", ".join(f"{k}={v}" for k, v in lengths.items()), path)
        values = derive_missing({name: ds[:] for name, ds in arrays.items()}, self.x.shape[0])
        for name, v in values.items():
            setattr(self, name, v)
        if not np.all(np.isfinite(self.steering)) or np.any(np.abs(self.steering) > 100):
            raise LapLogError("dataset 'steering' has values outside [-100, 100]", path)

    @property
    def frame_hw(self) -> tuple[int, int]:
        return tuple(self.x.shape[2:])

    def __len__(self) -> int:
        return int(self.x.shape[0])


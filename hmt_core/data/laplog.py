"""Lap logs (format ``hmt-lap``, version 3): the crash-safe recorder, the validating reader, and repair.

One HDF5 file per lap (spec: ``docs/lap-log.md``). The recorder appends one stereo frame at a time at
camera rate; the reader gives random access and streaming iteration without loading the lap.

Crash safety
------------
The recorder writes in HDF5 SWMR mode (single writer / multiple readers, ``libver='latest'``): the
library orders its metadata writes so that the file on disk is a consistent HDF5 file at every moment,
which is what makes a writer killed with SIGKILL survivable. SWMR alone does *not* promise that the
datasets agree with each other: every dataset grows on its own, a chunk can be flushed before or after
the extent that covers it, and raw data not yet flushed reads back as fill values. So the recorder
keeps a commit count, the scalar dataset ``committed``: after every flush (at least every
``flush_seconds`` of frame timestamps, and of wall-clock time) it writes all data, flushes, and only
then stores the new count and flushes again. A reader trusts ``committed`` frames, never the dataset
extents; the extents only have to reach it. Guarantee: after SIGKILL (or any crash of the writing
process; the operating system still holds what was written) the file opens with `LapReader` and holds
every frame appended before the last completed flush, intact. Frames after it are not guaranteed and
are not shown. Power loss is different: only `close()` fsyncs.

Further details that make "at any moment" true:
- the file is created and laid out (attributes, empty datasets) under a hidden temporary name, closed,
  then hard-linked into place (never over an existing file), and only then reopened in SWMR-write mode
  in one open call, so no moment exists where the file is marked "open for writing" without SWMR;
- a crashed SWMR file is still marked "open for writing"; plain HDF5 readers refuse it, so `LapReader`
  opens it in SWMR-read mode with a single metadata read attempt (HDF5's default is 100 attempts with
  back-off, minutes on a damaged file; the writer is known to be dead, so retrying cannot help);
- the recorder holds a write lock on the file's first byte while it lives (a Linux open-file-description
  lock, ``F_OFD_SETLK``: independent of the ``flock`` HDF5 uses for its own file locking, released by
  the kernel when the process dies), so a reader can tell a live recording ("live") from a dead writer
  ("crashed"), and repair refuses to touch a file that is still being written. Where OFD locks do not
  exist (macOS, Windows) a file marked open for writing is taken to be a crashed one.

`check_and_repair` turns a crashed file into a clean one (committed frames only, chunks copied
byte-for-byte) that any HDF5 tool reads; it writes the copy beside the file and renames it over it.
Command line: ``python -m hmt_core.laplog check PATH...``.

A full disk or a file-size limit (``ENOSPC``, ``EFBIG``, ``EDQUOT``)
-------------------------------------------------------------------
Writers keep clear of it first: a `SpaceGuard` checks the file-size limit and reserves disk space
ahead of the file before every write, so the recorder can stop in time and close cleanly (every
frame kept), and the frames writer and repair can give up before HDF5 sees a failure. The rest is
the fallback. HDF5 cannot survive a failed write: once a flush failed, closing the file fails too, and the failed
close leaves the file's id registered over freed memory, so the next close (a retry, h5py's cleanup,
the library's own at exit) crashes the process with SIGSEGV. So a write that fails is never followed
by a plain close: `abandon` points HDF5's file descriptor at ``/dev/null`` (``dup2``) and then closes,
so HDF5's last writes succeed into nothing and the file on disk stays exactly as it was when the write
failed, the state a SIGKILL at that moment leaves (the SIGKILL guarantee applies). The recorder then
raises `LapLogFull` (the committed frames are kept; the file reads as "crashed"), the frames writer and
repair remove their temporary file and raise it. Every close of a written file is preceded by an
explicit flush, so the close itself only rewrites the superblock in place.
The recorder also refuses to start with less than `min_free_bytes` free (see `LapRecorder`), and
removes orphan hidden ``.init`` files of recorders killed while creating a file (`remove_orphans`).
"""
from __future__ import annotations

import contextlib
import ctypes
import errno
import functools
import os
import re
import secrets
import struct
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import h5py
import numpy as np

from .calibration import PwmCalibration
from hmt_core.errors import HmtError, LapLogBusy, LapLogError, LapLogFull
from hmt_core.tasks import DIRECTIONS

try:
    import resource
except ImportError:  # pragma: no cover - not Unix
    resource = None

try:  # Linux open-file-description locks; without them live and crashed files cannot be told apart
    import fcntl

    _OFD_SETLK, _OFD_GETLK = fcntl.F_OFD_SETLK, fcntl.F_OFD_GETLK
except (ImportError, AttributeError):  # pragma: no cover - not Linux
    fcntl = _OFD_SETLK = _OFD_GETLK = None

FORMAT = "hmt-lap"
VERSION = 3  # 2 added `options` (version 1 files read as single-option frames); 3 added `expert_steering`
READS = (1, 2, 3)
FRAME_DATASETS = ("left", "right")
SCALAR_DATASETS: dict[str, np.dtype] = {
    "steering_pwm": np.dtype(np.uint16),
    "throttle_pwm": np.dtype(np.uint16),
    "frame_rate": np.dtype(np.float32),
    "timestamp": np.dtype(np.float64),
    "zone": np.dtype(np.int8),
    "options": np.dtype(np.uint32),  # bit t set: task id t is an option (a route the car can take): `option_mask`
    # the simulator's noise-free expert at the frame's pose, steering [-100, 100]; NaN where no such expert
    # exists (a car's recording): what the recorded steering would have been without the driver's noise,
    # drift and lag (`hmt_core.sim.expert`), the closed loop's reference
    "expert_steering": np.dtype(np.float32),
}
# scalar datasets newer than version 1, derived when a file lacks them (`derive_missing`): options from
# `zone`, expert_steering NaN (not known)
ADDED_IN = {"options": 2, "expert_steering": 3}


def derive_missing(scalars: dict, n: int | None = None) -> dict:
    """Fill in the scalar datasets an older file lacks (in place; returns `scalars`): ``options`` from
    ``zone`` (one option per frame), ``expert_steering`` NaN (not known)."""
    if n is None:
        n = len(scalars["zone"])
    if "options" not in scalars:
        scalars["options"] = single_options(scalars["zone"])
    if "expert_steering" not in scalars:
        scalars["expert_steering"] = np.full(n, np.nan, dtype=np.float32)
    return scalars


def option_mask(tasks) -> int:
    """Task ids (each in 0..31) -> the `options` bitmask."""
    m = 0
    for t in tasks:
        t = int(t)
        if not 0 <= t <= 31:
            raise ValueError(f"an option's task id must be in 0..31, got {t}")
        m |= 1 << t
    return m


def mask_tasks(mask: int) -> list[int]:
    """The `options` bitmask -> sorted task ids."""
    return [t for t in range(32) if int(mask) >> t & 1]


def single_options(zone: np.ndarray) -> np.ndarray:
    """The option set of frames labelled with one task and no alternative (a version 1 file): 1 << zone,
    0 for unlabelled (-1) frames."""
    z = np.asarray(zone, dtype=np.int64)
    return np.where((z >= 0) & (z <= 31), np.left_shift(1, np.clip(z, 0, 31)), 0).astype(np.uint32)
COMMITTED = "committed"
REQUIRED_ATTRS = ("format", "version", "direction", "track", "vehicle", "camera", "created_utc", "pwm_calibration")
TEXT_ATTRS = ("direction", "track", "vehicle", "camera", "created_utc", "pwm_calibration")
COMPRESSION = "lzf"  # measured in docs/lap-log.md: gzip-1 is ~1.7x slower to write camera frames
SCALAR_CHUNK = 1024

# writer states, as LapReader.writer_state
CLEAN, LIVE, CRASHED = "clean", "live", "crashed"

# The recorder refuses to start with less free space than this many uncompressed stereo frames
# (2 x H x W x 3 bytes each: 303 MB at 672x376, about 13 s of the ZED at 15 fps uncompressed, a lap of
# the car with lzf; several laps of the simulator, whose frames compress ~25x).
MIN_FREE_FRAMES = 200
FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT})
ORPHAN_AGE_S = 30.0  # a hidden temporary file of a dead process older than this is an orphan
_TEMP_NAME = re.compile(r"^\..+\.(\d+)-[0-9a-f]{8}\.(init|repair|tmp)$")


# --- low-level HDF5 helpers (shared with hmt_core.data.frames) ------------------------------------------
def text(value) -> str:
    """An HDF5 string attribute as str (h5py gives str or bytes depending on how it was written)."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray) and value.shape == ():
        return text(value[()])
    return str(value)


def plain_attrs(attrs) -> dict:
    """Root attributes as plain Python values (str, int, float, lists)."""
    out = {}
    for k, v in attrs.items():
        if isinstance(v, (bytes, str)):
            out[k] = text(v)
        elif isinstance(v, np.generic):
            out[k] = v.item()
        elif isinstance(v, np.ndarray):
            out[k] = v.tolist()
        else:
            out[k] = v
    return out


@functools.lru_cache(maxsize=1)
def _metadata_read_attempts_fn():
    """``H5Pset_metadata_read_attempts`` from the libhdf5 h5py uses (h5py does not wrap it), or None."""
    candidates = []
    try:
        with open("/proc/self/maps") as fh:
            candidates = [ln.split()[-1] for ln in fh if "libhdf5" in ln and "hdf5_hl" not in ln]
    except OSError:
        pass
    libs_dir = Path(h5py.__file__).resolve().parent.parent / "h5py.libs"
    if libs_dir.is_dir():
        candidates += [str(p) for p in libs_dir.glob("libhdf5*") if "hl" not in p.name]
    for cand in dict.fromkeys(candidates):
        try:
            fn = ctypes.CDLL(cand).H5Pset_metadata_read_attempts
        except (OSError, AttributeError):
            continue
        fn.argtypes, fn.restype = [ctypes.c_int64, ctypes.c_uint], ctypes.c_int
        return fn
    return None


def _fapl(read_attempts: int | None = None, latest: bool = False):
    fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    if latest:
        fapl.set_libver_bounds(h5py.h5f.LIBVER_LATEST, h5py.h5f.LIBVER_LATEST)
    if read_attempts is not None:
        fn = _metadata_read_attempts_fn()
        if fn is not None:
            fn(fapl.id, read_attempts)
    return fapl


def _ofd_lock(fd: int, cmd: int, ltype: int) -> int:
    """An OFD lock request on byte 0; returns the l_type the kernel reports (for F_OFD_GETLK)."""
    arg = struct.pack("hhqqi4x", ltype, os.SEEK_SET, 0, 1, 0)  # struct flock; l_pid must be 0
    return struct.unpack("hhqqi4x", fcntl.fcntl(fd, cmd, arg))[0]


def hold_writer_lock(path: Path) -> int | None:
    """Take the "a recorder is writing this file" lock; returns the fd that holds it (None: no locks)."""
    if _OFD_SETLK is None:
        return None
    fd = os.open(path, os.O_RDWR)
    try:
        _ofd_lock(fd, _OFD_SETLK, fcntl.F_WRLCK)
    except OSError:  # another recorder holds it (cannot happen: paths are never reused) or no lock support
        os.close(fd)
        raise LapLogError("cannot lock the new lap log (is another recorder writing it?)", path) from None
    return fd


def writer_alive(path: str | Path) -> bool:
    """True while a `LapRecorder` (in any process, this one included) has this file open."""
    if _OFD_GETLK is None:
        return False
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        return _ofd_lock(fd, _OFD_GETLK, fcntl.F_RDLCK) != fcntl.F_UNLCK
    except OSError:  # locks unsupported on this filesystem
        return False
    finally:
        os.close(fd)


def _short(err: BaseException) -> str:
    """HDF5's message without h5py's 'Unable to synchronously ...' wrapper."""
    msg = str(err)
    m = re.search(r"\((.*)\)\s*$", msg)
    return m.group(1) if m else msg


def _swmr_writing(path: Path) -> bool:
    """True if the superblock (v2/v3, at offset 0) says a SWMR writer has the file open (or died)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(12)
    except OSError:
        return False
    return len(head) == 12 and head[:8] == b"\x89HDF\r\n\x1a\n" and head[8] >= 3 and (head[11] & 0x05) == 0x05


# --- failed writes ------------------------------------------------------------------------------------
def error_errno(e: BaseException) -> int | None:
    """The errno of an OSError from h5py (an attribute, or only inside HDF5's message), else None."""
    n = getattr(e, "errno", None)
    if isinstance(n, int) and n > 0:
        return n
    m = re.search(r"errno = (\d+)", str(e))
    return int(m.group(1)) if m and int(m.group(1)) > 0 else None


def write_error(e: BaseException, path, what: str) -> LapLogError:
    """A failed write as one error: `LapLogFull` for a full disk or a file-size limit, else a
    `LapLogError` with the system's reason. `what` completes the sentence (what happened to the data)."""
    n = error_errno(e)
    if n in FULL_ERRNOS:
        return LapLogFull(f"disk full or file-size limit reached ({os.strerror(n).lower()}) {what}", path)
    reason = os.strerror(n).lower() if n else _short(e)
    return LapLogError(f"write failed ({reason}) {what}", path)


_ABANDONED: list = []  # files whose close failed: kept referenced (a second close would crash)


def _quiet_h5_dealloc(unraisable, _previous=sys.unraisablehook) -> None:
    """After an abandoned file, h5py's object deallocation at exit reports HDF5's errors as "Exception
    ignored" tracebacks; they say nothing the one error line has not said."""
    if "h5py" in repr(getattr(unraisable, "object", "")) or "ref count" in str(unraisable.exc_value):
        return
    _previous(unraisable)


def abandon(f: h5py.File | None) -> None:
    """Close an HDF5 file after a failed write without crashing (see the module docstring): HDF5's file
    descriptor is pointed at /dev/null first, so nothing more reaches the file, then the file is
    closed once. If even that close fails (HDF5 cannot always recover from a failed flush), the file
    is never closed again (that is what crashes) but kept referenced until the process exits. The file
    on disk stays as the failed write left it. Never raises; calling it twice is harmless.

    Writers keep a reference to every dataset they create until the file is flushed: closing a dataset
    writes its cached chunks, and a dataset closed by garbage collection reports a failed write only
    as an ignored exception, after which the file can no longer be closed safely."""
    if f is None or any(f is g for g in _ABANDONED):
        return
    try:
        valid = bool(f.id.valid)
        fd = f.id.get_vfd_handle() if valid else None
    except Exception:
        valid, fd = False, None
    if not valid:
        return
    if isinstance(fd, int) and fd >= 0:
        nul = os.open(os.devnull, os.O_RDWR)
        try:
            os.dup2(nul, fd)
        except OSError:
            pass
        finally:
            os.close(nul)
    try:
        f.close()
    except Exception:
        _ABANDONED.append(f)
        sys.unraisablehook = _quiet_h5_dealloc


def flush_and_close(f: h5py.File) -> None:
    """Flush, then close (everything is on disk: the close only rewrites the superblock in place). A
    failed flush raises; the caller abandons the file."""
    f.flush()
    f.close()


# --- keeping clear of a full disk --------------------------------------------------------------------
RESERVE_BYTES = 2 << 20  # headroom a writer keeps for its final flush and close


def check_size_limit(path: Path, needed: int, what: str) -> None:
    """`LapLogFull` if the process's file-size limit (``ulimit -f``) is below `needed` bytes."""
    if resource is None:  # pragma: no cover
        return
    soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if soft != resource.RLIM_INFINITY and soft < needed:
        raise LapLogFull(f"the file-size limit (ulimit -f) is {soft / 1e6:.1f} MB, {what} needs at least "
                         f"{needed / 1e6:.1f} MB", path)


_FALLOC_FL_KEEP_SIZE, _FALLOC_FL_PUNCH_HOLE = 1, 2


@functools.lru_cache(maxsize=1)
def _fallocate_fn():
    try:
        fn = ctypes.CDLL(None, use_errno=True).fallocate
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        return None
    fn.argtypes, fn.restype = [ctypes.c_int, ctypes.c_int, ctypes.c_int64, ctypes.c_int64], ctypes.c_int
    return fn


class NoSpace(Exception):
    """The space a writer needs next is not there (raised before HDF5 writes anything)."""

    def __init__(self, errno_: int):
        self.errno = errno_
        super().__init__(os.strerror(errno_))


class SpaceGuard:
    """Keeps a writer from ever reaching a full disk or a file-size limit inside HDF5 (whose failed
    writes cannot be undone). Before each write the writer calls ``ensure(bytes_next)``: the file's size
    plus that headroom must stay under the file-size limit (RLIMIT_FSIZE), and the space is reserved
    on disk beyond the end of the file (``fallocate(FALLOC_FL_KEEP_SIZE)``; where that is unsupported,
    the free space is checked). If not, `NoSpace` is raised and the writer can still flush and close
    cleanly into the reserved headroom. ``release()`` returns the unused reservation."""

    STEP = 8 << 20  # reserve in steps of 8 MiB beyond what is needed now

    def __init__(self, path: Path, reserve: int):
        self.path = Path(path)
        self.fd = os.open(self.path, os.O_RDWR)
        self.reserve = int(reserve)  # headroom kept for the final flush and close
        self.reserved_to = 0
        self.fallocate = _fallocate_fn()

    def ensure(self, nbytes: int) -> None:
        size = os.fstat(self.fd).st_size
        need = size + int(nbytes) + self.reserve
        soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0] if resource else -1
        if soft not in (-1, getattr(resource, "RLIM_INFINITY", -1)) and need > soft:
            raise NoSpace(errno.EFBIG)
        if need <= self.reserved_to:
            return
        want = need + self.STEP
        if soft not in (-1, getattr(resource, "RLIM_INFINITY", -1)):
            want = min(want, soft)
        if self.fallocate is not None:
            if self.fallocate(self.fd, _FALLOC_FL_KEEP_SIZE, size, want - size) == 0:
                self.reserved_to = want
                return
            err = ctypes.get_errno()
            if err in FULL_ERRNOS:
                if self.fallocate(self.fd, _FALLOC_FL_KEEP_SIZE, size, need - size) == 0:
                    self.reserved_to = need
                    return
                raise NoSpace(ctypes.get_errno() if ctypes.get_errno() in FULL_ERRNOS else errno.ENOSPC)
        st = os.fstatvfs(self.fd)  # no fallocate here (FAT, some network mounts): check the free space
        if st.f_bavail * st.f_frsize < need - size:
            raise NoSpace(errno.ENOSPC)

    def release(self) -> None:
        """Give back the reservation beyond the end of the file and close the descriptor."""
        if self.fd is None:
            return
        try:
            if self.fallocate is not None and self.reserved_to:
                size = os.fstat(self.fd).st_size
                if self.reserved_to > size:
                    self.fallocate(self.fd, _FALLOC_FL_KEEP_SIZE | _FALLOC_FL_PUNCH_HOLE, size,
                                   self.reserved_to - size)
        except OSError:
            pass
        finally:
            os.close(self.fd)
            self.fd = None


def check_free_space(folder: Path, needed: int, what: str, name=None) -> None:
    """`LapLogFull` naming `name` (default: `folder`) if `folder` has fewer than `needed` bytes free
    (for unprivileged users)."""
    try:
        st = os.statvfs(folder)
    except (OSError, AttributeError):  # pragma: no cover - no statvfs
        return
    free = st.f_bavail * st.f_frsize
    if free < needed:
        raise LapLogFull(f"only {free / 1e6:.1f} MB free, {what} needs at least {needed / 1e6:.1f} MB; "
                         "free some space", folder if name is None else name)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: it exists
        return True
    return True


def remove_orphans(folder, kinds=("init", "repair", "tmp"), min_age_s: float = ORPHAN_AGE_S) -> list[Path]:
    """Remove hidden temporary files (``.NAME.PID-RANDOM.init|repair|tmp``) that their process left
    when it was killed: the process is gone and the file is older than `min_age_s`. Returns the removed
    files; a file that cannot be removed (read-only disk) is left alone."""
    removed = []
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return removed
    now = time.time()
    for q in entries:
        m = _TEMP_NAME.match(q.name)
        if not m or m.group(2) not in kinds or int(m.group(1)) == os.getpid() or _pid_alive(int(m.group(1))):
            continue
        try:
            if now - q.lstat().st_mtime < min_age_s:
                continue
            q.unlink()
        except OSError:
            continue
        removed.append(q)
    return removed


def _marked_open(path: Path) -> bool:
    """Whether the file's superblock (version 2 or 3, at the start of the file, as h5py writes it) is
    marked open for writing (its file consistency flags: write access or SWMR write)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(12)
    except OSError:
        return False
    return len(head) == 12 and head[:8] == b"\x89HDF\r\n\x1a\n" and head[8] in (2, 3) and bool(head[11] & 0x05)


def open_hdf5(path: Path, writer_check: bool = True) -> tuple[h5py.File, str]:
    """Open an HDF5 file read-only -> (file, writer state). Every way it can fail is a one-line
    `LapLogError` naming the file: missing, a folder, empty, not HDF5, truncated, unreadable."""
    if not path.exists():
        raise LapLogError("no such file", path)
    if path.is_dir():
        raise LapLogError("is a folder, not a file", path)
    try:
        size = path.stat().st_size
        is_h5 = size > 0 and h5py.is_hdf5(str(path))
    except OSError as e:
        raise LapLogError(f"cannot read ({e.strerror or e})", path) from None
    if size == 0:
        raise LapLogError("empty file (0 bytes), not an HDF5 file", path)
    if not is_h5:
        raise LapLogError("not an HDF5 file (no HDF5 signature)", path)
    try:
        f = h5py.File(h5py.h5f.open(str(path).encode(), h5py.h5f.ACC_RDONLY, fapl=_fapl()))
        # In a process that has the file open already (the recorder's own, or a reader's of a crashed lap)
        # HDF5 shares that open file instead of refusing it: the superblock's flags still tell.
        if writer_check and writer_alive(path):
            return f, LIVE
        return f, CRASHED if _marked_open(path) else CLEAN
    except OSError as e:
        msg = str(e)
        m = re.search(r"truncated file: eof = (\d+).*stored_eof = (\d+)", msg)
        if m and not _swmr_writing(path):  # (a dead SWMR writer's file may end before its stored EOF)
            raise LapLogError(
                f"truncated: {m.group(1)} bytes on disk, but HDF5 expects {m.group(2)} (an incomplete copy?)", path
            ) from None
        if "unable to lock file" in msg:
            raise LapLogError("locked by another process (a writer opening it?); try again", path) from None
        if not m and "already open for write" not in msg and "consistency flags" not in msg:
            raise LapLogError(f"unreadable HDF5 file ({_short(e)})", path) from None
    # The file is marked "open for writing": a recorder writing it now, or one that died.
    live = writer_alive(path) if writer_check else False
    try:
        fid = h5py.h5f.open(str(path).encode(), h5py.h5f.ACC_RDONLY | h5py.h5f.ACC_SWMR_READ,
                            fapl=_fapl(read_attempts=None if live else 1))
        return h5py.File(fid), LIVE if live else CRASHED
    except OSError as e:
        if "already open for write" in str(e):
            raise LapLogBusy("marked open for writing by a non-SWMR writer (not written by LapRecorder; "
                             "clear it with h5clear -s)", path) from None
        raise LapLogError(f"writer died and the file is damaged ({_short(e)})", path) from None


def _frame_ds(f: h5py.File, name: str, shape: tuple[int, ...], compression: str | None):
    return f.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape), dtype=np.uint8,
                            chunks=(1, *shape), compression=compression)


# --- recorder --------------------------------------------------------------------------------------
class LapRecorder:
    """Appends frames of one lap to a new hmt-lap file, crash-safely (see the module docstring).

    ``with LapRecorder(path, direction="cw", track=..., vehicle=..., camera=..., calibration=...) as rec:
    rec.append(left, right, steering_pwm, throttle_pwm, frame_rate, timestamp, zone)``.
    Refuses (`LapLogError`) if `path` exists: nothing recorded is ever overwritten. Data is flushed
    and committed whenever ``flush_seconds`` of frame timestamps (or of wall-clock time) have passed
    since the oldest unflushed frame, and at `close()`.

    Refuses to start (`LapLogFull`) with less than `min_free_bytes` free in the folder (default:
    `MIN_FREE_FRAMES` uncompressed stereo frames of `frame_shape`). When a write fails because the disk
    is full or a file-size limit is reached, the recorder stops: the file is abandoned as a crashed lap
    log holding every committed frame (`LapReader` reads it, `check_and_repair` cleans it), the recorder
    is closed, and `LapLogFull` is raised (another write error: `LapLogError`); ``failed`` is then True.
    Creating the recorder also removes orphan ``.init`` files of recorders killed in that folder."""

    def __init__(self, path, *, direction: str, track: str, vehicle: str, camera: str,
                 calibration: PwmCalibration, frame_shape=(376, 672, 3), flush_seconds: float = 0.5,
                 min_free_bytes: int | None = None):
        self.path = Path(path)
        if direction not in DIRECTIONS:
            raise LapLogError(f"direction must be one of {DIRECTIONS}, got {direction!r}", self.path)
        frame_shape = tuple(int(s) for s in frame_shape)
        if len(frame_shape) != 3 or frame_shape[2] != 3 or min(frame_shape) < 1:
            raise LapLogError(f"frame_shape must be (H, W, 3), got {frame_shape}", self.path)
        if not flush_seconds > 0:
            raise LapLogError(f"flush_seconds must be > 0, got {flush_seconds}", self.path)
        if not isinstance(calibration, PwmCalibration):
            raise LapLogError(f"calibration must be a PwmCalibration, got {type(calibration).__name__}", self.path)
        if self.path.exists() or self.path.is_symlink():
            raise LapLogError("exists already; refusing to overwrite a recorded file", self.path)
        if not self.path.parent.is_dir():
            raise LapLogError("the folder does not exist", self.path.parent)
        remove_orphans(self.path.parent, kinds=("init",))
        if min_free_bytes is None:
            min_free_bytes = MIN_FREE_FRAMES * 2 * int(np.prod(frame_shape))
        check_free_space(self.path.parent, int(min_free_bytes), "recording")
        self._pair_bytes = 2 * int(np.prod(frame_shape))
        self._headroom = RESERVE_BYTES + 2 * self._pair_bytes  # for the final flush and close
        check_size_limit(self.path, self._headroom + 4 * self._pair_bytes, "a lap log")
        self.failed = False
        self.frame_shape = frame_shape
        self.flush_seconds = float(flush_seconds)
        self.calibration = calibration
        self._n = 0  # frames appended
        self._committed = 0  # frames flushed and committed
        self._buf: dict[str, list] = {k: [] for k in SCALAR_DATASETS}
        self._oldest_ts: float | None = None  # timestamp of the oldest unflushed frame
        self._last_flush_wall = time.monotonic()
        self._f = None
        self._lock_fd = None
        self._guard: SpaceGuard | None = None
        attrs = {"format": FORMAT, "version": np.int64(VERSION), "direction": direction, "track": str(track),
                 "vehicle": str(vehicle), "camera": str(camera),
                 "created_utc": datetime.now(timezone.utc).isoformat(timespec="microseconds"),
                 "pwm_calibration": calibration.to_json()}
        self._create(attrs)
        try:
            self._start()
        except BaseException:
            self._release()
            raise

    # --- setup ---------------------------------------------------------------------------------
    def _create(self, attrs: dict) -> None:
        """Lay the file out under a temporary name, close it, then link it into place (no overwrite)."""
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}-{secrets.token_hex(4)}.init")
        try:
            try:
                f = h5py.File(tmp, "w", libver="latest")
            except OSError as e:
                raise write_error(e, self.path.parent, "creating a lap log; nothing was recorded") from None
            keep = []  # no dataset is closed before the flush: a close that writes and fails is not reported
            try:
                f.attrs.update(attrs)
                for name in FRAME_DATASETS:
                    keep.append(_frame_ds(f, name, self.frame_shape, COMPRESSION))
                for name, dt in SCALAR_DATASETS.items():
                    keep.append(f.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dt,
                                                 chunks=(SCALAR_CHUNK,)))
                keep.append(f.create_dataset(COMMITTED, data=np.int64(0)))
                flush_and_close(f)
            except (OSError, RuntimeError) as e:
                abandon(f)
                raise write_error(e, self.path, "while creating it; nothing was recorded") from None
            try:
                os.link(tmp, self.path)
            except FileExistsError:
                raise LapLogError("exists already; refusing to overwrite a recorded file", self.path) from None
            except OSError:  # no hard links on this filesystem (FAT, some network mounts)
                if self.path.exists():
                    raise LapLogError("exists already; refusing to overwrite a recorded file", self.path) from None
                try:
                    os.rename(tmp, self.path)
                except OSError as e:
                    raise write_error(e, self.path, "while creating it; nothing was recorded") from None
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

    def _start(self) -> None:
        self._lock_fd = hold_writer_lock(self.path)  # taken before SWMR writing begins
        self._guard = SpaceGuard(self.path, self._headroom)
        fid = h5py.h5f.open(str(self.path).encode(), h5py.h5f.ACC_RDWR | h5py.h5f.ACC_SWMR_WRITE,
                            fapl=_fapl(latest=True))
        self._f = h5py.File(fid)
        self._ds = {name: self._f[name] for name in (*FRAME_DATASETS, *SCALAR_DATASETS)}
        self._commit_ds = self._f[COMMITTED]

    def _release(self) -> None:
        if self._guard is not None:
            self._guard.release()
            self._guard = None
        if self._lock_fd is not None:
            with contextlib.suppress(OSError):
                os.fsync(self._lock_fd)
            os.close(self._lock_fd)
            self._lock_fd = None

    # --- writing -------------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        """Frames appended so far (committed or not)."""
        return self._n

    @property
    def n_committed(self) -> int:
        """Frames guaranteed to survive a crash of this process (flushed and committed)."""
        return self._committed

    def _check_frame(self, name: str, a) -> np.ndarray:
        a = np.asarray(a)
        if a.shape != self.frame_shape or a.dtype != np.uint8:
            raise LapLogError(f"frame {self._n}: {name} is {a.dtype}{list(a.shape)}, expected "
                              f"uint8{list(self.frame_shape)} (H x W x 3 RGB)", self.path)
        return a

    def append(self, left, right, steering_pwm: int, throttle_pwm: int, frame_rate: float,
               timestamp: float, zone: int = -1, options: int | None = None,
               expert_steering: float | None = None) -> None:
        """Append one frame: left/right H x W x 3 uint8 RGB, pulse widths in microseconds, the
        recording frame rate, the capture time in seconds, the zone label (-1: not labelled), the option
        set (`option_mask` of the tasks of every route the car could take; None: the zone alone), the
        simulator's noise-free expert steering at this pose (None: not known, as on a car)."""
        if self._f is None:
            raise LapLogError("append() after close()", self.path)
        left, right = self._check_frame("left", left), self._check_frame("right", right)
        if options is None:
            options = (1 << int(zone)) if 0 <= int(zone) <= 31 else 0
        if int(options) != options or not 0 <= int(options) < 1 << 32:
            raise LapLogError(f"frame {self._n}: options must be a task bitmask in [0, 2**32), got {options!r}", self.path)
        expert = np.nan if expert_steering is None else float(expert_steering)
        if not (np.isnan(expert) or -100.0 <= expert <= 100.0):
            raise LapLogError(f"frame {self._n}: expert_steering must be within [-100, 100] or None, "
                              f"got {expert_steering!r}", self.path)
        values = {"steering_pwm": steering_pwm, "throttle_pwm": throttle_pwm, "frame_rate": frame_rate,
                  "timestamp": timestamp, "zone": zone, "options": int(options), "expert_steering": expert}
        for name in ("steering_pwm", "throttle_pwm"):
            v = values[name]
            if int(v) != v or not 0 <= int(v) <= 65535:
                raise LapLogError(f"frame {self._n}: {name} must be an integer in [0, 65535] us, got {v!r}",
                                  self.path)
        if int(zone) != zone or not -1 <= int(zone) <= 127:
            raise LapLogError(f"frame {self._n}: zone must be an integer in [-1, 127], got {zone!r}", self.path)
        if not (np.isfinite(frame_rate) and np.isfinite(timestamp)):
            raise LapLogError(f"frame {self._n}: frame_rate and timestamp must be finite", self.path)
        n = self._n
        try:
            self._guard.ensure(self._pair_bytes + 65536)
        except NoSpace as e:
            self._stop_full(e)
        try:
            for name, frame in (("left", left), ("right", right)):
                ds = self._ds[name]
                ds.resize(n + 1, axis=0)
                ds[n] = frame
        except (OSError, RuntimeError) as e:
            self._fail(e)
        for name, v in values.items():
            self._buf[name].append(v)
        self._n = n + 1
        ts = float(timestamp)
        if self._oldest_ts is None:
            self._oldest_ts = ts
        if (abs(ts - self._oldest_ts) >= self.flush_seconds
                or time.monotonic() - self._last_flush_wall >= self.flush_seconds):
            self.flush()

    def flush(self) -> None:
        """Write everything appended, then commit it (called automatically; see the class doc)."""
        if self._f is None:
            return
        n0, n = self._committed, self._n
        if n > n0:
            try:
                for name, dt in SCALAR_DATASETS.items():
                    ds = self._ds[name]
                    ds.resize(n, axis=0)
                    ds[n0:n] = np.asarray(self._buf[name], dtype=dt)
                self._f.flush()  # 1. every frame's data and metadata reach the file ...
                self._commit_ds[()] = n
                self._f.flush()  # 2. ... and only then the count that makes them visible
            except (OSError, RuntimeError) as e:
                self._fail(e)
            for buf in self._buf.values():
                buf.clear()
            self._committed = n
        self._oldest_ts = None
        self._last_flush_wall = time.monotonic()

    def close(self) -> None:
        """Flush, commit, close and fsync. Safe to call twice."""
        if self._f is None:
            return
        try:
            try:
                self.flush()  # a failed write abandons the file (self._f is None then) and raises
            except BaseException:
                if self._f is not None:  # not a write error (the file is healthy): never leave it open
                    abandon(self._f)
                raise
            f, self._f = self._f, None
            f.close()  # flushed: the close only clears the superblock's "open" flags, in place
        finally:
            self._f = None
            self._release()

    def _stop_full(self, e: NoSpace):
        """The next frame would not fit: close cleanly (into the headroom kept for it), then raise."""
        self.close()
        self.failed = True
        raise write_error(e, self.path, f"before frame {self._n}: recording stopped, all {self._n} frames are "
                          "kept in this file (closed cleanly)") from None

    def _fail(self, e: BaseException):
        """A write failed: abandon the file as it is on disk (a crashed lap log holding the committed
        frames), release it, and raise one error naming it."""
        f, self._f = self._f, None
        self.failed = True
        abandon(f)
        self._release()
        raise write_error(e, self.path, f"after {self._n} frames; the {self._committed} committed frames are "
                          "kept in this file (a crashed lap log: it reads, and hmt laplog check repair=true "
                          "makes it clean)") from None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # a forgotten recorder still commits what it has
        with contextlib.suppress(Exception):
            self.close()


def unique_name(path) -> Path:
    """``car_20250101-120000.h5`` -> ``car_20250101-120000-3fa2c1.h5``: a random suffix, so that two
    sessions started within the same second (or on two cars sharing a card) never pick the same name."""
    path = Path(path)
    return path.with_name(f"{path.stem}-{secrets.token_hex(3)}{path.suffix}")


def publish(tmp, path) -> Path:
    """Move a finished recording `tmp` to its name `path`, never over an existing file (a hard link
    that fails if `path` exists, then the old name is removed; a plain rename where there are no hard
    links). Returns `path`."""
    tmp, path = Path(tmp), Path(path)
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise LapLogError(f"appeared while recording; refusing to overwrite it (the recording is kept as "
                          f"{tmp.name})", path) from None
    except OSError as e:
        if e.errno not in (errno.EPERM, errno.EXDEV, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK):
            raise write_error(e, path, f"while publishing it (the recording is kept as {tmp.name})") from None
        if path.exists():
            raise LapLogError(f"appeared while recording; refusing to overwrite it (the recording is kept as "
                              f"{tmp.name})", path) from None
        os.rename(tmp, path)
        return path
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    return path


# --- reader ----------------------------------------------------------------------------------------
def _check_attrs(f: h5py.File, path: Path, fmt: str, version, other_formats: dict[str, str]) -> dict:
    """The root attributes every hmt file needs; raises one LapLogError per problem found first."""
    attrs = plain_attrs(f.attrs)
    if "format" not in attrs:
        raise LapLogError(f"not an {fmt} file: missing root attribute 'format'", path)
    got = text(attrs["format"])
    if got != fmt:
        hint = other_formats.get(got, "")
        raise LapLogError(f"wrong format {got!r}, expected {fmt!r}{hint}", path)
    if "version" not in attrs:
        raise LapLogError("missing root attribute 'version'", path)
    try:
        v = int(attrs["version"])
    except (TypeError, ValueError):
        v = None
    known = tuple(version) if isinstance(version, (tuple, list)) else (version,)
    if v not in known:
        raise LapLogError(f"unsupported {fmt} version {attrs['version']!r} (this reader knows version "
                          f"{', '.join(str(k) for k in known)})", path)
    return attrs


def check_dataset(f: h5py.File, path: Path, name: str, dtype: np.dtype, ndim: int,
                  tail: tuple | None = None, tail_text: str = "") -> h5py.Dataset:
    """A dataset that must exist with this dtype, rank and trailing shape."""
    if name not in f:
        raise LapLogError(f"missing dataset '{name}'", path)
    ds = f[name]
    if not isinstance(ds, h5py.Dataset):
        raise LapLogError(f"'{name}' is a group, expected a dataset", path)
    if ds.dtype != dtype:
        raise LapLogError(f"dataset '{name}' has dtype {ds.dtype}, expected {dtype}", path)
    if ds.ndim != ndim or (tail is not None and tuple(ds.shape[1:]) != tuple(tail)):
        raise LapLogError(f"dataset '{name}' has shape {ds.shape}, expected {tail_text or f'{ndim}-D'}", path)
    return ds


class _H5Reader:
    """What both validated readers (`LapReader`, `hmt_core.data.frames.FramesFile`) share: the open file,
    its root attributes, the driving direction, closing, and use as a context manager."""

    path: Path
    attrs: dict
    _f: h5py.File | None

    @property
    def direction(self) -> str:
        return self.attrs["direction"]

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LapReader(_H5Reader):
    """A validated, read-only hmt-lap file. ``with LapReader(p) as lap: for frame in lap: ...``

    Validation happens on open; each problem is its own one-line `LapLogError` naming the file.
    `len(lap)` is the number of committed frames; frames are read one chunk at a time.
    ``writer_state`` is "clean" (closed normally), "live" (a recorder is writing it: the frames
    committed when it was opened are shown) or "crashed" (the writer died: the committed frames are
    intact; `check_and_repair` makes a clean file of them)."""

    def __init__(self, path, *, _writer_check: bool = True):
        self.path = Path(path)
        self._f, self.writer_state = open_hdf5(self.path, writer_check=_writer_check)
        try:
            self._validate()
        except BaseException:
            self._f.close()
            raise

    def _validate(self) -> None:
        f, path = self._f, self.path
        try:
            self.attrs = _check_attrs(f, path, FORMAT, READS,
                                      {"hmt-frames": " (this is an edited frames file, not a lap log)"})
            self.version = int(self.attrs["version"])
            for key in REQUIRED_ATTRS:
                if key not in self.attrs:
                    raise LapLogError(f"missing root attribute '{key}'", path)
            for key in TEXT_ATTRS:
                if not isinstance(self.attrs[key], str):
                    raise LapLogError(f"root attribute '{key}' must be a string, got {self.attrs[key]!r}", path)
            if self.attrs["direction"] not in DIRECTIONS:
                raise LapLogError(f"direction must be 'cw' or 'ccw', got {self.attrs['direction']!r}", path)
            try:
                self.calibration = PwmCalibration.from_json(self.attrs["pwm_calibration"])
            except HmtError as e:
                raise LapLogError(f"root attribute 'pwm_calibration': {e.message}", path) from None
            left = check_dataset(f, path, "left", np.dtype(np.uint8), 4, tail_text="(N, H, W, 3) RGB")
            if left.shape[3] != 3:
                raise LapLogError(f"dataset 'left' has shape {left.shape}, expected (N, H, W, 3) RGB", path)
            self.frame_shape = tuple(left.shape[1:])
            h, w, _ = self.frame_shape
            self._ds = {"left": left, "right": check_dataset(f, path, "right", np.dtype(np.uint8), 4,
                                                              self.frame_shape, f"(N, {h}, {w}, 3) like 'left'")}
            for name, dt in SCALAR_DATASETS.items():
                if self.version < ADDED_IN.get(name, 1):
                    continue  # derived below
                self._ds[name] = check_dataset(f, path, name, dt, 1, tail_text="(N,)")
            lengths = {name: ds.shape[0] for name, ds in self._ds.items()}
            committed = None
            if COMMITTED in f:
                c = f[COMMITTED]
                if not isinstance(c, h5py.Dataset) or c.shape != () or c.dtype.kind not in "iu":
                    raise LapLogError(f"dataset '{COMMITTED}' must be a scalar integer", path)
                committed = int(c[()])
            listing = ", ".join(f"{k}={v}" for k, v in lengths.items())
            if committed is None or self.writer_state == CLEAN:
                n = committed if committed is not None else lengths["left"]
                if any(v != n for v in lengths.values()):
                    extra = f" ({COMMITTED}={committed})" if committed is not None else ""
                    raise LapLogError(f"dataset lengths disagree: {listing}{extra}", path)
            else:  # a live or crashed recording: extents may run ahead of the commit, never behind it
                n = committed
                if any(v < n for v in lengths.values()):
                    raise LapLogError(f"dataset lengths disagree: {listing}, but {COMMITTED}={committed} "
                                      "(damaged: fewer frames than committed)", path)
            self._n = n
            self._scalars = derive_missing({name: ds[:n] for name, ds in self._ds.items()
                                            if name in SCALAR_DATASETS}, n)
        except LapLogError:
            raise
        except (OSError, RuntimeError, KeyError, ValueError) as e:
            raise LapLogError(f"damaged ({_short(e)})", path) from None

    # --- access --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> dict:
        i = int(i)
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(f"{self.path}: frame {i} out of range (lap has {self._n} frames)")
        try:
            left, right = self._ds["left"][i], self._ds["right"][i]
        except (OSError, RuntimeError) as e:
            raise LapLogError(f"frame {i}: cannot read ({_short(e)})", self.path) from None
        s = self._scalars
        return {"left": left, "right": right, "steering_pwm": int(s["steering_pwm"][i]),
                "throttle_pwm": int(s["throttle_pwm"][i]), "frame_rate": float(s["frame_rate"][i]),
                "timestamp": float(s["timestamp"][i]), "zone": int(s["zone"][i]),
                "options": int(s["options"][i]), "expert_steering": float(s["expert_steering"][i])}

    def __iter__(self):
        for i in range(self._n):
            yield self[i]

    def array(self, name: str) -> np.ndarray:
        """A whole scalar dataset (steering_pwm, throttle_pwm, frame_rate, timestamp, zone, options,
        expert_steering), committed frames (an older file's options: its zones, one option each; its
        expert_steering: NaN)."""
        if name not in self._scalars:
            raise KeyError(f"{name!r} is not a scalar dataset of a lap log (one of {list(SCALAR_DATASETS)})")
        return self._scalars[name].copy()



# --- repair ----------------------------------------------------------------------------------------
@contextlib.contextmanager
def _no_writer(path: Path):
    """Hold a read lock on `path` that no recorder can hold alongside (refuse if one is writing it)."""
    if _OFD_SETLK is None:  # pragma: no cover - not Linux
        yield
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        try:
            _ofd_lock(fd, _OFD_SETLK, fcntl.F_RDLCK)
        except (BlockingIOError, PermissionError):
            raise LapLogError("a recorder is still writing this file; stop it first", path) from None
        except OSError:  # no lock support on this filesystem
            pass
        yield
    finally:
        os.close(fd)


def _write_clean_copy(lap: LapReader, dst: Path) -> None:
    n = len(lap)
    needed = lap.path.stat().st_size + RESERVE_BYTES  # the copy is never bigger than the original
    check_size_limit(lap.path, needed, "the repaired copy (the original is unchanged)")
    check_free_space(dst.parent, needed, "the repaired copy (the original is unchanged)", lap.path)
    out = h5py.File(dst, "w", libver="latest")
    keep = []  # no dataset is closed before the flush (see abandon)
    guard = None
    try:
        guard = SpaceGuard(dst, 0)
        guard.ensure(needed)  # reserve it all now: HDF5 then never meets a full disk
        out.attrs.update({k: v for k, v in lap._f.attrs.items()})
        out.attrs["version"] = np.int64(VERSION)  # the copy holds every dataset of this version (derive_missing)
        for name in FRAME_DATASETS:
            src = lap._ds[name]
            ds = out.create_dataset(name, shape=(n, *src.shape[1:]), maxshape=(None, *src.shape[1:]),
                                    dtype=np.uint8, chunks=src.chunks, compression=src.compression,
                                    compression_opts=src.compression_opts)
            keep.append(ds)
            chunk_rows = src.chunks[0]
            zeros = (0,) * (src.ndim - 1)
            for start in range(0, n, chunk_rows):
                if start + chunk_rows <= n and src.compression in (None, "lzf", "gzip"):
                    mask, raw = src.id.read_direct_chunk((start, *zeros))
                    ds.id.write_direct_chunk((start, *zeros), raw, mask)
                else:
                    ds[start:min(n, start + chunk_rows)] = src[start:min(n, start + chunk_rows)]
        for name, dt in SCALAR_DATASETS.items():
            keep.append(out.create_dataset(name, data=lap._scalars[name], maxshape=(None,), dtype=dt,
                                           chunks=(SCALAR_CHUNK,)))
        keep.append(out.create_dataset(COMMITTED, data=np.int64(n)))
        flush_and_close(out)
    except NoSpace as e:
        _close_healthy(out)
        raise write_error(e, lap.path, "for the repaired copy; the original is unchanged") from None
    except BaseException:
        abandon(out)
        raise
    finally:
        if guard is not None:
            guard.release()
    os_fsync(dst)


def _close_healthy(f: h5py.File) -> None:
    """Close a file no write of which failed (the writer stopped in time); abandon it if even that fails."""
    try:
        flush_and_close(f)
    except Exception:
        abandon(f)


def os_fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def check_and_repair(path, *, keep_original: bool = False) -> tuple[int, bool]:
    """Check a lap log; if its writer died, make it a clean file holding every committed frame.

    Returns (frames, repaired). A clean file is left alone. A crashed one is copied (committed frames
    only, compressed chunks copied as they are) to a hidden file beside it, the copy is verified, then
    renamed over the original (``keep_original``: the original is kept as ``PATH.crashed``). Refuses a
    file a recorder is still writing. Any other problem is a `LapLogError`; a full or read-only disk is
    one too (`LapLogFull` for a full one), and then the original is untouched and no temporary file is
    left. Orphan temporary files of killed recorders and repairs in the file's folder are removed."""
    path = Path(path)
    if not path.exists():
        raise LapLogError("no such file", path)
    for q in remove_orphans(path.parent, kinds=("init", "repair")):
        print(f"note: {q}: removed an orphan temporary file (its process was killed while writing it)")
    with _no_writer(path) if path.is_file() else contextlib.nullcontext():
        with LapReader(path, _writer_check=False) as lap:
            n = len(lap)
            if lap.writer_state == CLEAN:
                return n, False
            tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.repair")
            try:
                try:
                    _write_clean_copy(lap, tmp)
                except (OSError, RuntimeError) as e:
                    raise write_error(e, path, "while writing the repaired copy; the original is unchanged "
                                      "(free some space, or copy the file to a writable disk and repair it "
                                      "there)") from None
                with LapReader(tmp, _writer_check=False) as check:
                    if check.writer_state != CLEAN or len(check) != n:
                        raise LapLogError("repair: the repaired copy does not verify", path)
                    for i in {0, n // 2, n - 1} if n else ():
                        if not np.array_equal(check[i]["left"], lap[i]["left"]):
                            raise LapLogError(f"repair: frame {i} differs in the repaired copy", path)
            except BaseException:
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
                raise
        try:
            if keep_original:
                backup = path.with_name(path.name + ".crashed")
                if backup.exists():
                    raise LapLogError(f"{backup.name} exists already; refusing to overwrite it", path)
                os.link(path, backup)
            os.replace(tmp, path)
        except OSError as e:
            raise write_error(e, path, "while replacing the file; the original is unchanged") from None
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
    return n, True

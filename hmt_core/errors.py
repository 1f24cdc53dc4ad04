"""One error type for every bad input, and the one place that turns it into a single line.

Every command (`hmt <verb>`, `python -m hmt_core.<verb>`) runs inside `cli_errors()`: an `HmtError`, or
an `OSError` of any kind (no such file, permission denied, read-only file system, no space left, is a
directory, ...), ends the program with one line on stderr, ``error: <file or key>: <problem>``, and exit
code 2 (docs/errors.md). `hmt_core.config.app` translates Hydra's and OmegaConf's errors into
`ConfigError` first, so a config error takes the same path.
"""
from __future__ import annotations

import contextlib
import os
import re
import sys
from pathlib import Path

EXIT_BAD_INPUT = 2


class HmtError(Exception):
    """A problem with something the user gave us (a file, a config, a command-line value)."""

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = str(path) if path is not None else None
        self.message = message
        super().__init__(f"{self.path}: {message}" if self.path else message)


class ConfigError(HmtError):
    """A model/track/training config that cannot be used."""


class LapLogError(HmtError):
    """A lap log (hmt-lap) or processed frames file (hmt-frames) that cannot be read."""


class LapLogBusy(LapLogError):
    """A lap log or frames file marked open for writing: a writer has it (or died with it open), or a
    concurrent reader's lock probe collided with this open. Readers may retry briefly."""


class CheckpointError(HmtError):
    """A checkpoint that cannot be loaded safely."""


# h5py and other C libraries report the file and errno inside the message, not as attributes:
# "Unable to synchronously create file (unable to open file: name = '/x.h5', errno = 30, ...)"
_H5_NAME = re.compile(r"name = '([^']*)'")
_H5_ERRNO = re.compile(r"errno = (\d+)")


def _problem(text: str) -> str:
    """``Read-only file system`` -> ``read-only file system`` (an acronym such as ``HDF5`` is kept)."""
    text = text.strip().rstrip(".")
    return text if len(text) > 1 and text[1].isupper() else text[:1].lower() + text[1:]


def one_line(text: str) -> str:
    """A message of several lines as one (its lines joined by ``; ``)."""
    return "; ".join(line.strip() for line in str(text).splitlines() if line.strip())


def os_error_line(e: OSError) -> str:
    """``<file>: <problem>`` for an OSError: the file from ``e.filename`` (and ``e.filename2``), the
    problem from the errno's text (``no space left on device``, ``read-only file system``, ...)."""
    name = e.filename
    if name is None:  # h5py and other C libraries: the file and the errno are in the message
        text = " ".join(str(e).split())
        m, n = _H5_NAME.search(text), _H5_ERRNO.search(text)
        if m and n and int(n.group(1)) > 0:
            return f"{m.group(1)}: {_problem(os.strerror(int(n.group(1))))}"
        if m:
            return f"{m.group(1)}: {_problem(text)}"
        return _problem(e.strerror) if e.strerror else (text or type(e).__name__)
    line = f"{os.fsdecode(name) if isinstance(name, bytes) else name}: {_problem(e.strerror or str(e))}"
    if e.filename2 is not None:
        other = e.filename2
        line += f" (with {os.fsdecode(other) if isinstance(other, bytes) else other})"
    return line


def error_line(e: BaseException) -> str:
    """The one line (without ``error: ``) that `cli_errors` prints for `e`."""
    if isinstance(e, OSError):
        return os_error_line(e)
    return one_line(e) or type(e).__name__


def fail(e: BaseException) -> SystemExit:
    """Print `e` as the one ``error:`` line on stderr; returns the SystemExit(2) to raise."""
    print(f"error: {error_line(e)}", file=sys.stderr, flush=True)
    return SystemExit(EXIT_BAD_INPUT)


@contextlib.contextmanager
def cli_errors():
    """Turn an HmtError or an OSError into ``error: ...`` on stderr and exit 2 (no traceback)."""
    try:
        yield
    except (HmtError, OSError) as e:
        raise fail(e) from None


class LapLogFull(LapLogError):
    """A write failed because the disk is full or a file-size limit was reached (ENOSPC, EFBIG, EDQUOT)."""

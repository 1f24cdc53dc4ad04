"""One error type for every bad input, and the one place that turns it into a single line.

Every entry point (`python -m hmt_core.<verb>`) runs inside `cli_errors()`: an `HmtError` (or an
OSError on a named file) ends the program with one line, `error: <file>: <problem>`, and exit code 2.
"""
from __future__ import annotations

import contextlib
import sys
from pathlib import Path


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


@contextlib.contextmanager
def cli_errors():
    """Turn HmtError into `error: ...` on stderr and exit 2 (no traceback)."""
    try:
        yield
    except HmtError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    except FileNotFoundError as e:
        print(f"error: {e.filename}: no such file or directory", file=sys.stderr)
        raise SystemExit(2) from None


def hydra_cli_errors():
    """Hydra swallows exceptions into its own traceback printer; for Hydra apps we wrap the task
    function with this decorator so bad input still ends with one line and exit 2."""
    import functools

    def deco(fn):
        @functools.wraps(fn)
        def wrapper(*a, **k):
            with cli_errors():
                return fn(*a, **k)

        return wrapper

    return deco

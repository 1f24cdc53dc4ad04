"""Small pieces the apps share."""
from __future__ import annotations

import errno
import os
import time
from pathlib import Path

from hmt_core.errors import ConfigError


def say(app: str, msg: str) -> None:
    """A progress line of a long-running app: ``[<app> HH:MM:SS] msg``, flushed at once."""
    print(f"[{app} {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def output_folder(key: str, value) -> Path:
    """The folder an app writes into (``key=value``), checked before any work: one line when a file is
    in its way (the OS would only say "file exists"), or when it cannot be made or written (a read-only
    file system, no permission). The folder itself is made by the writer."""
    p = Path(str(value))
    if p.exists() and not p.is_dir():
        raise ConfigError(f"is a file, not a folder ({key}= names the folder to write into)", path=p)
    here = p.absolute()
    base = next((q for q in (here, *here.parents) if q.exists()), None)
    if base is not None and base.is_dir() and not os.access(base, os.W_OK | os.X_OK):
        code = errno.EROFS if os.statvfs(base).f_flag & os.ST_RDONLY else errno.EACCES
        raise OSError(code, os.strerror(code), str(base))
    if base is not None and not base.is_dir():
        raise OSError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(base))
    return p

"""Small pieces the apps share."""
from __future__ import annotations

import time


def say(app: str, msg: str) -> None:
    """A progress line of a long-running app: ``[<app> HH:MM:SS] msg``, flushed at once."""
    print(f"[{app} {time.strftime('%H:%M:%S')}] {msg}", flush=True)

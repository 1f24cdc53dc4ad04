"""`hmt laplog check files=[a.h5,b.h5] [repair=false] [keep_original=true]`: validate lap logs and repair
those whose writer died (conf/laplog.yaml). Each bad file is one ``error:`` line; the others are still
checked; the exit status is 2 when any file failed."""
from __future__ import annotations

import sys

from hmt_core.config import hydra_app, to_plain
from hmt_core.data.laplog import CLEAN, CRASHED, LIVE, LapReader, check_and_repair
from hmt_core.errors import ConfigError, cli_errors

ACTIONS = ("check",)


def _check(path: str, repair: bool, keep_original: bool) -> None:
    if not repair:
        with LapReader(path) as lap:
            state = {CLEAN: "ok", LIVE: "being recorded",
                     CRASHED: "writer died (run with repair=true to repair)"}[lap.writer_state]
            print(f"{path}: {len(lap)} frames, {state}")
        return
    n, repaired = check_and_repair(path, keep_original=keep_original)
    print(f"{path}: {n} frames, " + ("writer had died: repaired" if repaired else "ok"))


@hydra_app("laplog")
def _app(cfg) -> None:
    paths = to_plain(cfg.files)
    paths = [paths] if isinstance(paths, str) else list(paths or [])
    if not paths:
        raise ConfigError("laplog check: set files=[a.h5,b.h5] (or files=one.h5)")
    failed = 0
    for p in paths:
        try:
            with cli_errors():
                _check(str(p), bool(cfg.repair), bool(cfg.keep_original))
        except SystemExit:
            failed += 1
    if failed:
        sys.exit(2)


def main() -> None:
    """``check`` is the action (the only one); the rest of the command line is Hydra's."""
    args = sys.argv[1:]
    if not args or args[0] not in ACTIONS:
        print("usage: hmt laplog check files=[a.h5,b.h5] [repair=false] [keep_original=true]", file=sys.stderr)
        sys.exit(2)
    del sys.argv[1]
    _app()


if __name__ == "__main__":
    main()

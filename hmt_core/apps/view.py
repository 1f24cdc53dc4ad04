"""`hmt view data=<folder>`: the lap browser (conf/view.yaml, docs/view.md); ``export=<lap> out=<file.mp4>``
writes one lap as an H.264 MP4 with its recorded steering drawn instead."""
from __future__ import annotations

import sys
from pathlib import Path

from omegaconf import OmegaConf

from hmt_core.config import hydra_app
from hmt_core.drive.monitor import ServerThread, is_loopback
from hmt_core.errors import ConfigError
from hmt_core.tasks import get_tasks
from hmt_core.view.laps import find_lap
from hmt_core.view.server import LapBrowser, make_app
from hmt_core.view.video import export_lap

from ._common import say


def serve(browser: LapBrowser, host: str, port: int) -> None:
    server = ServerThread(make_app(browser), host, port, name="hmt-view").start()
    say("view", f"{server.url}/  ({browser.data}; zone spec {browser.spec_path}; Ctrl-C stops)")
    if not is_loopback(host):
        say("view", f"warning: listening on {host}: anyone who can reach it can label laps and repair crashed ones")
    try:
        server.thread.join()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()


@hydra_app("view")
def _app(cfg) -> None:
    if OmegaConf.is_missing(cfg, "laps") or cfg.laps in (None, ""):
        raise ConfigError("view: set data=... (hmt view data=LAPS_DIR)")
    data = Path(str(cfg.laps))
    if not data.is_dir():
        raise ConfigError("no such folder (data= names a folder of lap logs)", path=data)
    if cfg.export:
        if not cfg.out:
            raise ConfigError("view: export= needs out=<file.mp4>")
        lap = find_lap(data, str(cfg.export))
        n = export_lap(lap, Path(str(cfg.out)), {t.id: t.name for t in get_tasks()})
        print(f"wrote {cfg.out}: {lap.name}, {n} frames (H.264)")
        return
    try:
        port = int(cfg.port)
    except (TypeError, ValueError):
        raise ConfigError(f"port: must be a port number, got {cfg.port!r}") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"port: must be in [0, 65535], got {port}")
    browser = LapBrowser(data, zone_spec=cfg.zone_spec, checkpoints=cfg.checkpoints, classifier=str(cfg.classifier),
                         servants=cfg.get("servants"))
    serve(browser, str(cfg.host), port)


def main() -> None:
    """``data=<folder>`` names the laps (Hydra reads ``data`` as hmt's data config group, so the app's key
    is ``laps``: ``data=`` on the command line is turned into ``laps=``)."""
    sys.argv = [f"laps={a[5:]}" if a.startswith("data=") else a for a in sys.argv]
    _app()


if __name__ == "__main__":
    main()

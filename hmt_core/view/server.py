"""The lap browser's web app (Starlette): the lap list, a lap's page, its frames, the zone spec.

Pages are plain HTML + vanilla JS from ``static/`` (package data, no build step); the JSON API under
``/api`` is what they call:

===========================================  =====================================================
``GET  /api/laps``                           the lap list (and the files that do not open)
``GET  /api/laps/{name}``                    a lap's series: steering, timestamps, zones, the spec's ranges
``GET  /api/laps/{name}/frame/{i}?eye=left``  one frame, PNG (the recorded pixels)
``GET  /api/laps/{name}/overlay``            with checkpoints: the MCN's task, each servant's steering
``POST /api/laps/{name}/zones``              ``{runs: [{start, end, zone}], exclude: [{start, end}]}``:
                                             the lap's ranges in the zone spec, written atomically
``POST /api/laps/{name}/repair``             a crashed lap: `check_and_repair` (the original kept)
===========================================  =====================================================

Every problem is a message on the page (``{"error": "..."}`` with status 4xx) and one ``warning:`` line
in the log. Lap logs are only read; the zone spec is the one file written (docs/view.md).
"""
from __future__ import annotations

import json
import threading
from collections.abc import Callable
from pathlib import Path

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from hmt_core.errors import ConfigError, HmtError

from .laps import (ZONE_SPEC_NAME, find_lap, frame_png, lap_key, lap_series, list_laps, load_zone_spec,
                   repair_lap, save_zone_spec, spec_ranges, task_table)

try:  # the overlay runs the networks (torch); without torch the viewer still browses and labels
    from .overlay import Overlays
except ModuleNotFoundError as e:  # pragma: no cover - depends on the install
    if e.name != "torch":
        raise
    Overlays = None

STATIC = Path(__file__).with_name("static")


def _print(msg: str) -> None:
    print(msg, flush=True)


class LapBrowser:
    """The state behind the pages: the data folder, the zone spec's path, the checkpoints' overlays."""

    def __init__(self, data, zone_spec=None, checkpoints=None, classifier: str = "mcn", servants: dict | None = None,
                 log: Callable[[str], None] = _print):
        self.data = Path(str(data))
        if not self.data.is_dir():
            raise ConfigError("no such folder (data= names a folder of lap logs)", path=self.data)
        self.spec_path = Path(str(zone_spec)) if zone_spec else self.data / ZONE_SPEC_NAME
        self.log = log
        self.checkpoints = checkpoints
        self.overlays = None
        if checkpoints:
            if Overlays is None:
                raise ConfigError("checkpoints= runs the networks on torch, which this install lacks",
                                  path=checkpoints)
            self.overlays = Overlays(checkpoints, classifier=classifier, servants=servants)
        self.lock = threading.Lock()  # one save of the spec at a time

    def warn(self, msg: str) -> None:
        self.log(f"warning: {msg}")

    def spec(self):
        spec, raw, err = load_zone_spec(self.spec_path)
        if err:
            self.warn(err)
        return spec, raw, err


def _error(status: int, msg: str, browser: LapBrowser) -> JSONResponse:
    browser.warn(msg)
    return JSONResponse({"error": msg}, status_code=status)


def make_app(browser: LapBrowser) -> Starlette:
    b = browser

    def page(name: str):
        def endpoint(request: Request):
            return FileResponse(STATIC / name, headers={"Cache-Control": "no-store"})
        return endpoint

    def laps(request: Request):
        entries = list_laps(b.data)
        for e in entries:
            if e.error:
                b.warn(e.error)
            elif e.writer_state == "crashed":
                b.warn(f"{e.path}: the writer died while recording; its {e.frames} committed frames are shown "
                       f"(repair: {e.as_json()['repair']})")
        _, _, spec_err = b.spec()
        msg = None
        if not entries:
            msg = f"{b.data}: no lap logs (*.h5) in this folder (record some: hmt sim laps=1 out_dir={b.data})"
            b.warn(msg)
        return JSONResponse({"data": str(b.data), "zone_spec": str(b.spec_path), "spec_error": spec_err,
                             "message": msg, "checkpoints": None if b.checkpoints is None else str(b.checkpoints),
                             "tasks": task_table(), "laps": [e.as_json() for e in entries]})

    def lap(request: Request):
        try:
            path = find_lap(b.data, request.path_params["name"])
            spec, _, spec_err = b.spec()
            info = lap_series(path, spec)
        except HmtError as e:
            return _error(404 if "no such lap" in str(e) else 422, str(e), b)
        if info["spec_error"]:
            b.warn(info["spec_error"])
        info["spec_error"] = info["spec_error"] or spec_err
        info["zone_spec"] = str(b.spec_path)
        info["tasks"] = task_table()
        info["overlay"] = b.overlays is not None
        if info["writer_state"] == "crashed":
            info["repair"] = f"hmt laplog check files={path} repair=true keep_original=true"
        return JSONResponse(info)

    def frame(request: Request):
        try:
            path = find_lap(b.data, request.path_params["name"])
            png = frame_png(path, int(request.path_params["index"]), request.query_params.get("eye", "left"))
        except HmtError as e:
            return _error(404, str(e), b)
        return Response(png, media_type="image/png", headers={"Cache-Control": "max-age=3600"})

    def overlay(request: Request):
        if b.overlays is None:
            return JSONResponse({"error": "no checkpoints (hmt view ... checkpoints=<folder>)"}, status_code=404)
        try:
            path = find_lap(b.data, request.path_params["name"])
            spec, _, _ = b.spec()
            zones = lap_series(path, spec)["zone"]
            return JSONResponse(b.overlays.lap(path, zones))
        except HmtError as e:
            return _error(422, str(e), b)

    async def save_zones(request: Request):
        try:
            body = json.loads(await request.body())
            runs_in, exclude = list(body.get("runs") or []), list(body.get("exclude") or [])
        except (ValueError, TypeError, AttributeError):
            return _error(400, "the request is not {runs: [...], exclude: [...]} JSON", b)
        with b.lock:
            try:
                path = find_lap(b.data, request.path_params["name"])
                spec, raw, err = b.spec()
                if err:
                    return _error(409, f"{err}; fix or remove the file first (it is not overwritten)", b)
                n = len(lap_series(path, None)["zone_log"])
                ranges = spec_ranges(n, runs_in, exclude)
                save_zone_spec(b.spec_path, raw, lap_key(path.name), ranges)
            except (HmtError, KeyError, TypeError, ValueError) as e:
                return _error(422, f"{request.path_params['name']}: {e}", b)
        excluded = sum(r["end"] - r["start"] for r in ranges if r["zone"] == -1)
        b.log(f"wrote {b.spec_path}: {path.name}, {len(ranges)} ranges" + (f", {excluded} frames excluded" if excluded else ""))
        return JSONResponse({"saved": str(b.spec_path), "ranges": ranges, "excluded_frames": excluded})

    def repair(request: Request):
        try:
            path = find_lap(b.data, request.path_params["name"])
            n, repaired = repair_lap(path)
        except HmtError as e:
            return _error(422, str(e), b)
        b.log(f"{path}: {n} frames, " + (f"writer had died: repaired (original kept as {path}.crashed)"
                                         if repaired else "ok"))
        return JSONResponse({"frames": n, "repaired": repaired})

    routes = [
        Route("/", page("index.html")),
        Route("/lap/{name}", page("lap.html")),
        Route("/api/laps", laps),
        Route("/api/laps/{name}", lap),
        Route("/api/laps/{name}/frame/{index:int}", frame),
        Route("/api/laps/{name}/overlay", overlay),
        Route("/api/laps/{name}/zones", save_zones, methods=["POST"]),
        Route("/api/laps/{name}/repair", repair, methods=["POST"]),
        Mount("/static", app=StaticFiles(directory=str(STATIC)), name="static"),
    ]
    return Starlette(routes=routes)

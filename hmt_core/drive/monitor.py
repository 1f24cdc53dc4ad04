"""The drive loop's live page (`hmt drive ... monitor.enabled=true`): frames, the MCN, commands, timing,
faults, and mode buttons, served by Starlette + uvicorn from a thread of its own.

The loop never waits on the page. `MonitorPart` (a loop part) puts a snapshot of the record into a
`Slot` (one lock-protected reference, replaced each loop: references to the frames the camera made this
loop, a few numbers); the server thread reads the latest snapshot when a browser asks and does all the
work there (JPEG encoding, JSON). A slow or closed browser only makes the server thread slower.

Anything that changes the car needs the token printed at start (``X-HMT-Token`` header or
``?token=``); reading the page does not. The server listens on 127.0.0.1 unless ``monitor.host=`` says
otherwise. Mode buttons go through the loop's own mode requests: `MonitorRequest` is a mode-request
source like `hardware.KeyRequest` (``desired(link)``); on the car it is combined with the configured
source (`LatestRequest`: the latest change wins) and the board acknowledges as for any request; on the
simulator `MonitorPart` applies it to ``record["mode"]`` (the modes the loop was built for).

Controls are a small registry (`Monitor.add_control`): the mode buttons are one control; another (a
decision engine's "next intent") is added the same way, with its own handler, and the page draws every
control's buttons from the state.
"""
from __future__ import annotations

import asyncio
import hmac
import ipaddress
import secrets
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, Response
from starlette.routing import Route

from hmt_core.errors import ConfigError

from .parts import warn
from .vehicle import MODES

try:
    import uvicorn
except ModuleNotFoundError:  # pragma: no cover - a base dependency; guarded for a clear message
    uvicorn = None

TOKEN_HEADER = "X-HMT-Token"


# --- the slot --------------------------------------------------------------------------------------------
class Slot:
    """The latest value, behind a lock held only to swap or read one reference."""

    def __init__(self):
        self._lock = threading.Lock()
        self._value = None
        self.version = 0

    def put(self, value) -> None:
        with self._lock:
            self._value = value
            self.version += 1

    def get(self):
        with self._lock:
            return self._value, self.version


# --- mode requests ---------------------------------------------------------------------------------------
class MonitorRequest:
    """Mode requests from the page's buttons: ``desired(link)`` is the mode last asked for (None before
    any), like `hardware.KeyRequest`."""

    def __init__(self):
        self.want: str | None = None
        self.seq = 0

    def ask(self, mode: str) -> None:
        if mode not in MODES:
            raise ConfigError(f"mode must be one of {MODES}, got {mode!r}")
        self.want = mode
        self.seq += 1

    def desired(self, link=None) -> str | None:
        return self.want


class LatestRequest:
    """Several mode-request sources at once (the transmitter's switch and the page): the request of the
    source whose answer changed last wins, so a page click is not undone by a switch that merely stays
    where it is, and a move of the switch overrides an earlier click."""

    def __init__(self, *sources):
        self.sources = [s for s in sources if s is not None]
        self.last: list = [None] * len(self.sources)
        self.seq: list = [getattr(s, "seq", None) for s in self.sources]
        self.want: str | None = None

    def desired(self, link=None) -> str | None:
        for k, s in enumerate(self.sources):
            v = s.desired(link)
            seq = getattr(s, "seq", None)
            if v != self.last[k] or seq != self.seq[k]:
                self.last[k], self.seq[k] = v, seq
                if v is not None:
                    self.want = v
        return self.want


# --- the loop part ---------------------------------------------------------------------------------------
@dataclass
class Snapshot:
    """What one loop leaves for the page (references; nothing is copied or encoded in the loop)."""

    loop: int
    wall: float
    mode: str
    time: float | None
    left: np.ndarray | None
    right: np.ndarray | None
    steering: float | None
    throttle: float | None
    task_id: int | None
    task_name: str | None
    probs: np.ndarray | None
    loop_ms: float | None
    faults: dict = field(default_factory=dict)
    stop_reason: str | None = None


class MonitorPart:
    """Publishes each loop's snapshot into the slot; with `apply_modes` (the simulator, where no board
    acknowledges) it also applies the page's mode request to ``record["mode"]``, for the next loop, if the
    loop was built for that mode (`modes`)."""

    name = "monitor"

    def __init__(self, slot: Slot, request: MonitorRequest | None = None, modes=MODES, apply_modes: bool = False,
                 profiler=None):
        self.slot, self.request, self.modes, self.apply = slot, request, tuple(modes), apply_modes
        self.profiler = profiler
        self._seq = None

    def run(self, record: dict) -> None:
        if self.apply and self.request is not None and self.request.seq != self._seq:
            self._seq = self.request.seq
            want = self.request.desired()
            if want is not None and want != record.get("mode"):
                if want in self.modes:
                    record["mode"] = want
                    print(f"mode: {want} (monitor)", flush=True)
                else:
                    warn(f"monitor: this run has no {want} mode (modes: {', '.join(self.modes)}); staying in "
                         f"{record.get('mode')}")
        d = record.get("pilot/decision") if record.get("mode") == "autonomous" else None
        times = self.profiler.times.get("loop") if self.profiler is not None else None
        faults = record.get("faults")
        self.slot.put(Snapshot(
            loop=int(record.get("loop", -1)), wall=time.monotonic(), mode=str(record.get("mode")),
            time=record.get("time"), left=record.get("cam/left"), right=record.get("cam/right"),
            steering=record.get("act/steering"), throttle=record.get("act/throttle"),
            task_id=None if d is None else int(d.task_id), task_name=None if d is None else d.task_name,
            probs=None if d is None else d.probs, loop_ms=times[-1] * 1e3 if times else None,
            faults=dict(faults) if faults else {}, stop_reason=record.get("stop_reason")))


# --- the server ------------------------------------------------------------------------------------------
def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ServerThread:
    """A uvicorn server for `app` on its own thread (its own event loop); `port` 0 takes a free port."""

    def __init__(self, app, host: str = "127.0.0.1", port: int = 0, name: str = "hmt-http", key: str = "port"):
        if uvicorn is None:
            raise ConfigError("the monitor needs uvicorn (pip install uvicorn)")
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        # connections inherit a send buffer that holds a whole frame: one write hands it to the kernel, and
        # a slow reader costs the server no wake-up per chunk it takes
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        try:
            self.sock.bind((host, int(port)))
        except OSError as e:
            self.sock.close()
            raise ConfigError(f"{key}: cannot listen on {host}:{port} ({(e.strerror or str(e)).lower()})") from None
        self.host, self.port = host, self.sock.getsockname()[1]
        config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)

    def _run(self) -> None:
        asyncio.run(self.server.serve(sockets=[self.sock]))

    def start(self, timeout: float = 10.0) -> ServerThread:
        self.thread.start()
        end = time.monotonic() + timeout
        while not self.server.started and self.thread.is_alive() and time.monotonic() < end:
            time.sleep(0.01)
        if not self.server.started:
            raise ConfigError(f"the web server on {self.host}:{self.port} did not start")
        return self

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def stop(self, timeout: float = 5.0) -> None:
        self.server.should_exit = True
        self.thread.join(timeout)
        self.sock.close()


@dataclass
class Control:
    """A row of buttons on the page: `choices`, `handler(choice)` (token required), the current value."""

    name: str
    label: str
    choices: tuple[str, ...]
    handler: Callable[[str], None]
    current: Callable[[], str | None] = lambda: None
    enabled: tuple[str, ...] | None = None  # the choices this run can take (None: all)


class Monitor:
    """The live page: the slot the loop publishes into, the controls, the token, the server."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, token: str | None = None, jpeg_quality: int = 80,
                 max_fps: float = 10.0):
        self.slot = Slot()
        self.request = MonitorRequest()
        self.token = token or secrets.token_urlsafe(12)
        self.host, self.port, self.quality = str(host), int(port), int(jpeg_quality)
        self.min_interval = 1.0 / float(max_fps)  # JPEGs per eye at most this often, however many clients ask
        self.controls: dict[str, Control] = {}
        self.server: ServerThread | None = None
        self._jpeg: dict[str, tuple[int, float, bytes | None]] = {}
        self._jpeg_lock = threading.Lock()

    def add_control(self, control: Control) -> None:
        """Register a row of buttons (the mode; later e.g. a decision engine's next intent)."""
        self.controls[control.name] = control

    def mode_part(self, modes=MODES, apply_modes: bool = False) -> MonitorPart:
        """The mode buttons (through `self.request`) and the loop part that publishes the snapshot (and with
        `apply_modes`, the simulator, applies the requested mode); `modes`: the modes this loop can run."""
        self.add_control(Control("mode", "mode", MODES, self.request.ask,
                                 current=lambda: (self.slot.get()[0] or _NONE).mode, enabled=tuple(modes)))
        self._part = MonitorPart(self.slot, self.request, modes=modes, apply_modes=apply_modes)
        return self._part

    # --- the app -----------------------------------------------------------------------------------
    def authorized(self, request: Request) -> bool:
        given = request.headers.get(TOKEN_HEADER) or request.query_params.get("token") or ""
        return hmac.compare_digest(given.encode(), self.token.encode())

    def state(self) -> dict:
        snap, version = self.slot.get()
        controls = [{"name": c.name, "label": c.label, "choices": list(c.choices), "current": c.current(),
                     "enabled": list(c.enabled or c.choices)} for c in self.controls.values()]
        if snap is None:
            return {"loop": None, "version": version, "controls": controls}
        age = time.monotonic() - snap.wall
        return {"loop": snap.loop, "version": version, "mode": snap.mode, "time": snap.time,
                "steering": snap.steering, "throttle": snap.throttle, "task_id": snap.task_id,
                "task_name": snap.task_name, "probs": None if snap.probs is None else [float(p) for p in snap.probs],
                "loop_ms": snap.loop_ms, "age_s": age, "faults": snap.faults, "stop_reason": snap.stop_reason,
                "controls": controls, "has_frame": snap.left is not None}

    def jpeg(self, eye: str) -> bytes | None:
        """The latest frame of one eye as JPEG, encoded here (the server's thread), at most `max_fps` times a
        second per eye: a client asking faster (or many clients) get the last one again."""
        snap, version = self.slot.get()
        if snap is None:
            return None
        with self._jpeg_lock:
            cached = self._jpeg.get(eye)
            now = time.monotonic()
            if cached is not None and (cached[0] == version or now - cached[1] < self.min_interval):
                return cached[2]
            img = snap.left if eye == "left" else snap.right
            if img is None:
                return cached[2] if cached else None
            ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[:, :, ::-1]),
                                   [cv2.IMWRITE_JPEG_QUALITY, self.quality])
            data = buf.tobytes() if ok else None
            self._jpeg[eye] = (version, now, data)
            return data

    def app(self) -> Starlette:
        def page(request: Request):
            return HTMLResponse(PAGE, headers={"Cache-Control": "no-store"})

        def state(request: Request):
            return JSONResponse(self.state(), headers={"Cache-Control": "no-store"})

        def frame(request: Request):
            eye = request.path_params["eye"]
            if eye not in ("left", "right"):
                return JSONResponse({"error": "eye must be left or right"}, status_code=404)
            data = self.jpeg(eye)
            if data is None:
                return Response(status_code=204)
            return Response(data, media_type="image/jpeg", headers={"Cache-Control": "no-store"})

        async def control(request: Request):
            if not self.authorized(request):
                return JSONResponse({"error": f"refused: this changes the car; send the token printed at start "
                                              f"({TOKEN_HEADER} header or ?token=)"}, status_code=403)
            c = self.controls.get(request.path_params["name"])
            if c is None:
                return JSONResponse({"error": f"no control {request.path_params['name']!r}"}, status_code=404)
            try:
                body = await request.json()
                choice = str(body["value"])
            except (ValueError, KeyError, TypeError):
                return JSONResponse({"error": "the request is not {\"value\": ...} JSON"}, status_code=400)
            if choice not in (c.enabled or c.choices):
                return JSONResponse({"error": f"{c.name}: {choice!r} is not one of {list(c.enabled or c.choices)}"},
                                    status_code=422)
            try:
                c.handler(choice)
            except ConfigError as e:
                return JSONResponse({"error": str(e)}, status_code=422)
            return JSONResponse({"ok": True, "name": c.name, "value": choice})

        return Starlette(routes=[Route("/", page), Route("/api/state", state),
                                 Route("/api/frame/{eye}.jpg", frame),
                                 Route("/api/control/{name}", control, methods=["POST"])])

    def start(self) -> Monitor:
        self.server = ServerThread(self.app(), self.host, self.port, name="hmt-monitor", key="monitor.port").start()
        self.port = self.server.port
        return self

    @property
    def url(self) -> str:
        return self.server.url if self.server is not None else f"http://{self.host}:{self.port}"

    def announce(self) -> None:
        print(f"monitor: {self.url}/?token={self.token}  (token {self.token}: needed to change the mode)", flush=True)
        if not is_loopback(self.host):
            warn(f"monitor: listening on {self.host} (beyond this machine): anyone who can reach it sees the "
                 "camera; changes need the token")

    def shutdown(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None


_NONE = Snapshot(-1, 0.0, "?", None, None, None, None, None, None, None, None, None)


def monitor_settings(cfg) -> dict | None:
    """`monitor` of conf/drive.yaml: ``monitor=true`` / ``monitor=false`` or a mapping ``{enabled, host,
    port}``; returns None when off, else ``{host, port}``. A host beyond loopback must be given
    explicitly (``monitor.host=0.0.0.0``): it is never a default."""
    m = cfg.get("monitor") if hasattr(cfg, "get") else None
    if m is None or m is False:
        return None
    if m is True:
        m = {}
    elif not hasattr(m, "get"):
        raise ConfigError(f"monitor: must be true, false or {{enabled, host, port}}, got {m!r}")
    elif not bool(m.get("enabled", False)):
        return None
    host = str(m.get("host", "127.0.0.1"))
    try:
        port = int(m.get("port", 8765))
    except (TypeError, ValueError):
        raise ConfigError(f"monitor.port: must be a port number, got {m.get('port')!r}") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"monitor.port: must be in [0, 65535], got {port}")
    return {"host": host, "port": port}


PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>hmt drive: monitor</title>
<style>
body { font: 14px/1.4 system-ui, sans-serif; margin: 16px; background: #fafafa; color: #222; }
.eyes { display: flex; gap: 8px; } .eyes img { width: 448px; height: 251px; background: #000; }
.grid { display: grid; grid-template-columns: max-content auto; gap: 2px 14px; margin: 10px 0; }
.bar { display: inline-block; height: 10px; background: #1f77b4; vertical-align: middle; }
button { font-size: 15px; padding: 6px 16px; margin-right: 6px; } button.active { background: #1f5fb4; color: #fff; }
.message { padding: 6px 10px; background: #fdecea; color: #8a1c13; border: 1px solid #f3b8b3; margin: 6px 0; }
.message:empty { display: none; }
</style></head><body>
<h1 style="font-size:20px;margin:0 0 8px">hmt drive: live</h1>
<div id="message" class="message"></div>
<div class="eyes"><img id="left" alt="left eye"><img id="right" alt="right eye"></div>
<div class="grid">
  <b>mode</b><span id="mode">-</span>
  <b>loop</b><span id="loop">-</span>
  <b>steering</b><span id="steering">-</span>
  <b>throttle</b><span id="throttle">-</span>
  <b>MCN task</b><span id="task">-</span>
  <b>MCN probabilities</b><span id="probs">-</span>
  <b>loop time</b><span id="timing">-</span>
  <b>faults</b><span id="faults">-</span>
</div>
<div id="controls"></div>
<script>
"use strict";
const params = new URLSearchParams(location.search);
const TOKEN = params.get("token") || "";
const $ = id => document.getElementById(id);
let shownLoop = null, busy = false;
function fmt(v, d) { return v == null ? "-" : Number(v).toFixed(d); }
function drawControls(controls) {
  const box = $("controls");
  for (const c of controls) {
    let row = box.querySelector('[data-control="' + c.name + '"]');
    if (!row) {
      row = document.createElement("div"); row.dataset.control = c.name;
      row.append(Object.assign(document.createElement("b"), {textContent: c.label + ": "}));
      for (const ch of c.choices) {
        const b = document.createElement("button"); b.textContent = ch; b.dataset.value = ch; b.id = c.name + "-" + ch;
        b.onclick = () => send(c.name, ch); row.append(b);
      }
      box.append(row);
    }
    for (const b of row.querySelectorAll("button")) {
      b.classList.toggle("active", b.dataset.value === c.current);
      b.disabled = !c.enabled.includes(b.dataset.value);
    }
  }
}
async function send(name, value) {
  const r = await fetch("/api/control/" + name, {method: "POST", headers: {"Content-Type": "application/json", "X-HMT-Token": TOKEN},
                                                 body: JSON.stringify({value})});
  const body = await r.json().catch(() => ({}));
  $("message").textContent = r.ok ? "" : (body.error || r.status);
}
async function tick() {
  if (busy) return; busy = true;
  try {
    const s = await (await fetch("/api/state")).json();
    drawControls(s.controls || []);
    if (s.loop != null) {
      $("mode").textContent = s.mode; $("loop").textContent = s.loop + (s.time != null ? "   t = " + fmt(s.time, 2) + " s" : "");
      $("steering").textContent = fmt(s.steering, 1); $("throttle").textContent = fmt(s.throttle, 2);
      $("task").textContent = s.task_id == null ? "-" : s.task_id + " " + s.task_name;
      $("probs").replaceChildren(...(s.probs || []).map((p, i) => {
        const span = document.createElement("span"); span.title = "task " + (i + 1);
        span.innerHTML = '<span class="bar" style="width:' + Math.round(60 * p) + 'px"></span> ' + p.toFixed(2) + "&nbsp;&nbsp;";
        return span; }));
      $("timing").textContent = fmt(s.loop_ms, 1) + " ms" + (s.loop_ms ? " (" + fmt(1000 / s.loop_ms, 0) + " Hz)" : "") + ", state " + fmt(s.age_s * 1000, 0) + " ms old";
      const f = Object.entries(s.faults || {}); $("faults").textContent = f.length ? f.map(([k, v]) => k + " " + v).join(", ") : "none";
      if (s.stop_reason) $("message").textContent = "stopped: " + s.stop_reason;
      if (s.has_frame && s.loop !== shownLoop) {
        for (const eye of ["left", "right"]) {
          const img = $(eye), loop = s.loop;
          img.onload = () => { img.dataset.loop = loop; };
          img.src = "/api/frame/" + eye + ".jpg?v=" + s.version;
        }
        shownLoop = s.loop;
      }
      document.body.dataset.mode = s.mode;
    }
  } catch (e) { $("message").textContent = "no connection to the drive loop (" + e.message + ")"; }
  finally { busy = false; }
}
setInterval(tick, 100); tick();
</script></body></html>
"""

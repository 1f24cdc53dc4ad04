"""`python -m hmt_core.drive`: the drive loop on the simulator or the car (conf/drive.yaml).

    python -m hmt_core.drive                                    # the expert drives one lap on the simulator
    python -m hmt_core.drive pilot=runs/demo/checkpoints sim.laps=3
    python -m hmt_core.drive mode=recording sim.laps=2          # log laps (the expert drives)
    python -m hmt_core.drive platform=car mode=recording        # the human drives, the ZED + Arduino log
    python -m hmt_core.drive platform=car pilot=runs/demo/checkpoints
"""
from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

from omegaconf import DictConfig, ListConfig

from hmt_core.config import hydra_app
from hmt_core.data.calibration import PwmCalibration
from hmt_core.drive.hardware import BoardLink, FixedRequest, IntentSwitch, KeyRequest, SwitchRequest, ZedCamera
from hmt_core.drive.monitor import Control, LatestRequest, Monitor, monitor_settings
from hmt_core.drive.parts import CommandMap, DriveFault, LapRecorderPart
from hmt_core.drive.pilots import load_pilot
from hmt_core.drive.simulator import SimActuator, SimCamera
from hmt_core.drive.vehicle import build_vehicle
from hmt_core.decision import check_intents, make_engine, plan, read_thresholds, resolve_intent
from hmt_core.errors import ConfigError
from hmt_core.sim.camera import check_frame_rate
from hmt_core.sim.expert import ExpertPilot
from hmt_core.sim.setup import SimSetup
from hmt_core.sim.track import Track

from ._common import output_folder


def _stamp() -> str:
    return time.strftime("%Y%m%d-%H%M%S")


def build_sim(cfg: DictConfig, monitor: Monitor | None = None):
    """The simulator's loop for `cfg` (returns the loop and the world); with a `monitor`, its part (the
    page's mode buttons switch between manual and `cfg.mode`)."""

    s = cfg.sim
    setup = SimSetup.create(str(s.track), str(s.vehicle), str(s.camera), seed=int(s.seed), randomize=bool(s.randomize))
    direction = str(s.direction)
    intents, destination = cfg.get("intents"), cfg.get("destination")
    intents = list(intents) if isinstance(intents, ListConfig) else intents
    routes = expert_routes(intents, destination, setup.track.oriented(direction))
    run = setup.run(direction, routes=routes, follow_plan=cfg.mode == "recording")  # the expert drives
    rate = float(setup.camera.frame_rate) if s.frame_rate is None else check_frame_rate(s.frame_rate, key="sim.frame_rate")
    laps, max_s = int(s.laps), float(cfg.max_seconds)

    def stop(w):
        return (laps > 0 and w.lap >= laps) or (max_s > 0 and w.time >= max_s)


    user = ExpertPilot(run.expert)
    pilot = None
    if cfg.mode == "autonomous":
        pilot = load_pilot(cfg.pilot, classifier=str(cfg.classifier), throttle=float(cfg.pilot_throttle),
                           track=setup.track, vehicle=setup.vehicle, seed=int(s.seed), smoothing=cfg.get("smoothing"),
                           handover=cfg.get("handover"), task_filter=cfg.get("task_filter"),
                           threads=int(cfg.get("threads", 1)),
                           providers=cfg.get("providers"), warm=cfg.get("warm"), routes=routes,
                           servants=cfg.get("servants"), fuse=bool(cfg.get("fuse", True)))
        intent_engine(cfg, pilot, run.track, intents, destination, monitor, seed=int(s.seed))
    recorder = None
    if cfg.mode == "recording":
        out = Path(str(cfg.out_dir))
        stamp = _stamp()
        recorder = LapRecorderPart(
            lambda lap: out / f"drive_{setup.track.name}_{direction}_{stamp}_lap{lap:02d}.h5" if lap >= 0 else None,
            direction=direction, track=setup.track.name, vehicle=setup.vehicle.name, camera=setup.camera.name,
            calibration=setup.vehicle.calibration)
    part = monitor.mode_part(("manual", str(cfg.mode)), apply_modes=True) if monitor is not None else None
    loop = build_vehicle(SimCamera(run.world, run.renderer, frame_rate=rate), SimActuator(run.world, stop_when=stop),
                         mode=str(cfg.mode), pilot=pilot, user=user, recorder=recorder,
                         commands=CommandMap.of(setup.vehicle), extra=[part] if part is not None else None)
    if part is not None:
        part.profiler = loop.profiler
    return loop, run.world, recorder


def intent_engine(cfg, pilot, track, intents, destination, monitor=None, seed: int = 0, live: bool = False):
    """Hand the hierarchy's decision to an ``intent`` engine (`hmt_core.decision`) on a track with forks when
    intents or a destination are given, or intents may be queued while it drives (`live`: the keyboard; a
    `monitor`: the live page's "next intent" buttons); returns the engine (None: the pilot keeps argmax)."""
    queued_later = (live or monitor is not None) and bool(track.forks)
    if not hasattr(pilot, "decide") or (intents is None and destination is None and not queued_later):
        return None
    engine = make_engine("intent", [t.id for t in pilot.tasks], track.route_map(), intents=intents,
                         destination=destination, seed=seed, segments=track.named_segments(),
                         thresholds=read_thresholds(cfg.pilot, [t.name for t in pilot.tasks]))
    pilot.decide = engine
    if monitor is not None and track.forks:
        routes = sorted({r for f in track.route_map() for r in f["routes"]})
        monitor.add_control(Control("intent", "next intent", (*routes, "left", "right"), engine.push,
                                    current=lambda: engine.queue[0] if engine.queue else None))
    return engine


def expert_routes(intents, destination, track):
    """The expert's route at each fork (it drives the simulator in recording mode and as `pilot=expert`):
    the intents themselves (route names, left/right; `any`: the fork's first route), the planner's queue for a
    destination, random (seeded), or None (the track's first routes). Checked against the track's forks."""
    if intents is None and destination is None:
        return None
    rm = track.route_map()
    if intents == "random":
        if not rm:
            raise ConfigError("intents: random: the track has no forks, so there is no route to choose")
        return "random"
    queue = plan(destination, rm, track.named_segments()) if destination is not None else check_intents(intents, rm)
    if not rm:
        return None

    def route(fork: str, k: int) -> str:
        f = rm[k % len(rm)]
        r = resolve_intent(queue[k], f) if k < len(queue) else None
        return r or next(iter(f["routes"]))
    return route


def _mode_request(d, mode: str):
    """The car's mode-request source (deploy.mode_request) for the run's `mode` (what a request engages),
    and its start (deploy.start_mode)."""
    start = str(d.get("start_mode", "manual"))
    if start not in ("manual", "recording"):
        raise ConfigError(f"deploy.start_mode must be manual or recording (autonomous needs an explicit request: "
                          f"deploy.mode_request), got {start!r}")
    if start == "recording" and mode != "recording":
        raise ConfigError(f"deploy.start_mode: recording needs mode=recording, got mode={mode}")
    r = d.get("mode_request") or {}
    source = str(r.get("source", "switch"))
    if start == "recording":
        return FixedRequest("recording")
    if mode == "manual" or source == "none":
        return None
    if source == "switch":
        return SwitchRequest(mode, int(r.get("engage_above_us", 1700)), int(r.get("release_below_us", 1300)))
    if source == "key":
        print(f"mode requests from the keyboard: e + Enter engages {mode}, m + Enter goes back to manual")
        return KeyRequest(mode)
    raise ConfigError(f"deploy.mode_request.source must be switch, key or none, got {source!r}")


INTENT_CHANNEL_KEYS = {"left_below_us": 1300, "right_above_us": 1700}


def _intent_channel(d) -> dict | None:
    """The transmitter's intent channel settings (deploy.intent_channel: {left_below_us, right_above_us},
    null: no intent channel), checked: whole pulse widths in 800..2200 us, left below right (`IntentSwitch`)."""
    c = d.get("intent_channel")
    if c is None:
        return None
    if not isinstance(c, (dict, DictConfig)):
        raise ConfigError(f"deploy.intent_channel: must be {{left_below_us, right_above_us}} or null, got {c!r}")
    unknown = sorted(set(c) - set(INTENT_CHANNEL_KEYS))
    if unknown:
        raise ConfigError(f"deploy.intent_channel: unknown key {unknown[0]!r} (the keys: "
                          f"{', '.join(INTENT_CHANNEL_KEYS)})")
    out = {}
    for key, default in INTENT_CHANNEL_KEYS.items():
        v = c.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or not 800 <= v <= 2200:
            raise ConfigError(f"deploy.intent_channel: {key} must be a pulse width in whole us, 800..2200, got {v!r}")
        out[key] = v
    IntentSwitch(None, **out)  # the same check as at the run: left below right
    return out


def build_car(cfg: DictConfig, monitor: Monitor | None = None):
    """The car's loop: ZED camera, the board's receiver and actuator (returns the loop). The car starts in
    manual; the mode changes only on a request (deploy.mode_request) that the board acknowledges."""

    d = cfg.deploy
    try:
        cal = PwmCalibration.from_mapping(d.calibration)
    except (KeyError, TypeError, ValueError):
        raise ConfigError("deploy.calibration must be {left_us, center_us, right_us}") from None
    commands = CommandMap(cal, float(d.throttle_pwm.neutral_us), float(d.throttle_pwm.full_us))
    rate_hz = float(d.rate_hz)
    a = d.arduino
    max_age = float(a.get("max_age_ms", 100)) / 1e3
    if not rate_hz > 0:
        raise ConfigError(f"deploy.rate_hz must be positive, got {d.rate_hz}")
    if not max_age > 1.0 / rate_hz:  # a reading is up to one loop period old by the time it is read
        raise ConfigError(f"deploy.arduino.max_age_ms ({max_age * 1e3:g}) must exceed the loop period "
                          f"(1000 / deploy.rate_hz = {1e3 / rate_hz:.0f} ms)")
    max_frame_age = float(d.camera.get("max_frame_age_ms", 150)) / 1e3
    if not max_frame_age > 0:
        raise ConfigError(f"deploy.camera.max_frame_age_ms must be positive, got {max_frame_age * 1e3:g}")
    request = _mode_request(d, str(cfg.mode))
    channel = _intent_channel(d)  # checked before the camera and the board are opened
    if monitor is not None:  # the page's buttons are one more request source; the board acknowledges as ever
        request = LatestRequest(request, monitor.request)
    board_id = a.get("board_id")
    dev = d.camera.device
    cam = ZedCamera(int(dev) if str(dev).isdigit() else str(dev), int(d.camera.width), int(d.camera.height),
                    float(d.camera.frame_rate), max_failed_reads=int(d.camera.get("max_failed_reads", 5)))
    try:
        link = BoardLink(str(a.port), commands, baudrate=int(a.baudrate), max_age=max_age, request=request,
                         board_id=None if board_id is None else int(board_id),
                         handshake_timeout=float(a.get("handshake_s", 3.0)), stall_ms=float(a.get("stall_ms", 100)),
                         max_frame_age=max_frame_age)
    except BaseException:
        cam.shutdown()
        raise
    print(f"board: firmware {link.firmware}, protocol {link.info.version}, board id {link.info.board_id}, "
          f"mode {link.board_mode}")
    try:
        return _car_loop(cfg, cam, link, cal, commands, rate_hz, monitor,
                         keys=request if isinstance(request, KeyRequest) else None, channel=channel)
    except BaseException:  # a bad pilot or output folder: nothing ran, leave the board in manual
        link.shutdown()
        cam.shutdown()
        raise


def car_track(d) -> Track:
    """The car's track (``deploy.track``: a bundled name or a track file describing the real cones), in
    ``deploy.direction``: where intents need its forks."""
    try:
        return Track.load(str(d.track)).oriented(str(d.direction))
    except ConfigError as e:
        raise ConfigError(f"deploy.track: intents need the real track as a track file with its forks "
                          f"(docs/tracks.md#forks): {e.message}") from None


def _car_loop(cfg: DictConfig, cam: ZedCamera, link: BoardLink, cal: PwmCalibration, commands: CommandMap,
              rate_hz: float, monitor: Monitor | None = None, keys: KeyRequest | None = None,
              channel: dict | None = None):
    d = cfg.deploy
    pilot = None
    extra = []
    if cfg.mode == "autonomous":
        pilot = load_pilot(cfg.pilot, classifier=str(cfg.classifier), throttle=float(cfg.pilot_throttle),
                           eager=bool(cfg.get("eager", True)), smoothing=cfg.get("smoothing"),
                           handover=cfg.get("handover"), task_filter=cfg.get("task_filter"),
                           threads=int(cfg.get("threads", 1)),
                           providers=cfg.get("providers"), warm=cfg.get("warm"), servants=cfg.get("servants"),
                           fuse=bool(cfg.get("fuse", True)))
        intents, destination = cfg.get("intents"), cfg.get("destination")
        intents = list(intents) if isinstance(intents, ListConfig) else intents
        engine, track = None, None
        if intents is not None or destination is not None:  # the real track's file: its forks, as the car drives
            track = car_track(d)
            engine = intent_engine(cfg, pilot, track, intents, destination, monitor)
        elif monitor is not None or keys is not None or channel is not None:
            # intents may come from the page, the keyboard or the transmitter's intent channel
            try:
                track = car_track(d)
            except ConfigError:
                track = None
            if track is not None and track.forks:
                engine = intent_engine(cfg, pilot, track, [], None, monitor, live=True)
        if engine is not None and keys is not None:
            keys.on_intent = engine.push
            print("intents from the keyboard: i <route> + Enter (i left, i right, or a route name) for the next fork")
        if engine is not None and channel is not None and track.forks:
            # after the receiver part: it reads the STATUS that part took; an intent counts from the next tick
            extra.append(IntentSwitch(engine.push, **channel, link=link))
            print(f"intents from the transmitter: the intent channel (D3) at or below {channel['left_below_us']} us "
                  f"queues left, at or above {channel['right_above_us']} us right, for the next fork")
    recorder = None
    if cfg.mode == "recording":
        out = Path(str(cfg.out_dir)) / f"car_{_stamp()}.h5"
        recorder = LapRecorderPart(lambda lap: out, direction=str(d.direction), track=str(d.track), vehicle=str(d.name),
                                   camera="zed", calibration=cal, keep_partial_lap=True)
    if float(cfg.max_seconds) > 0:
        extra.append(_StopAfter(float(cfg.max_seconds)))
    part = monitor.mode_part(("manual", str(cfg.mode))) if monitor is not None else None
    extra += [part] if part is not None else []
    # the loop starts in the board's mode (manual after the handshake); `cfg.mode` is what a request engages
    loop = build_vehicle(cam, link, mode=link.board_mode, pilot=pilot, user=link.receiver(), recorder=recorder,
                         extra=extra, rate_hz=rate_hz, commands=commands)
    if part is not None:
        part.profiler = loop.profiler
    return loop, None, recorder


def run_loop(cfg: DictConfig, loop, world=None, recorder=None) -> None:
    """Run the loop and report: loops, why it stopped, the faults it rode through, the files written, the
    timing. A `DriveFault` (a lost camera, a dead serial port) is raised again after the report (the loop
    has shut down, neutral sent where the port took it), so it ends in one error line and exit 2."""
    t0 = time.perf_counter()
    fault = None
    try:
        loop.run()
    except KeyboardInterrupt:
        print("stopped (Ctrl-C)")
    except DriveFault as e:
        fault = e
    wall = time.perf_counter() - t0
    n = loop.profiler.stats().get("loop", {}).get("calls", 0)
    print(f"{cfg.platform} {cfg.mode}: {n} loops in {wall:.1f} s ({n / max(wall, 1e-9):.0f} loops/s)")
    if loop.stop_reason:
        print(f"stopped: {loop.stop_reason}")
    if loop.faults:
        print("faults: " + ", ".join(f"{k} {v}" for k, v in sorted(loop.faults.items())))
    if world is not None:
        print(f"laps {max(world.lap, 0)}, cones moved {world.cones_moved}, off-track events {world.off_track_events}")
        if world.passages:
            print("fork passages (taken route): " + ", ".join(f"{p.fork} {p.route} (lap {p.lap})" for p in world.passages))
    if recorder is not None:
        for p in recorder.written:
            print(f"wrote {p}")
    if cfg.profile:
        print(loop.profiler.report())
    if fault is not None:
        raise fault


class _StopAfter:
    name = "timer"

    def __init__(self, seconds: float):
        self.seconds, self.t0 = seconds, None

    def run(self, record: dict) -> None:
        now = time.monotonic()
        self.t0 = now if self.t0 is None else self.t0
        if now - self.t0 >= self.seconds:
            record["stop"] = True


def _interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")


def stop_on_signals() -> None:
    """Ctrl-C (SIGINT) and ``kill`` (SIGTERM) end the run through the loop's shutdown (neutral, then
    manual), always: a process started in the background by a non-interactive shell (nohup, ``&``, a
    service manager) inherits SIGINT ignored, and SIGTERM's default ends it without any shutdown."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, _interrupt)


@hydra_app("drive")
def main(cfg: DictConfig) -> None:
    stop_on_signals()
    if cfg.platform not in ("sim", "car"):
        raise ConfigError(f"platform must be sim or car, got {cfg.platform!r}")
    if cfg.mode not in ("manual", "recording", "autonomous"):
        raise ConfigError(f"mode: must be manual, recording or autonomous, got {cfg.mode!r}")
    if cfg.mode == "recording":
        output_folder("out_dir", cfg.out_dir)
    if cfg.platform == "sim" and int(cfg.sim.laps) <= 0 and float(cfg.max_seconds) <= 0:
        print("running until Ctrl-C (sim.laps=0, max_seconds=0)")
    mon = monitor_settings(cfg)  # the live page (docs/view.md#the-live-monitor): its own thread, never waited on
    monitor = Monitor(mon["host"], mon["port"]).start() if mon is not None else None
    try:
        if monitor is not None:
            monitor.announce()
        loop, world, recorder = (build_sim if cfg.platform == "sim" else build_car)(cfg, monitor)
        run_loop(cfg, loop, world, recorder)
    finally:
        if monitor is not None:
            monitor.shutdown()


if __name__ == "__main__":
    main()

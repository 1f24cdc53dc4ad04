"""`python -m hmt_core.drive`: the drive loop on the simulator or the car (conf/drive.yaml).

    python -m hmt_core.drive                                    # the expert drives one lap on the simulator
    python -m hmt_core.drive pilot=runs/demo/checkpoints sim.laps=3
    python -m hmt_core.drive mode=recording sim.laps=2          # log laps (the expert drives)
    python -m hmt_core.drive platform=car mode=recording        # the human drives, the ZED + Arduino log
    python -m hmt_core.drive platform=car pilot=runs/demo/checkpoints
"""
from __future__ import annotations

import time
from pathlib import Path

from omegaconf import DictConfig

from hmt_core.config import hydra_app
from hmt_core.data.calibration import PwmCalibration
from hmt_core.drive.hardware import ArduinoSerial, ZedCamera
from hmt_core.drive.parts import CommandMap, LapRecorderPart
from hmt_core.drive.pilots import load_pilot
from hmt_core.drive.simulator import SimActuator, SimCamera
from hmt_core.drive.vehicle import build_vehicle
from hmt_core.errors import ConfigError
from hmt_core.sim.expert import ExpertPilot
from hmt_core.sim.setup import SimSetup


def _stamp() -> str:
    return time.strftime("%Y%m%d-%H%M%S")


def build_sim(cfg: DictConfig):
    """The simulator's loop for `cfg` (returns the loop and the world)."""

    s = cfg.sim
    setup = SimSetup.create(str(s.track), str(s.vehicle), str(s.camera), seed=int(s.seed), randomize=bool(s.randomize))
    direction = str(s.direction)
    run = setup.run(direction)
    rate = float(s.frame_rate or setup.camera.frame_rate)
    laps, max_s = int(s.laps), float(cfg.max_seconds)

    def stop(w):
        return (laps > 0 and w.lap >= laps) or (max_s > 0 and w.time >= max_s)


    user = ExpertPilot(run.expert)
    pilot = None
    if cfg.mode == "autonomous":
        pilot = load_pilot(cfg.pilot, classifier=str(cfg.classifier), throttle=float(cfg.pilot_throttle),
                           track=setup.track, vehicle=setup.vehicle, seed=int(s.seed), smoothing=cfg.get("smoothing"),
                           handover=cfg.get("handover"))
    recorder = None
    if cfg.mode == "recording":
        out = Path(str(cfg.out_dir))
        stamp = _stamp()
        recorder = LapRecorderPart(
            lambda lap: out / f"drive_{setup.track.name}_{direction}_{stamp}_lap{lap:02d}.h5" if lap >= 0 else None,
            direction=direction, track=setup.track.name, vehicle=setup.vehicle.name, camera=setup.camera.name,
            calibration=setup.vehicle.calibration)
    loop = build_vehicle(SimCamera(run.world, run.renderer, frame_rate=rate), SimActuator(run.world, stop_when=stop),
                         mode=str(cfg.mode), pilot=pilot, user=user, recorder=recorder,
                         commands=CommandMap.of(setup.vehicle))
    return loop, run.world, recorder


def build_car(cfg: DictConfig):
    """The car's loop: ZED camera, Arduino receiver and actuator (returns the loop)."""

    d = cfg.deploy
    try:
        cal = PwmCalibration.from_mapping(d.calibration)
    except (KeyError, TypeError, ValueError):
        raise ConfigError("deploy.calibration must be {left_us, center_us, right_us}") from None
    commands = CommandMap(cal, float(d.throttle_pwm.neutral_us), float(d.throttle_pwm.full_us))
    dev = d.camera.device
    cam = ZedCamera(int(dev) if str(dev).isdigit() else str(dev), int(d.camera.width), int(d.camera.height),
                    float(d.camera.frame_rate))
    link = ArduinoSerial(str(d.arduino.port), commands, baudrate=int(d.arduino.baudrate))
    pilot = None
    if cfg.mode == "autonomous":
        pilot = load_pilot(cfg.pilot, classifier=str(cfg.classifier), throttle=float(cfg.pilot_throttle),
                           eager=bool(cfg.get("eager", True)), smoothing=cfg.get("smoothing"),
                           handover=cfg.get("handover"))
    recorder = None
    if cfg.mode == "recording":
        out = Path(str(cfg.out_dir)) / f"car_{_stamp()}.h5"
        recorder = LapRecorderPart(lambda lap: out, direction=str(d.direction), track=str(d.track), vehicle=str(d.name),
                                   camera="zed", calibration=cal, keep_partial_lap=True)
    extra = []
    if float(cfg.max_seconds) > 0:
        extra.append(_StopAfter(float(cfg.max_seconds)))
    loop = build_vehicle(cam, link, mode=str(cfg.mode), pilot=pilot, user=link.receiver(), recorder=recorder,
                         extra=extra, rate_hz=float(d.rate_hz), commands=commands)
    return loop, None, recorder


class _StopAfter:
    name = "timer"

    def __init__(self, seconds: float):
        self.seconds, self.t0 = seconds, None

    def run(self, record: dict) -> None:
        now = time.monotonic()
        self.t0 = now if self.t0 is None else self.t0
        if now - self.t0 >= self.seconds:
            record["stop"] = True


@hydra_app("drive")
def main(cfg: DictConfig) -> None:
    if cfg.platform not in ("sim", "car"):
        raise ConfigError(f"platform must be sim or car, got {cfg.platform!r}")
    if cfg.platform == "sim" and int(cfg.sim.laps) <= 0 and float(cfg.max_seconds) <= 0:
        print("running until Ctrl-C (sim.laps=0, max_seconds=0)")
    loop, world, recorder = (build_sim if cfg.platform == "sim" else build_car)(cfg)
    t0 = time.perf_counter()
    try:
        loop.run()
    except KeyboardInterrupt:
        print("stopped")
    wall = time.perf_counter() - t0
    n = loop.profiler.stats().get("loop", {}).get("calls", 0)
    print(f"{cfg.platform} {cfg.mode}: {n} loops in {wall:.1f} s ({n / max(wall, 1e-9):.0f} loops/s)")
    if world is not None:
        print(f"laps {max(world.lap, 0)}, cones moved {world.cones_moved}, off-track events {world.off_track_events}")
    if recorder is not None:
        for p in recorder.written:
            print(f"wrote {p}")
    if cfg.profile:
        print(loop.profiler.report())


if __name__ == "__main__":
    main()

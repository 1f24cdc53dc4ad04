"""Everything one simulated run needs, built from names or paths: track, car, camera, world, renderer, expert.

`SimSetup.create(track, vehicle, camera, seed, randomize)` loads and checks the configs once;
`setup.run(direction)` gives a fresh `SimRun` (world with the car on a short run-up before the start
line, at the speed of the zone there, a renderer, an expert) for one direction of travel.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hmt_core.data.preprocess import stereo_to_input
from hmt_core.tasks import get_tasks

from .camera import CameraModel, StereoRenderer
from .expert import Expert, ExpertParams
from .track import Track
from .vehicle import VehicleModel
from .world import Slip, World, check_drivable

RUN_UP = 1.0  # m driven before the start line, so every lap starts at speed


@dataclass
class SimRun:
    track: Track  # oriented for this run's direction
    world: World
    renderer: StereoRenderer
    expert: Expert

    @property
    def direction(self) -> str:
        return self.track.direction

    def expert_frames(self, n: int, frame_rate: float = 15.0) -> tuple[np.ndarray, np.ndarray]:
        """The expert drives this run for `n` frames: (network inputs (n, 6, h, w) uint8, the zone ahead at
        each frame). Deterministic per setup seed; what parity checks and benchmarks feed a pilot."""
        dt = 1.0 / float(frame_rate)
        frames, zones = [], []
        w = self.world
        for i in range(int(n)):
            tel = w.telemetry()
            left, right = self.renderer.render(w.state, w.cones, key=i, episode=max(tel["lap"], 0))
            frames.append(stereo_to_input(left, right))
            zones.append(tel["zone_ahead"])
            steering, throttle = self.expert.command(tel["x"], tel["y"], tel["heading"], tel["speed"], tel["s"],
                                                     time=tel["time"])
            w.step(steering, throttle, dt)
        return np.stack(frames), np.asarray(zones, dtype=np.int64)


@dataclass
class SimSetup:
    track: Track
    vehicle: VehicleModel
    camera: CameraModel
    tasks: object
    seed: int = 0
    randomize: bool = False
    expert_params: ExpertParams | None = None

    @classmethod
    def create(cls, track="five_zone", vehicle="xmaxx", camera="zed", seed: int = 0, randomize: bool = False,
               tasks=None, expert_params: ExpertParams | None = None) -> SimSetup:
        if tasks is None:

            tasks = get_tasks()
        t = track if isinstance(track, Track) else Track.load(track, tasks=tasks)
        v = vehicle if isinstance(vehicle, VehicleModel) else VehicleModel.load(vehicle)
        c = camera if isinstance(camera, CameraModel) else CameraModel.load(camera)
        check_drivable(t, v)
        return cls(t, v, c, tasks, int(seed), bool(randomize), expert_params)

    def direction_seed(self, direction: str) -> int:
        return self.seed * 2 + (0 if direction == "cw" else 1)

    def run(self, direction: str, run_up: float = RUN_UP, expert_noise: bool = True, slip: bool = False,
            routes=None, follow_plan: bool = False) -> SimRun:
        """One direction's world, renderer and expert. `slip=True` (recording) disturbs the car with
        `Slip` episodes instead of having the expert drift on purpose, so recorded steering is always
        the expert's correction at the pose the camera sees. `routes`: the expert's route at each fork
        (`Expert`; a track without forks ignores it). `follow_plan=True` (the expert drives: recording): at a
        fork the world is on the route the expert chose (`World.route_plan`), so the recorded zones and option
        sets are that route's from the split on."""
        t = self.track.oriented(direction)
        seed = self.direction_seed(direction)
        expert = Expert(t, self.vehicle, self.tasks, seed=seed, noise=expert_noise,
                        drift=expert_noise and not slip, params=self.expert_params, routes=routes)
        speed = self.vehicle.target_speed(expert.throttle_at(-run_up, 0.0))
        world = World.at(t, self.vehicle, s=-run_up, speed=speed)
        if slip:
            world.slip = Slip(seed)
        if follow_plan and routes is not None and t.forks:
            world.route_plan = expert.planned_route
        renderer = StereoRenderer(self.camera, t, seed=seed, randomize=self.randomize)
        return SimRun(t, world, renderer, expert)

    def expected_lap_seconds(self) -> float:
        """Lap time at the zones' throttles (no braking), for progress bars and time limits."""
        lut = {t.id: max(float(t.throttle), 0.05) for t in self.tasks}
        return sum(m / (lut.get(z, 0.3) * self.vehicle.max_speed) for z, m in self.track.zone_lengths().items())

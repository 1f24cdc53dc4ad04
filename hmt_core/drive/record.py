"""Recording laps on the simulator: the drive loop in recording mode with the expert as the driver.

`record_laps(out_dir, laps_per_direction, ...)` drives N laps clockwise and N counter-clockwise and
writes one hmt-lap file per lap (ground-truth zones: the zone of the car's arc position at each
frame). Files are named ``<track>_<direction>_seed<seed>[r]_lap<NN>.h5`` (``r``: domain
randomization on). A lap whose file exists is not recorded again (reruns reuse data; nothing is ever
overwritten); the simulation is deterministic, so the laps around it are the same as in a full run.

``driver=<a Pilot>`` records the laps a trained network drives instead (DAgger's data, `Takeover`): the
network steers and sets the throttle, the expert takes the wheel whenever the car is more than
``takeover`` of the free half lane off the centreline and gives it back within ``giveback``. Every frame
keeps, as every recording does, the noise-free expert's steering at the pose it shows
(``expert_steering``): on these laps the label of the poses the network itself drives into, which
the expert's own laps never show it (a tight turn entered wide). The recorded ``steering`` is the
command that drove the frame, the network's or the expert's.
"""
from __future__ import annotations

import time
from pathlib import Path

from hmt_core.errors import ConfigError, HmtError
from hmt_core.interfaces import Decision, Pilot
from hmt_core.sim.camera import check_frame_rate
from hmt_core.sim.expert import Expert, ExpertPilot
from hmt_core.sim.setup import SimSetup
from hmt_core.sim.track import track_has_forks
from hmt_core.tasks import DIRECTIONS

from .parts import CommandMap, LapRecorderPart
from .simulator import SimActuator, SimCamera
from .vehicle import build_vehicle


def lap_file_name(track: str, direction: str, seed: int, randomize: bool, lap: int) -> str:
    return f"{track}_{direction}_seed{seed}{'r' if randomize else ''}_lap{lap:02d}.h5"


class Takeover(Pilot):
    """A trained `driver` drives, the `expert` (an `ExpertPilot`) takes over off the line: when the car is
    more than ``takeover x free`` metres off the centreline (``free``: from the car's side to the cone row,
    with the car centred) the expert drives until it is back within ``giveback x free``. Both step on every
    frame, so the driver's history and the expert's noise run on whoever drives. ``frames`` /
    ``expert_frames`` / ``takeovers`` count what happened."""

    def __init__(self, driver: Pilot, expert: Pilot, free: float, takeover: float = 0.5, giveback: float = 0.2):
        if not 0.0 < float(giveback) < float(takeover) <= 1.0:
            raise ConfigError(f"takeover, giveback: need 0 < giveback < takeover <= 1 (fractions of the free half "
                              f"lane), got {takeover!r}, {giveback!r}")
        self.driver, self.expert = driver, expert
        self.limit, self.back = float(takeover) * free, float(giveback) * free
        self.expert_driving = False
        self.frames = self.expert_frames = self.takeovers = 0

    def reset(self) -> None:
        self.driver.reset()
        self.expert.reset()
        self.expert_driving = False

    def step(self, frame, **telemetry) -> Decision:
        mine = self.driver.step(frame, **telemetry)
        theirs = self.expert.step(frame, **telemetry)
        off = abs(float(telemetry["offset"]))
        if not self.expert_driving and off > self.limit:
            self.expert_driving = True
            self.takeovers += 1
        elif self.expert_driving and off < self.back:
            self.expert_driving = False
        self.frames += 1
        self.expert_frames += self.expert_driving
        return theirs if self.expert_driving else mine


class _Progress:
    """Drive-loop part: a tqdm bar over recorded frames, with lap and cone counts."""

    name = "progress"

    def __init__(self, bar, world, recorder):
        self.bar, self.world, self.recorder = bar, world, recorder
        self.seen = 0

    def run(self, record: dict) -> None:
        n = self.recorder.frames
        if n != self.seen:
            self.bar.update(n - self.seen)
            self.seen = n
            if n % 25 == 0:
                self.bar.set_postfix(lap=max(self.world.lap, 0), cones=self.world.cones_moved, refresh=False)


# Bumped whenever what the simulator records changes (v2: Slip disturbances instead of expert drift,
# quieter hands; v3: zone labels 0.5 m ahead of the car; v4: the expert's look-ahead no longer grows with
# speed, so its steering is a function of the pose the camera sees; v5: at a fork, the zones and option sets
# are those of the route the expert drives from the split on, where v4 named the nearer centreline's, the
# route of the passage before, for the first metre; v6: the bundled fork track's start line moved half a lap
# from the fork, a bundled track's laps being filed by this version where a track file's are by its contents;
# v7: every frame keeps the noise-free expert's steering at its pose, `expert_steering`, hmt-lap version 3),
# so cached datasets of an older simulator are not reused for training. v5 and v6 changed nothing on a track
# without forks: its laps kept v4's (`sim_data_version`) until v7, which changes both.
SIM_DATA_VERSION = 7
FORKLESS_DATA_VERSION = 7


def sim_data_version(track) -> int:
    """The data version a track's recorded laps are filed under (a bundled name or a track file)."""
    return SIM_DATA_VERSION if track_has_forks(track) else FORKLESS_DATA_VERSION


def alternate_routes(track, offset: int = 0):
    """The expert's route plan that takes each fork's routes in turn (`Expert`'s callable form):
    passage k at a fork of routes r_0..r_m-1 takes r_((k + offset) mod m)."""
    names = {f.name: list(f.routes) for f in track.forks}

    def choose(fork: str, k: int) -> str:
        return names[fork][(k + offset) % len(names[fork])]

    return choose


def record_laps(out_dir, laps_per_direction: int = 2, track="five_zone", seed: int = 0, frame_rate: float | None = None,
                randomize: bool = False, directions=DIRECTIONS, vehicle="xmaxx", camera="zed",
                progress: bool = True, tasks=None, report: dict | None = None, routes="alternate",
                driver: Pilot | None = None, takeover: float = 0.5, giveback: float = 0.2) -> list[Path]:
    """Record `laps_per_direction` laps each way; returns every lap file (cw laps, then ccw), existing or new.

    `report`, if given, is filled with what happened: frames and wall time per direction, frames per
    second, cones moved and off-track events while recording, the drive loop's per-part timing.
    `routes`: on a track with forks, the expert's route at each fork passage (`Expert`), or ``alternate``
    (the default): each fork's routes in turn, passage after passage, the second direction starting one
    route on, so that every route is in the training, validation and test laps of both directions alike;
    a track without forks ignores it.
    `driver`: a trained `Pilot` drives, the expert taking over off the line (`Takeover`, with `takeover` and
    `giveback`); the report then says per direction how many frames the expert drove and how often it took over."""
    from tqdm import tqdm


    out = Path(out_dir)
    setup = SimSetup.create(track, vehicle, camera, seed=seed, randomize=randomize, tasks=tasks)
    rate = float(setup.camera.frame_rate) if frame_rate is None else check_frame_rate(frame_rate)
    n = int(laps_per_direction)
    name = setup.track.name
    all_paths: list[Path] = []
    rep = report if report is not None else {}
    rep.update({"track": name, "frame_rate": rate, "directions": {}, "frames": 0, "seconds": 0.0})
    lap_s = setup.expected_lap_seconds()
    for d_index, direction in enumerate(directions):
        paths = [out / lap_file_name(name, direction, seed, randomize, k) for k in range(n)]
        all_paths += paths
        missing = {k for k, p in enumerate(paths) if not p.exists()}
        if not missing:
            rep["directions"][direction] = {"recorded": 0, "reused": n}
            continue
        last = max(missing)
        run = setup.run(direction, slip=True, routes=alternate_routes(setup.track, d_index)
                        if routes == "alternate" else routes, follow_plan=True)
        world = run.world

        def wanted(lap: int, missing=missing, last=last) -> bool:
            return 0 <= lap <= last and lap in missing

        # a network driver sees every frame (its history), the expert needs none: laps not recorded are not rendered
        cam = SimCamera(world, run.renderer, frame_rate=rate,
                        skip_render=None if driver is not None else lambda tel: not wanted(tel["lap"]),
                        network_input=driver is not None,
                        reference=Expert(run.track, setup.vehicle, setup.tasks, noise=False, drift=False))
        user = ExpertPilot(run.expert)
        if driver is not None:
            free = setup.track.lane_width / 2 - setup.track.cone_radius - setup.vehicle.width / 2
            user = Takeover(driver, user, free, takeover, giveback)
            user.reset()
        recorder = LapRecorderPart(lambda lap, paths=paths: paths[lap] if wanted(lap) else None,
                                   direction=direction, track=name, vehicle=setup.vehicle.name,
                                   camera=setup.camera.name, calibration=setup.vehicle.calibration)
        limit = (last + 1) * lap_s * 4 + 10
        act = SimActuator(world, stop_when=lambda w, last=last, limit=limit: w.lap > last or w.time > limit)
        total = int(len(missing) * lap_s * rate)
        bar = tqdm(total=total, unit="frame", desc=f"{name} {direction}", disable=not progress, leave=True)
        loop = build_vehicle(cam, act, mode="recording", user=user, recorder=recorder,
                             extra=[_Progress(bar, world, recorder)], commands=CommandMap.of(setup.vehicle))
        t0 = time.perf_counter()
        try:
            loop.run()
        finally:
            bar.close()
        wall = time.perf_counter() - t0
        if world.lap <= last:
            raise HmtError(f"the expert did not finish lap {world.lap} {direction} on this track within "
                           f"{limit:.0f} simulated seconds", path=setup.track.source)
        rep["directions"][direction] = {"recorded": len(missing), "reused": n - len(missing), "frames": recorder.frames,
                                        "seconds": wall, "frames_per_s": recorder.frames / max(wall, 1e-9),
                                        "cones_moved": world.cones_moved, "off_track_events": world.off_track_events,
                                        "profile": loop.profiler.stats()}
        if driver is not None:
            rep["directions"][direction].update(expert_frames=user.expert_frames, driven_frames=user.frames,
                                                takeovers=user.takeovers)
        rep["frames"] += recorder.frames
        rep["seconds"] += wall
        rep.setdefault("profile_report", {})[direction] = loop.profiler.report(f"drive loop, recording {direction} (ms)")
    rep["frames_per_s"] = rep["frames"] / rep["seconds"] if rep["seconds"] else 0.0
    return all_paths

"""One simulated run: the car on a track, cones that move when touched, off-track events, lap counting.

`World.step(steering, throttle, dt)` advances the car (in sub-steps of at most ``max_substep``
seconds) and after every sub-step:

- **cones**: a cone is *moved* the first time the car's rectangular footprint touches its base circle;
  it is then pushed out of the footprint (and stays where it was pushed, so later frames show it
  displaced); `cones_moved` counts distinct cones, `events` logs each first touch;
- **off track**: the car is off track while its rear axle midpoint is beyond the lane's edge
  (|lateral offset| > lane_width / 2); each entry into that state is one off-track event;
- **clearance**: `closest` is the smallest gap seen so far between the footprint and a cone base;
- **progress**: arc length along the driving direction, unwrapped; ``lap`` = completed laps since
  the start line (negative during a run-up that starts before the line).

`telemetry()` is the privileged truth the simulator puts in the drive loop's record (pose, speed, s,
lateral offset, zone, lap, cones moved, off-track); a real car has none of it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from hmt_core.errors import ConfigError

from .camera import FRAME_RATE_RANGE
from .track import Track
from .vehicle import CarState, VehicleModel


@dataclass
class ConeEvent:
    cone: int
    time: float
    lap: int
    s: float
    zone: int


LABEL_LOOKAHEAD = 0.5  # m: a recorded frame's zone is the zone this far ahead of the car
OPTION_LOOKAHEAD = 3.0  # m: a recorded frame's option set holds the tasks of every route the car can take this far ahead
SWITCH_MARGIN = 0.05  # m: inside a fork the car is on the route whose centreline is nearest, by at least this
COMMIT_MARGIN = 1.0  # m past a route's parting point (`Track.parting`) after which the car's route is fixed until the rejoin


@dataclass
class ForkPassage:
    """One drive through a fork: which route the car took (the route it was on when it left the fork)."""

    fork: str
    lap: int
    route: str
    time: float


class Slip:
    """A seeded disturbance of the car itself (wheel slip on the floor, a bump): now and then (Poisson,
    `rate` per second) the wheels steer `amp` steering units off what the driver commands, ramping in
    over `ramp` s, held `hold` s, released over `ramp` s. The driver does not command it and the receiver
    does not see it, so the recorded steering stays the driver's correction: the car is pushed
    off-centre and the log holds how a driver brings it back (the recovery data a network needs),
    with labels that are a function of what the camera sees."""

    def __init__(self, seed: int, rate: float = 1 / 6.0, amp: tuple[float, float] = (12.0, 25.0),
                 ramp: float = 0.6, hold: float = 0.8, refractory: float = 2.0):
        self.rng = np.random.default_rng([int(seed), 4242])
        self.rate, self.amp, self.ramp, self.hold, self.refractory = rate, amp, ramp, hold, refractory
        self.t = None  # time into the current episode (None: idle)
        self.cool = refractory
        self.target = 0.0

    def advance(self, dt: float) -> float:
        """Steering units added to the wheels over the next `dt` seconds."""
        if self.t is None:
            self.cool -= dt
            if self.cool <= 0 and self.rng.random() < self.rate * dt:
                self.t, self.target = 0.0, float(self.rng.uniform(*self.amp)) * (1 if self.rng.random() < 0.5 else -1)
            return 0.0
        self.t += dt
        r, h = self.ramp, self.hold
        if self.t >= 2 * r + h:
            self.t, self.cool = None, self.refractory
            return 0.0
        k = min(1.0, self.t / r, max(0.0, (2 * r + h - self.t) / r))
        return self.target * k


@dataclass
class World:
    track: Track
    vehicle: VehicleModel
    state: CarState = field(default_factory=CarState)
    max_substep: float = 0.02
    time: float = 0.0
    progress: float = 0.0  # unwrapped arc length driven since the start line (m)
    slip: Slip | None = None  # a disturbance of the car (recording: see Slip); None in closed-loop runs
    # fork name -> the route the driver has chosen there (None: not chosen), when the driver's plan is known
    # (the expert recording laps): the world then takes that route from `LABEL_LOOKAHEAD` before the split
    # on, so the recorded zones and option sets are those of the route driven; None (a network driving):
    # the nearest centreline decides (`_route`)
    route_plan: Callable[[str], str | None] | None = None

    def __post_init__(self):
        self.cones = self.track.cones.copy()
        self.moved = np.zeros(len(self.cones), bool)
        self.events: list[ConeEvent] = []
        self.off_track = False
        self.off_track_events = 0
        self.off_track_log: list[tuple[float, int, float]] = []  # (time, lap, s)
        self.closest = math.inf  # smallest gap seen between the footprint and a cone base (m)
        self.s, self.offset = self.track.project(self.state.x, self.state.y)
        self.passages: list[ForkPassage] = []
        self._inside: str | None = None  # the fork the car is in (between its split and its rejoin)

    # --- set-up --------------------------------------------------------------------------------
    @classmethod
    def at(cls, track: Track, vehicle: VehicleModel, s: float = 0.0, offset: float = 0.0, speed: float = 0.0,
           heading_error: float = 0.0) -> World:
        """A world with the car on the centreline at arc length `s` (may be negative: a run-up before the
        start line), `offset` to the left, at `speed`, pointing along the track (+ `heading_error`)."""
        x, y, h = (float(v) for v in track.pose_at(s))
        x, y = x - offset * math.sin(h), y + offset * math.cos(h)
        w = cls(track, vehicle, CarState(x, y, h + heading_error, speed))
        w.progress = float(s)
        w.s = float(s) % track.length
        return w

    @property
    def lap(self) -> int:
        return math.floor(self.progress / self.track.length)

    @property
    def lap_fraction(self) -> float:
        return self.progress / self.track.length - self.lap

    @property
    def cones_moved(self) -> int:
        return int(self.moved.sum())

    @property
    def zone(self) -> int:
        return self.track.zone_at(self.s)

    @property
    def zone_ahead(self) -> int:
        """The zone at `LABEL_LOOKAHEAD` metres ahead of the car: the driving task the camera is looking
        at and the driver is reacting to (the ground-truth label the simulator records)."""
        return self.track.zone_at(self.s + LABEL_LOOKAHEAD)

    # --- simulation ----------------------------------------------------------------------------
    def step(self, steering: float, throttle: float, dt: float) -> None:
        """Advance by `dt` seconds: one frame period, 1 / frame_rate with the frame rate finite and within
        `FRAME_RATE_RANGE` (anything else is one ConfigError line naming the frame rate, before the car
        moves: a negative period would run the clock backwards, a huge one hang in sub-steps)."""
        lo, hi = FRAME_RATE_RANGE
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0
                and lo * (1 - 1e-9) <= 1.0 / dt <= hi * (1 + 1e-9)):
            rate = 1.0 / dt if isinstance(dt, (int, float)) and dt else math.inf
            raise ConfigError(f"frame_rate {rate:g} Hz (a frame period of {dt!r} s): the simulator runs at a "
                              f"finite frame rate between {lo:g} and {hi:g} Hz")
        n = max(1, math.ceil(dt / self.max_substep - 1e-9))
        h = dt / n
        for _ in range(n):
            wheels = steering if self.slip is None else float(np.clip(steering + self.slip.advance(h), -100, 100))
            self.state = self.vehicle.step(self.state, wheels, throttle, h)
            self.time += h
            s_new, self.offset = self.track.project(self.state.x, self.state.y, s_hint=self.s)
            ds = (s_new - self.s + self.track.length / 2) % self.track.length - self.track.length / 2
            self.progress += ds
            self.s = s_new
            if self.track.forks:
                self._route()
            self._collide()
            off = abs(self.offset) > self.track.lane_width / 2
            if off and not self.off_track:
                self.off_track_events += 1
                self.off_track_log.append((self.time, self.lap, self.s))
            self.off_track = off

    def _route(self) -> None:
        """On a track with forks: from a fork's split until it is committed (`COMMIT_MARGIN` past where its routes
        part) the car is on whichever route's centreline is nearest (the track switches to that combination of
        routes, progress kept); then its route holds until the rejoin (near the merge the routes are close
        again); leaving a fork logs the passage. With a `route_plan` that has chosen this fork's route, the car
        is on that route from `LABEL_LOOKAHEAD` before the split (the driver's choice, not its position,
        labels the frames: before it, a nearer centreline would name the other route's task)."""
        planned = False
        if self.route_plan is not None:
            ahead = self.track.fork_ahead(self.s, LABEL_LOOKAHEAD)
            want = self.route_plan(ahead[0]) if ahead is not None else None
            if want is not None:
                planned = True
                if want != self.track.route[ahead[0]]:
                    sib = self.track.variant({ahead[0]: want})
                    self._switch(sib, *sib.project(self.state.x, self.state.y, s_hint=self.s))
        inside = next((sp for sp in self.track.fork_spans if sp[1] <= self.s <= sp[2]), None)
        if not planned and inside is not None and self.s - inside[1] <= self.track.parting(inside[0]) + COMMIT_MARGIN:
            best, s_b, off_b = self.track, self.s, self.offset
            for sib in self.track.siblings(inside[0]):
                if sib.route == self.track.route:
                    continue
                s2, off2 = sib.project(self.state.x, self.state.y, s_hint=self.s)
                if abs(off2) + SWITCH_MARGIN < abs(off_b):
                    best, s_b, off_b = sib, s2, off2
            if best is not self.track:
                self._switch(best, s_b, off_b)
        now = inside[0] if inside is not None else None
        if self._inside is not None and now != self._inside:
            self.passages.append(ForkPassage(self._inside, self.lap, self.track.route[self._inside], self.time))
        self._inside = now

    def _switch(self, track: Track, s: float, offset: float) -> None:
        """Onto another combination of routes (a sibling of the track), the laps driven kept."""
        laps = math.floor(self.progress / self.track.length)
        self.track, self.s, self.offset = track, float(s), float(offset)
        self.progress = laps * track.length + self.s

    @property
    def options(self) -> list[int]:
        """The task ids of every route the car can still take within `OPTION_LOOKAHEAD` (its zone ahead's, and
        at a fork, the first task of each route): the option set a recorded frame is labelled with."""
        return sorted(set(self.track.options_at(self.s + LABEL_LOOKAHEAD, OPTION_LOOKAHEAD)) | {self.zone_ahead})

    def _collide(self) -> None:
        ctr, hl, hw = self.vehicle.footprint(self.state)
        d = self.cones - ctr
        near = np.einsum("ij,ij->i", d, d) < (hl + hw + self.track.cone_radius) ** 2
        if not near.any():
            return
        ch, sh = math.cos(self.state.heading), math.sin(self.state.heading)
        idx = np.flatnonzero(near)
        lx = d[idx, 0] * ch + d[idx, 1] * sh  # cone centre in the car's frame
        ly = -d[idx, 0] * sh + d[idx, 1] * ch
        cx, cy = np.clip(lx, -hl, hl), np.clip(ly, -hw, hw)  # nearest point of the rectangle
        gap = np.hypot(lx - cx, ly - cy)
        r = self.track.cone_radius
        self.closest = min(self.closest, float(gap.min()) - r)
        hit = gap < r
        for k in np.flatnonzero(hit):
            i = int(idx[k])
            if not self.moved[i]:
                self.moved[i] = True
                self.events.append(ConeEvent(i, self.time, self.lap, self.s, self.zone))
            # push the cone out of the footprint along the shortest way (it stays where it ends up)
            if gap[k] > 1e-9:
                nx, ny = (lx[k] - cx[k]) / gap[k], (ly[k] - cy[k]) / gap[k]
                px, py = cx[k] + nx * (r + 1e-3), cy[k] + ny * (r + 1e-3)
            else:  # centre inside the rectangle: out through the nearest side
                dxs, dys = hl - abs(lx[k]), hw - abs(ly[k])
                if dxs < dys:
                    px, py = math.copysign(hl + r + 1e-3, lx[k]), ly[k]
                else:
                    px, py = lx[k], math.copysign(hw + r + 1e-3, ly[k])
            self.cones[i] = ctr + np.array([px * ch - py * sh, px * sh + py * ch])

    # --- truth ---------------------------------------------------------------------------------
    def telemetry(self) -> dict:
        st = self.state
        return {"x": st.x, "y": st.y, "heading": st.heading, "speed": st.speed, "wheel_angle": st.wheel_angle,
                "s": self.s, "offset": self.offset, "zone": self.zone, "zone_ahead": self.zone_ahead,
                "lap": self.lap, "progress": self.progress,
                "lap_fraction": self.lap_fraction, "time": self.time, "cones_moved": self.cones_moved,
                "off_track": self.off_track, "off_track_events": self.off_track_events,
                "direction": self.track.direction, "options": self.options, "route": dict(self.track.route)}


def check_drivable(track: Track, vehicle: VehicleModel) -> None:
    """Refuse (one ConfigError line naming the track file) a track this car cannot drive cleanly: a lane
    too narrow for the car between the cone rows, or an arc tighter than the car can turn."""

    free = track.lane_width / 2 - track.cone_radius - vehicle.width / 2
    if free < 0.08:
        raise ConfigError(f"lane width {track.lane_width} m leaves {free:.2f} m on each side of the "
                          f"{vehicle.width} m wide {vehicle.name} (needs >= 0.08 m)", path=track.source)
    need = 1.1 * vehicle.min_turn_radius
    for seg in track.segments:
        if seg.radius is not None and seg.radius < need:
            raise ConfigError(f"segment {seg.index + 1}: arc radius {seg.radius} m is tighter than the "
                              f"{vehicle.name} can drive (minimum turning radius {vehicle.min_turn_radius:.2f} m, "
                              f"need >= {need:.2f} m)", path=track.source)

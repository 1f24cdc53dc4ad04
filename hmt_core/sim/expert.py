"""The expert driver: stands in for the human with the transmitter when the simulator records laps.

- **Lane keeping**: pure pursuit on the track's centreline: aim at the centreline point
  ``lookahead = lookahead_base + lookahead_per_speed * speed`` metres ahead (plus the current drift
  offset, see below), steer on the arc through it. The default look-ahead is a fixed 1 m: then the
  steering is a function of the pose alone, which one camera frame shows, and not of the speed, which
  it does not (a speed-dependent look-ahead made the same frame's label vary by up to 70 % between
  the entry and the exit of the straightaway).
- **Speed per zone**: the throttle of the registered driving task of the zone ahead (the lowest over
  ``brake_distance + brake_time * speed`` metres, so it slows down before a slow zone like a driver).
- **Human-like noise**: a smooth Ornstein-Uhlenbeck wobble added to the steering (``noise_std``
  steering units, time constant ``noise_tau``), and the hands' lag, a first-order low-pass of
  ``hand_tau`` seconds on the command.
- **Drift and recover**: now and then (Poisson, ``drift_rate`` per second, seeded) the driver lets the
  car drift sideways: the aim point slides to ``drift_offset`` metres off the centreline (less where the
  track ahead is tight) over ``drift_time`` seconds, then snaps back and the pursuit brings the car back
  to the centre. The recorded steering therefore contains recoveries from off-centre poses, the data a
  network needs to learn to come back.

Both directions: the expert drives whatever `Track` it is given (``track.oriented("cw")`` is the same
cones driven the other way). With ``noise=False, drift=False, hand_tau=0`` it is the noise-free
reference that closed-loop runs compare a pilot's steering with, pose by pose.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hmt_core.interfaces import Decision, Pilot
from hmt_core.tasks import get_tasks

from .track import Track
from .vehicle import VehicleModel


@dataclass
class ExpertParams:
    lookahead_base: float = 1.0  # m
    lookahead_per_speed: float = 0.0  # s (0: the aim point, so the steering, depends on the pose alone)
    brake_distance: float = 0.6  # m
    brake_time: float = 0.6  # s
    noise_std: float = 2.0  # steering units
    noise_tau: float = 0.5  # s
    hand_tau: float = 0.08  # s
    drift_rate: float = 1 / 9.0  # episodes per second
    drift_offset: float = 0.24  # m, largest aim offset
    drift_time: float = 1.2  # s to reach the offset
    drift_hold: float = 0.5  # s held before recovering
    drift_refractory: float = 2.5  # s between episodes
    tight_curvature: float = 0.4  # 1/m: where the track ahead is this tight, drift at most half as far


class Expert:
    """Pure-pursuit driver with per-zone speed, human-like noise and seeded drift-and-recover."""

    def __init__(self, track: Track, vehicle: VehicleModel, tasks=None, seed: int = 0, noise: bool = True,
                 drift: bool = True, params: ExpertParams | None = None, hand_tau: float | None = None,
                 routes=None):
        """`routes`, on a track with forks: the route to take at each fork passage: None (the track's own),
        "random" (seeded, per passage), a list of route names (one per passage, cycled), or a callable
        (fork name, passage number) -> route name."""
        if tasks is None:

            tasks = get_tasks()
        self.track = track
        self.vehicle = vehicle
        self.tasks = tasks
        self.p = params or ExpertParams()
        self.noise_on, self.drift_on = bool(noise), bool(drift)
        self.hand_tau = self.p.hand_tau if hand_tau is None else hand_tau
        if not (noise or drift) and hand_tau is None:
            self.hand_tau = 0.0
        self.seed = int(seed)
        self.throttle_lut = {t.id: float(t.throttle) for t in tasks}
        self.routes = routes
        self.base_track = track
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng([self.seed, 9001])
        self.noise = 0.0
        self.out = None
        self.t_last: float | None = None
        self.drift_phase = "idle"  # idle | out | hold | back
        self.drift_t = 0.0
        self.drift_target = 0.0
        self.aim_offset = 0.0
        self.cooldown = self.p.drift_refractory
        self.track = self.base_track
        self.route_rng = np.random.default_rng([self.seed, 777])  # its own stream: plain tracks draw nothing
        self.passages = 0
        self._decided: str | None = None  # the fork whose route is chosen for the passage under way

    # --- pieces --------------------------------------------------------------------------------
    def throttle_at(self, s: float, speed: float) -> float:
        ahead = self.p.brake_distance + self.p.brake_time * max(speed, 0.0)
        zs = self.track.zone_at(s + np.linspace(0.0, ahead, 8))
        return min(self.throttle_lut.get(int(z), 0.3) for z in np.atleast_1d(zs))

    def pursuit(self, x: float, y: float, heading: float, speed: float, s: float, aim_offset: float = 0.0) -> float:
        """Pure-pursuit steering [-100, 100] towards the (offset) centreline ahead of pose."""
        ld = self.p.lookahead_base + self.p.lookahead_per_speed * max(speed, 0.0)
        tx, ty, th = (float(v) for v in self.track.pose_at(s + ld))
        if aim_offset:
            tx, ty = tx - aim_offset * math.sin(th), ty + aim_offset * math.cos(th)
        dx, dy = tx - x, ty - y
        ch, sh = math.cos(heading), math.sin(heading)
        fx, ly = dx * ch + dy * sh, -dx * sh + dy * ch
        d2 = max(fx * fx + ly * ly, 1e-6)
        curvature = 2.0 * ly / d2  # + = left
        return float(self.vehicle.steering_for_curvature(curvature))

    def _drift(self, s: float, dt: float) -> float:
        p = self.p
        if not self.drift_on:
            return 0.0
        self.drift_t += dt
        if self.drift_phase == "idle":
            self.cooldown -= dt
            if self.cooldown <= 0 and self.rng.random() < p.drift_rate * dt:
                kap = np.abs(self.track.curvature[self.track._index(s + np.linspace(0, 3.0, 16))]).max()
                amp = p.drift_offset * self.rng.uniform(0.6, 1.0) * (0.5 if kap > p.tight_curvature else 1.0)
                self.drift_target = amp * (1 if self.rng.random() < 0.5 else -1)
                self.drift_phase, self.drift_t = "out", 0.0
        elif self.drift_phase == "out":
            self.aim_offset = self.drift_target * min(1.0, self.drift_t / p.drift_time)
            if self.drift_t >= p.drift_time:
                self.drift_phase, self.drift_t = "hold", 0.0
        elif self.drift_phase == "hold":
            if self.drift_t >= p.drift_hold:
                self.drift_phase, self.drift_t = "back", 0.0
                self.aim_offset = 0.0
        elif self.drift_phase == "back" and self.drift_t >= 1.0:
            self.drift_phase, self.cooldown = "idle", p.drift_refractory
        return self.aim_offset

    def _plan(self, s: float) -> bool:
        """Approaching a fork (within `PLAN_AHEAD` m of its split): choose this passage's route and follow it
        (True when it chose one now)."""
        fa = self.track.fork_ahead(s, PLAN_AHEAD)
        if fa is None:
            self._decided = None
            return False
        if self._decided == fa[0]:
            return False
        fork = next(f for f in self.track.forks if f.name == fa[0])
        names = list(fork.routes)
        k, self.passages = self.passages, self.passages + 1
        if self.routes == "random":
            route = names[int(self.route_rng.integers(len(names)))]
        elif callable(self.routes):
            route = self.routes(fork.name, k)
        else:
            route = list(self.routes)[k % len(self.routes)]
        self.track = self.track.variant({fork.name: route})
        self._decided = fork.name
        return True

    def planned_route(self, fork: str) -> str | None:
        """The route this expert has chosen for the passage of `fork` under way (None: not chosen yet, or
        no route plan): a `World.route_plan`."""
        if self.routes is None or self._decided != fork:
            return None
        return self.track.route[fork]

    # --- the command ---------------------------------------------------------------------------
    def command(self, x: float, y: float, heading: float, speed: float, s: float, time: float | None = None,
                dt: float | None = None) -> tuple[float, float]:
        """(steering [-100, 100], throttle [0, 1]) at a pose; `time` (or `dt`) advances the noise."""
        if dt is None:
            dt = 0.0 if (time is None or self.t_last is None) else max(0.0, time - self.t_last)
        if time is not None:
            self.t_last = time
        if self.track.forks:  # on its own route (the world's s may be another route's: their lengths differ)
            s = self.track.project(x, y, s_hint=s)[0]
            if self.routes is not None and self._plan(s):
                s = self.track.project(x, y, s_hint=s)[0]
        aim = self._drift(s, dt)
        steer = self.pursuit(x, y, heading, speed, s, aim)
        if self.noise_on and dt > 0:
            a = math.exp(-dt / self.p.noise_tau)
            self.noise = a * self.noise + math.sqrt(1 - a * a) * self.p.noise_std * float(self.rng.normal())
        steer += self.noise if self.noise_on else 0.0
        if self.hand_tau > 0 and self.out is not None and dt > 0:
            b = math.exp(-dt / self.hand_tau)
            steer = b * self.out + (1 - b) * steer
        self.out = float(np.clip(steer, -100.0, 100.0))
        return self.out, self.throttle_at(s, speed)


PLAN_AHEAD = 4.0  # m before a fork's split where the expert chooses its route


class ExpertPilot(Pilot):
    """The expert behind the `Pilot` interface: it ignores the frame and reads the simulator's privileged
    telemetry (x, y, heading, speed, s, time, direction), which the sim source puts into the record.

    Give it one `Expert` (one direction), or a track and a vehicle: it then drives whichever direction
    the telemetry says, with one expert per direction (seeded ``seed``), as a closed-loop run needs."""

    def __init__(self, expert: Expert | None = None, *, track: Track | None = None,
                 vehicle: VehicleModel | None = None, tasks=None, seed: int = 0, noise: bool = True, routes=None):
        if expert is None and (track is None or vehicle is None):
            raise ValueError("ExpertPilot needs an Expert, or a track and a vehicle")
        self.fixed = expert
        self.track, self.vehicle, self.seed, self.noise = track, vehicle, int(seed), bool(noise)
        self.routes = routes  # on a track with forks: each direction's expert's route plan (`Expert`)
        self.experts: dict[str, Expert] = {}
        if expert is not None:
            tasks = expert.tasks
        elif tasks is None:

            tasks = get_tasks()
        self.tasks = tasks

    def reset(self) -> None:
        if self.fixed is not None:
            self.fixed.reset()
        for e in self.experts.values():
            e.reset()

    def expert_for(self, direction: str | None) -> Expert:
        if self.fixed is not None:
            return self.fixed
        d = direction or self.track.direction
        if d not in self.experts:
            self.experts[d] = Expert(self.track.oriented(d), self.vehicle, self.tasks,
                                     seed=self.seed * 2 + (0 if d == "cw" else 1), noise=self.noise, drift=self.noise,
                                     routes=self.routes)
        return self.experts[d]

    @property
    def expert(self) -> Expert:
        return self.expert_for(None)

    def step(self, frame, **telemetry) -> Decision:
        try:
            x, y, h, v, s = (float(telemetry[k]) for k in ("x", "y", "heading", "speed", "s"))
        except KeyError as e:
            raise RuntimeError(f"the expert pilot needs simulator telemetry ({e.args[0]!r} is missing): "
                               "it can only drive the simulator") from None
        ex = self.expert_for(telemetry.get("direction"))
        steering, throttle = ex.command(x, y, h, v, s, time=telemetry.get("time"))
        # the task it names: the recorded label, the zone the camera looks at (``zone_ahead``)
        zone = int(telemetry.get("zone_ahead", telemetry.get("zone", ex.track.zone_at(s))))
        ids = [t.id for t in self.tasks]
        probs = np.zeros(len(ids), np.float32)
        if zone in ids:
            probs[ids.index(zone)] = 1.0
        name = next((t.name for t in self.tasks if t.id == zone), str(zone))
        return Decision(zone, name, probs, steering, throttle, {"aim_offset": ex.aim_offset})

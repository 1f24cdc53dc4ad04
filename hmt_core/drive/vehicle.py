"""The drive loop: a list of parts run in order over one shared record, once per frame (like Donkey Car).

A part is any object with ``run(record: dict) -> None`` (and optionally ``shutdown()``, and ``modes``,
the modes it runs in, like Donkey's run conditions): it reads the keys it needs from the record and
writes its own. The loop knows nothing of what a part is (a
simulated camera or a ZED, the simulator's actuator or the Arduino); it only runs them, in order, and
times each one. Any part may set ``record["stop"] = True`` to end the run after the current loop (and
``record["stop_reason"]``, one line saying why, e.g. the camera's end of stream). A part that raises
(a `DriveFault`: a lost camera, a dead serial port; or Ctrl-C) ends the run at once; either way every
part is shut down, the actuator first sending neutral (docs/deploy.md#faults).

Modes (``record["mode"]``): ``manual`` (the user drives, nothing is recorded), ``recording`` (the user
drives and the lap is logged) and ``autonomous`` (the pilot drives). `build_vehicle` assembles the
standard part list ``source -> user -> pilot -> mode switch -> recorder -> extras -> actuator``.

Record keys used by the standard parts:

=====================  ==========================================================================
``mode``               manual | recording | autonomous
``loop``, ``time``     loop count; capture time in seconds (simulated time on the simulator)
``cam/left|right``     RGB frames (376, 672, 3) uint8; ``cam/frame``: the network input (6, 94, 168)
``cam/frame_rate``     the source's frame rate at this frame; ``cam/dt`` the time to the next frame
``telemetry``          privileged truth, simulator only (pose, s, zone, lap, cones moved, ...)
``zone``, ``lap``      ground-truth zone (-1 unknown) and lap index (simulator) for the recorder
``user/*``             the user's command: ``steering`` [-100, 100], ``throttle`` [0, 1] (+ ``*_pwm``)
``pilot/*``            the pilot's command and ``pilot/decision`` (a `Decision`)
``act/*``              the command the actuator applies: ``steering``, ``throttle``, ``steering_pwm``, ...
``cam/ok``             False when the source failed this tick (no frame: the pilot is skipped, neutral)
``user/rc_age``        the age in seconds of the receiver reading (car; an upper bound), None if none
``faults``             kind -> count of the faults the loop rode through (``camera_read``, ``receiver_stale``)
=====================  ==========================================================================
"""
from __future__ import annotations

import time

from hmt_core.errors import ConfigError
from hmt_core.interfaces import Pilot

from .parts import ModeSwitch, PilotPart
from .profiler import Profiler

MODES = ("manual", "recording", "autonomous")


def part_name(part) -> str:
    return getattr(part, "name", None) or type(part).__name__


class Vehicle:
    """Runs parts in order over one shared record, at `rate_hz` (None: as fast as the parts allow)."""

    def __init__(self, parts: list, mode: str = "manual", rate_hz: float | None = None, profiler: Profiler | None = None):
        if mode not in MODES:
            raise ConfigError(f"drive mode must be one of {MODES}, got {mode!r}")
        self.parts = list(parts)
        names = [part_name(p) for p in self.parts]
        self.names = [n if names.count(n) == 1 else f"{n}#{i}" for i, n in enumerate(names)]
        self.rate_hz = rate_hz
        self.profiler = profiler or Profiler()
        self.record: dict = {"mode": mode, "loop": -1, "stop": False, "faults": {}}

    @property
    def stop_reason(self) -> str | None:
        return self.record.get("stop_reason")

    @property
    def faults(self) -> dict[str, int]:
        return dict(self.record.get("faults") or {})

    @property
    def mode(self) -> str:
        return self.record["mode"]

    @mode.setter
    def mode(self, mode: str) -> None:
        if mode not in MODES:
            raise ConfigError(f"drive mode must be one of {MODES}, got {mode!r}")
        self.record["mode"] = mode

    def step(self) -> dict:
        """One loop over all parts; returns the shared record."""
        rec = self.record
        rec["loop"] += 1
        prof = self.profiler
        t_loop = time.perf_counter()
        for name, part in zip(self.names, self.parts):
            modes = getattr(part, "modes", None)
            if modes is not None and rec["mode"] not in modes:  # the mode as it is now (the car's board
                # acknowledges a mode change in the receiver part, early in the loop)  # a part that only runs in some modes
                continue
            t0 = time.perf_counter()
            part.run(rec)
            prof.add(name, time.perf_counter() - t0)
        prof.add("loop", time.perf_counter() - t_loop)
        return rec

    def run(self, max_loops: int | None = None) -> Profiler:
        """Loop until a part sets ``stop`` or `max_loops` loops ran; always shuts the parts down, also when
        a part raises (a `DriveFault`, Ctrl-C), which then propagates after the shutdown."""
        period = 1.0 / self.rate_hz if self.rate_hz else 0.0
        try:
            n = 0
            next_t = time.perf_counter()
            while not self.record.get("stop") and (max_loops is None or n < max_loops):
                self.step()
                n += 1
                if period:
                    next_t += period
                    delay = next_t - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                    else:
                        next_t = time.perf_counter()
        except BaseException:
            self.shutdown(quiet=True)  # the fault propagates, not a shutdown error after it
            raise
        self.shutdown()
        return self.profiler

    def shutdown(self, quiet: bool = False) -> None:
        """Shut every part down in reverse order (the actuator first: neutral before anything else), even
        when one of them fails (the recorder must close its file when the serial port is gone); the first
        failure is raised afterwards, unless `quiet`."""
        first = None
        for part in reversed(self.parts):
            fn = getattr(part, "shutdown", None)
            if fn is None:
                continue
            try:
                fn()
            except Exception as e:  # every part gets its shutdown; the first error is kept
                first = first or e
        if first is not None and not quiet:
            raise first


def build_vehicle(source, actuator, mode: str = "manual", pilot=None, user=None, recorder=None,
                  extra: list | None = None, rate_hz: float | None = None, commands=None) -> Vehicle:
    """The standard loop: ``source -> user -> pilot -> mode switch -> recorder -> extra -> actuator``.

    `pilot` is any `hmt_core.interfaces.Pilot` (wrapped in a `PilotPart` that runs in autonomous mode);
    `user` is a part producing ``user/*`` (the Arduino's receiver on the car) or a `Pilot` standing in
    for the human (the simulator's expert, wrapped to run in manual and recording modes). `commands`
    (a `CommandMap`) turns commands into the receiver's pulse widths for the recorder and the actuator."""

    if mode == "autonomous" and pilot is None:
        raise ConfigError("autonomous mode needs a pilot")
    if mode in ("manual", "recording") and user is None:
        raise ConfigError(f"{mode} mode needs a user input (the transmitter, or the simulator's expert)")
    parts = [source]
    if user is not None:
        parts.append(PilotPart(user, prefix="user", modes=("manual", "recording")) if isinstance(user, Pilot) else user)
    if pilot is not None:
        parts.append(PilotPart(pilot, prefix="pilot", modes=("autonomous",)))
    parts.append(ModeSwitch(commands))
    if recorder is not None:
        parts.append(recorder)
    parts.extend(extra or [])
    parts.append(actuator)
    return Vehicle(parts, mode=mode, rate_hz=rate_hz)

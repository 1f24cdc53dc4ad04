"""The simulator as one source + actuator pair of drive-loop parts.

`SimCamera` renders the stereo pair of the simulated car's current pose and puts the same keys in the
record that `ZedCamera` does (``cam/left``, ``cam/right``, ``cam/frame``, ``cam/frame_rate``, ``time``),
plus the simulator's privileged ``telemetry`` (and ``zone`` and ``lap`` from it) and, given a `reference`
expert, ``expert/steering``: what the noise-free expert would steer at the pose the frame shows (what a
recording keeps as ``expert_steering`` and the closed loop scores against). `SimActuator` applies
``act/steering`` and ``act/throttle`` to the simulated car for one frame period (``cam/dt``), and ends
the run (``stop``) once `stop_when(world)` holds. Nothing else in the
loop is simulator-specific.
"""
from __future__ import annotations

from collections.abc import Callable

from hmt_core.data.laplog import option_mask
from hmt_core.data.preprocess import stereo_to_input
from hmt_core.sim.camera import StereoRenderer
from hmt_core.sim.expert import Expert
from hmt_core.sim.world import World


class SimCamera:
    name = "sim_camera"

    def __init__(self, world: World, renderer: StereoRenderer, frame_rate: float = 15.0,
                 skip_render: Callable[[dict], bool] | None = None, network_input: bool = True,
                 reference: Expert | None = None):
        """`reference`: a noise-free `Expert` (``noise=False, drift=False``) on the world's track."""
        self.world = world
        self.reference = reference
        self.renderer = renderer
        self.frame_rate = float(frame_rate)
        self.skip_render = skip_render
        self.network_input = network_input
        self.frames = 0

    def run(self, record: dict) -> None:
        w = self.world
        tel = w.telemetry()
        record["telemetry"] = tel
        record["time"] = tel["time"]
        record["zone"] = tel["zone_ahead"] if tel["lap"] >= 0 else -1  # the label: the task the camera sees
        record["options"] = option_mask(tel["options"]) if tel["lap"] >= 0 else 0  # every route's task ahead
        record["lap"] = tel["lap"]
        record["cam/frame_rate"] = self.frame_rate
        record["cam/dt"] = 1.0 / self.frame_rate
        record["cam/ok"] = True  # a skipped render is on purpose, not a failed read: the pilot still runs
        if self.reference is not None:
            if w.track.forks:
                self.reference.track = w.track  # at a fork: the expert on the route the car is on
            record["expert/steering"] = self.reference.pursuit(tel["x"], tel["y"], tel["heading"], tel["speed"],
                                                               tel["s"])
        if self.skip_render is not None and self.skip_render(tel):
            record["cam/left"] = record["cam/right"] = record["cam/frame"] = None
            return
        self.frames += 1  # the noise key is the loop count: the same frame whatever laps were skipped
        left, right = self.renderer.render(w.state, w.cones, key=int(record.get("loop", 0)),
                                           episode=max(tel["lap"], 0))
        record["cam/left"], record["cam/right"] = left, right
        record["cam/frame"] = stereo_to_input(left, right) if self.network_input else None


class SimActuator:
    name = "sim_actuator"

    def __init__(self, world: World, stop_when: Callable[[World], bool] | None = None):
        self.world = world
        self.stop_when = stop_when

    def run(self, record: dict) -> None:
        # checked before stepping: the loop that first sees the finished state still runs every part
        # (the recorder closes its lap), then the run ends without driving on
        if self.stop_when is not None and self.stop_when(self.world):
            record["stop"] = True
            return
        dt = float(record.get("cam/dt") or 1.0 / 15.0)
        self.world.step(float(record.get("act/steering", 0.0)), float(record.get("act/throttle", 0.0)), dt)

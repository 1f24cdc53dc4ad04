"""The five-zone track simulator: tracks (YAML), the car, the stereo camera, the expert driver, the world.

Recording expert laps into hmt-lap files is the drive loop in recording mode: `hmt_core.drive.record_laps`
(the command is ``hmt sim``). Imports here are lazy so ``import hmt_core.sim`` stays cheap.
"""
from __future__ import annotations

_EXPORTS = {
    "Track": "track", "VehicleModel": "vehicle", "CarState": "vehicle", "CameraModel": "camera",
    "StereoRenderer": "camera", "Expert": "expert", "ExpertPilot": "expert", "World": "world",
    "SimSetup": "setup",
}

__all__ = ["CameraModel", "CarState", "Expert", "ExpertPilot", "SimSetup", "StereoRenderer", "Track",
    "VehicleModel", "World"]


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

"""The five-zone track simulator: tracks (YAML), the car, the stereo camera, the expert driver, the world.

`record_laps` (hmt_core.sim.recording) records expert laps both ways into hmt-lap files; the CLI is
``python -m hmt_core.sim``. Imports here are lazy so ``import hmt_core.sim`` stays cheap.
"""
from __future__ import annotations

_EXPORTS = {
    "Track": "track", "VehicleModel": "vehicle", "CarState": "vehicle", "CameraModel": "camera",
    "StereoRenderer": "camera", "Expert": "expert", "ExpertPilot": "expert", "World": "world",
    "SimSetup": "setup", "record_laps": "recording",
}

__all__ = ["CameraModel", "CarState", "Expert", "ExpertPilot", "SimSetup", "StereoRenderer", "Track",
    "VehicleModel", "World", "record_laps"]


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

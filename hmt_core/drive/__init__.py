"""The drive loop (Donkey-Car-like, small): parts run over one shared record, source -> pilot -> actuator.

- `vehicle`: `Vehicle` (the loop, modes manual / recording / autonomous) and `build_vehicle`;
- `profiler`: per-part timing (p50, p90, p99) reported like Donkey's profiler;
- `parts`: platform-neutral parts (`PilotPart`, `ModeSwitch`, `LapRecorderPart`, `CommandMap`);
- `simulator`: the simulator's source and actuator (`SimCamera`, `SimActuator`);
- `hardware`: the car's (`ZedCamera`, `BoardLink` alias `ArduinoSerial`, the mode-request sources);
- `protocol`: the board protocol's codec (COBS, CRC-16, sequence numbers; docs/protocol.md);
- `pilots`: `load_pilot` (the expert or trained checkpoints);
- `record`: `record_laps`, the expert driving the simulator in recording mode (the training data).

``hmt drive`` runs it (conf/drive.yaml) on the simulator or the car.
"""
from __future__ import annotations

_EXPORTS = {
    "Vehicle": "vehicle", "build_vehicle": "vehicle", "MODES": "vehicle", "Profiler": "profiler",
    "PilotPart": "parts", "ModeSwitch": "parts", "LapRecorderPart": "parts", "CommandMap": "parts",
    "SimCamera": "simulator", "SimActuator": "simulator", "ZedCamera": "hardware", "ArduinoSerial": "hardware",
    "BoardLink": "hardware", "SwitchRequest": "hardware", "KeyRequest": "hardware", "FixedRequest": "hardware",
    "load_pilot": "pilots", "record_laps": "record", "SIM_DATA_VERSION": "record",
}

__all__ = [
    "MODES",
    "SIM_DATA_VERSION",
    "ArduinoSerial",
    "BoardLink",
    "CommandMap",
    "FixedRequest",
    "KeyRequest",
    "LapRecorderPart",
    "ModeSwitch",
    "PilotPart",
    "Profiler",
    "SimActuator",
    "SimCamera",
    "SwitchRequest",
    "Vehicle",
    "ZedCamera",
    "build_vehicle",
    "load_pilot",
    "record_laps",
]


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

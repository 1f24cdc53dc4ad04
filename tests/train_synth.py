"""Small synthetic hmt-frames laps for the training tests (real HDF5 files in the documented format).

Each lap has every zone of the registry in contiguous runs; a frame's brightness says its zone (so a
classifier can learn it) and a bright vertical bar's column says the steering (so a servant can).
With `fork`, the last `FORK_FRAMES` frames before the swerve (zone 2) are a fork: their option set is
{1, 2} (either task can follow) and a bright band along the top of the image shows it.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

ZONE_PATTERN = [1, 2, 1, 3, 4, 3, 5]
FORK_FRAMES = 8


def lap_arrays(n_frames: int, seed: int, hw=(94, 168)) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    h, w = hw
    run = n_frames // len(ZONE_PATTERN)
    zone = np.repeat(ZONE_PATTERN, run).astype(np.int8)
    zone = np.concatenate([zone, np.full(n_frames - len(zone), ZONE_PATTERN[-1], np.int8)])
    t = np.arange(n_frames)
    steering = (80.0 * np.sin(2 * np.pi * t / 37.0 + rng.uniform(0, 6.28))).astype(np.float32)
    x = np.empty((n_frames, 6, h, w), dtype=np.uint8)
    base = (20 + 40 * zone.astype(np.int32))[:, None, None, None]
    noise = rng.integers(-8, 9, size=(n_frames, 6, h, w), dtype=np.int32)
    x[:] = np.clip(base + noise, 0, 255).astype(np.uint8)
    col = np.clip((w / 2 + steering / 100.0 * (w / 2 - 8)).astype(int), 4, w - 5)
    for i, c in enumerate(col):
        x[i, :, h // 3:, c - 4:c + 4] = 250
    return {"x": x, "steering": steering, "zone": zone,
            "throttle_pwm": np.full(n_frames, 1600, np.uint16),
            "frame_rate": np.full(n_frames, 20.0, np.float32),
            "timestamp": (t / 20.0).astype(np.float64)}


def fork_rows(zone: np.ndarray) -> np.ndarray:
    """The frames of a synthetic lap that are a fork: the last `FORK_FRAMES` before each zone-2 run."""
    starts = np.flatnonzero((zone[1:] == 2) & (zone[:-1] != 2)) + 1
    return np.concatenate([np.arange(max(0, s - FORK_FRAMES), s) for s in starts]) if len(starts) else np.zeros(0, int)


def write_frames_file(path: Path, direction: str, n_frames: int, seed: int, fork: bool = False) -> Path:
    """One lap through the project's own writer (hmt_core.data.frames.write_frames: validated, atomic)."""
    from hmt_core.data.frames import write_frames

    a = lap_arrays(n_frames, seed)
    options = None
    if fork:
        options = (1 << a["zone"].astype(np.int64)).astype(np.uint32)
        rows = fork_rows(a["zone"])
        options[rows] = (1 << 1) | (1 << 2)
        a["x"][rows, :, :8, :] = 240
    attrs = {"direction": direction, "track": "synthetic", "vehicle": "test", "camera": "synthetic",
             "created_utc": f"2024-01-01T00:{seed // 60 % 60:02d}:{seed % 60:02d}Z",  # one recording per lap
             "pwm_calibration": json.dumps({"left_us": 1000, "center_us": 1500, "right_us": 2000})}
    return write_frames(path, x=a["x"], steering=a["steering"], zone=a["zone"], throttle_pwm=a["throttle_pwm"],
                        frame_rate=a["frame_rate"], timestamp=a["timestamp"], attrs=attrs, options=options)


def make_frames_folder(folder: Path, laps_per_direction: int = 3, n_frames: int = 112, fork: bool = False) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    i = 0
    for d in ("cw", "ccw"):
        for k in range(laps_per_direction):
            write_frames_file(folder / f"lap_{d}_{k:03d}.h5", d, n_frames, seed=1000 + i, fork=fork)
            i += 1
    return folder

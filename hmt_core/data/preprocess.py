"""Camera frames -> network input. The editor (offline) and the drive loop (live) both call this, so a
network sees the same pixels in training and on the car.

A ZED stereo pair (two 672x376 RGB frames) becomes one 6x94x168 uint8 array: left RGB then right RGB,
each resized with area interpolation (OpenCV INTER_AREA).
"""
from __future__ import annotations

import cv2
import numpy as np

RAW_HW = (376, 672)
NET_HW = (94, 168)


def resize(frame: np.ndarray, hw: tuple[int, int] = NET_HW) -> np.ndarray:
    """HxWx3 uint8 -> hw[0] x hw[1] x 3 uint8 (area interpolation)."""
    if frame.shape[:2] == tuple(hw):
        return frame
    return cv2.resize(frame, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def stereo_to_input(left: np.ndarray, right: np.ndarray, hw: tuple[int, int] = NET_HW) -> np.ndarray:
    """Two HxWx3 RGB uint8 frames -> (6, h, w) uint8, left channels first."""
    both = np.concatenate([resize(left, hw), resize(right, hw)], axis=2)  # h, w, 6
    return np.ascontiguousarray(both.transpose(2, 0, 1))

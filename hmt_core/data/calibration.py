"""Steering PWM <-> normalized steering [-100, 100], per vehicle.

The RC receiver reports a pulse width in microseconds. A vehicle's calibration names the pulse at
full left, centre and full right. Each side of centre is linear; values beyond the end points clamp.
Full left is -100, full right +100 (the paper's convention). The editor and the simulator use this
same class, so simulated PWM round-trips exactly through the editor.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np

from hmt_core.errors import ConfigError


@dataclass(frozen=True)
class PwmCalibration:
    left_us: float = 1000.0
    center_us: float = 1500.0
    right_us: float = 2000.0

    def __post_init__(self):
        lo, c, hi = self.left_us, self.center_us, self.right_us
        if not (min(lo, hi) < c < max(lo, hi)):
            raise ConfigError(f"pwm calibration: centre {c} must lie strictly between left {lo} and right {hi}")

    # --- conversions -----------------------------------------------------------------------------
    def to_steering(self, pwm):
        """PWM microseconds -> steering in [-100, 100] (array or scalar)."""
        p = np.asarray(pwm, dtype=np.float64)
        left = (p - self.center_us) / (self.center_us - self.left_us) * 100.0  # negative towards left
        right = (p - self.center_us) / (self.right_us - self.center_us) * 100.0
        towards_left = (p - self.center_us) * np.sign(self.left_us - self.center_us) > 0
        s = np.where(towards_left, left, right)
        return np.clip(s, -100.0, 100.0)

    def out_of_range(self, pwm) -> np.ndarray:
        """Mask of pulses beyond the calibrated end points (these clamp to +-100)."""
        p = np.asarray(pwm, dtype=np.float64)
        lo, hi = min(self.left_us, self.right_us), max(self.left_us, self.right_us)
        return (p < lo) | (p > hi)

    def to_pwm(self, steering):
        """Steering in [-100, 100] -> PWM microseconds (float; round for uint16 storage)."""
        s = np.clip(np.asarray(steering, dtype=np.float64), -100.0, 100.0)
        return np.where(
            s < 0,
            self.center_us + s / 100.0 * (self.center_us - self.left_us),
            self.center_us + s / 100.0 * (self.right_us - self.center_us),
        )

    # --- (de)serialization, as stored in the lap log's `pwm_calibration` attribute ---------------
    def to_json(self) -> str:
        return json.dumps({"left_us": self.left_us, "center_us": self.center_us, "right_us": self.right_us})

    @classmethod
    def from_json(cls, text: str) -> PwmCalibration:
        try:
            d = json.loads(text)
            return cls(float(d["left_us"]), float(d["center_us"]), float(d["right_us"]))
        except (ValueError, KeyError, TypeError) as e:
            raise ConfigError(f"pwm calibration: cannot parse {text!r} ({e})") from None

    @classmethod
    def from_mapping(cls, d) -> PwmCalibration:
        return cls(float(d["left_us"]), float(d["center_us"]), float(d["right_us"]))

    def as_dict(self) -> dict:
        return asdict(self)

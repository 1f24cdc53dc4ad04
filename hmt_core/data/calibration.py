"""Steering PWM <-> normalized steering [-100, 100], per vehicle.

The RC receiver reports a pulse width in microseconds. A vehicle's calibration names the pulse at
full left, centre and full right. Each side of centre is linear; values beyond the end points clamp.
Full left is -100, full right +100 (the paper's convention). The editor and the simulator use this
same class, so simulated PWM round-trips exactly through the editor. Every pulse is a finite number
of microseconds in 500..2500 (`SERVO_RANGE_US`); the centre lies strictly between the end points, at
least 10 us from each (`MIN_SIDE_US`); left above right is allowed (a reversed servo).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

import numpy as np

from hmt_core.errors import ConfigError


SERVO_RANGE_US = (500.0, 2500.0)  # pulse widths an RC receiver or servo can mean (nominal 1000..2000)
MIN_SIDE_US = 10.0  # at least this many microseconds between centre and each end point


@dataclass(frozen=True)
class PwmCalibration:
    left_us: float = 1000.0
    center_us: float = 1500.0
    right_us: float = 2000.0

    def __post_init__(self):
        """Refuse (one ConfigError line naming the key and value) a pulse that is not a finite number
        within `SERVO_RANGE_US`, and end points not on either side of the centre by `MIN_SIDE_US` or
        more. Full left may lie above full right (a reversed servo): only the centre's place is fixed."""
        lo_us, hi_us = SERVO_RANGE_US
        for key in ("left_us", "center_us", "right_us"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ConfigError(f"pwm calibration: {key!r} must be a number of microseconds, got {v!r}")
            if not (math.isfinite(v) and lo_us <= v <= hi_us):
                raise ConfigError(f"pwm calibration: {key!r} must be a finite pulse width between {lo_us:g} and "
                                  f"{hi_us:g} us, got {v!r}")
        lo, c, hi = self.left_us, self.center_us, self.right_us
        if not (min(lo, hi) < c < max(lo, hi)):
            raise ConfigError(f"pwm calibration: centre {c} must lie strictly between left {lo} and right {hi}")
        if min(abs(c - lo), abs(hi - c)) < MIN_SIDE_US:
            raise ConfigError(f"pwm calibration: left {lo}, centre {c}, right {hi}: each end point must be at least "
                              f"{MIN_SIDE_US:g} us from the centre")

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

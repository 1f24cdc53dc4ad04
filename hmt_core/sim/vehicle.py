"""The 1/6-scale car as a kinematic bicycle, and its command mappings (``conf/sim/vehicle/<name>.yaml``).

Conventions: the pose (x, y, heading) is the rear axle's, x east, y north, heading counter-clockwise
from east. Steering is the paper's normalized command in [-100, 100], -100 full left, +100 full right;
it maps linearly to a front wheel angle of up to ``max_steering_deg`` (positive = right here), which
turns the car at yaw rate ``-speed / wheelbase * tan(angle)``. The servo follows the command at
``steering_rate_deg_s``. Throttle is a fraction in [0, 1]: the car tends to ``throttle * max_speed``
with a first-order lag. Both map to the pulse widths the RC receiver would report: steering through
the vehicle's `PwmCalibration` (the same class and values the editor reads back from the lap log),
throttle linearly from ``neutral_us`` (0) to ``full_us`` (1).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hmt_core.data.calibration import MIN_SIDE_US, SERVO_RANGE_US, PwmCalibration
from hmt_core.errors import ConfigError
from . import configs

VEHICLE_KEYS = {"name", "description", "wheelbase", "length", "width", "rear_overhang", "max_steering_deg",
                "steering_rate_deg_s", "max_speed", "speed_time_constant", "calibration", "throttle_pwm"}

# Limits of a vehicle file (one ConfigError line naming the file, the key and the value): every number
# finite and > 0, sizes up to MAX_SIZE m, a steering angle below MAX_STEERING_DEG (tan() blows up at 90).
MAX_SIZE = 5.0  # m: wheelbase, length, width
MAX_STEERING_DEG = 60.0
MAX_STEERING_RATE = 10000.0  # deg/s
MAX_SPEED = 50.0  # m/s
MIN_TIME_CONSTANT, MAX_TIME_CONSTANT = 1e-3, 60.0  # s, speed lag


@dataclass
class CarState:
    x: float = 0.0
    y: float = 0.0
    heading: float = 0.0
    speed: float = 0.0
    wheel_angle: float = 0.0  # rad, + = right

    def copy(self) -> CarState:
        return CarState(self.x, self.y, self.heading, self.speed, self.wheel_angle)


@dataclass
class VehicleModel:
    name: str = "xmaxx"
    wheelbase: float = 0.52
    length: float = 0.78
    width: float = 0.54
    rear_overhang: float = 0.13
    max_steering_deg: float = 30.0
    steering_rate_deg_s: float = 400.0
    max_speed: float = 3.0
    speed_time_constant: float = 0.35
    calibration: PwmCalibration = field(default_factory=lambda: PwmCalibration(1100.0, 1520.0, 1940.0))
    throttle_neutral_us: float = 1500.0
    throttle_full_us: float = 2000.0
    source: str = "<vehicle>"

    # --- loading -------------------------------------------------------------------------------
    @classmethod
    def load(cls, spec="xmaxx") -> VehicleModel:
        """From a bundled name (``conf/sim/vehicle/<name>.yaml``), a YAML path, or a mapping."""
        d, src = configs.load("vehicle", spec)
        unknown = set(d) - VEHICLE_KEYS
        if unknown:
            raise ConfigError(f"unknown vehicle key(s) {sorted(unknown)} (allowed: {sorted(VEHICLE_KEYS)})", path=src)

        def num(k, default=None, high=None, positive=True, low=None):
            return configs.number(d, k, src, default, positive, low=low, high=high)

        cal = d.get("calibration")
        try:
            cal = PwmCalibration.from_mapping(cal) if cal is not None else PwmCalibration(1100.0, 1520.0, 1940.0)
        except (KeyError, TypeError, ValueError, AttributeError):
            raise ConfigError("'calibration' must be {left_us, center_us, right_us}", path=src) from None
        except ConfigError as e:
            raise ConfigError(f"'calibration': {e.message.removeprefix('pwm calibration: ')}", path=src) from None
        thr = d.get("throttle_pwm", {}) or {}
        if not isinstance(thr, dict):
            raise ConfigError("'throttle_pwm' must be {neutral_us, full_us}", path=src)
        lo_us, hi_us = SERVO_RANGE_US
        neutral = configs.number(thr, "neutral_us", src, 1500, low=lo_us, high=hi_us, where="throttle_pwm: ")
        full = configs.number(thr, "full_us", src, 2000, low=lo_us, high=hi_us, where="throttle_pwm: ")
        if abs(full - neutral) < MIN_SIDE_US:
            raise ConfigError(f"throttle_pwm: full_us {full:g} must be at least {MIN_SIDE_US:g} us from "
                              f"neutral_us {neutral:g}", path=src)
        length = num("length", high=MAX_SIZE)
        overhang = num("rear_overhang", 0.1 * length, positive=False, low=0.0)
        if overhang >= length:
            raise ConfigError(f"'rear_overhang' {overhang:g} m must be shorter than the car ('length' {length:g} m)",
                              path=src)
        return cls(name=str(d.get("name", "vehicle")), wheelbase=num("wheelbase", high=MAX_SIZE), length=length,
                   width=num("width", high=MAX_SIZE), rear_overhang=overhang,
                   max_steering_deg=num("max_steering_deg", high=MAX_STEERING_DEG),
                   steering_rate_deg_s=num("steering_rate_deg_s", 400, high=MAX_STEERING_RATE),
                   max_speed=num("max_speed", high=MAX_SPEED),
                   speed_time_constant=num("speed_time_constant", 0.35, low=MIN_TIME_CONSTANT, high=MAX_TIME_CONSTANT),
                   calibration=cal, throttle_neutral_us=neutral, throttle_full_us=full, source=src)

    # --- command mappings ----------------------------------------------------------------------
    @property
    def max_steering(self) -> float:
        return math.radians(self.max_steering_deg)

    @property
    def min_turn_radius(self) -> float:
        return self.wheelbase / math.tan(self.max_steering)

    def wheel_angle(self, steering):
        """Steering [-100, 100] -> front wheel angle, radians (+ = right)."""
        return np.clip(np.asarray(steering, dtype=np.float64), -100, 100) / 100.0 * self.max_steering

    def steering_for_angle(self, angle):
        """Front wheel angle (rad, + = right) -> steering command, clamped to [-100, 100]."""
        return np.clip(np.asarray(angle, dtype=np.float64) / self.max_steering * 100.0, -100, 100)

    def steering_for_curvature(self, curvature):
        """Path curvature (1/m, + = left) -> the steering that drives it (clamped)."""
        return self.steering_for_angle(-np.arctan(np.asarray(curvature) * self.wheelbase))

    def steering_pwm(self, steering) -> int:
        """Steering [-100, 100] -> receiver pulse width, integer microseconds (what the lap log stores)."""
        return round(float(self.calibration.to_pwm(steering)))

    def throttle_pwm(self, throttle) -> int:
        t = float(np.clip(throttle, 0.0, 1.0))
        return round(self.throttle_neutral_us + t * (self.throttle_full_us - self.throttle_neutral_us))

    def throttle_from_pwm(self, pwm) -> float:
        return float(np.clip((pwm - self.throttle_neutral_us) / (self.throttle_full_us - self.throttle_neutral_us), 0, 1))

    def target_speed(self, throttle) -> float:
        return float(np.clip(throttle, 0.0, 1.0)) * self.max_speed

    # --- dynamics ------------------------------------------------------------------------------
    def step(self, st: CarState, steering: float, throttle: float, dt: float) -> CarState:
        """Advance the state by `dt` seconds under a command (exact arcs for a constant wheel angle)."""
        target = float(self.wheel_angle(steering))
        rate = math.radians(self.steering_rate_deg_s) * dt
        wa = st.wheel_angle + float(np.clip(target - st.wheel_angle, -rate, rate))
        v_target = self.target_speed(throttle)
        a = 1.0 - math.exp(-dt / self.speed_time_constant)
        v = st.speed + (v_target - st.speed) * a
        v_mid = 0.5 * (st.speed + v)
        dist = v_mid * dt
        k = -math.tan(0.5 * (wa + st.wheel_angle)) / self.wheelbase  # curvature, + = left
        h = st.heading
        if abs(k) < 1e-9:
            x, y = st.x + dist * math.cos(h), st.y + dist * math.sin(h)
            h2 = h
        else:
            h2 = h + k * dist
            x = st.x + (math.sin(h2) - math.sin(h)) / k
            y = st.y - (math.cos(h2) - math.cos(h)) / k
        h2 = (h2 + math.pi) % (2 * math.pi) - math.pi
        return CarState(x, y, h2, v, wa)

    def footprint(self, st: CarState) -> tuple[np.ndarray, float, float]:
        """The car's rectangle: (centre xy, half length, half width), axes along the heading."""
        c = (self.length / 2 - self.rear_overhang)
        return (np.array([st.x + c * math.cos(st.heading), st.y + c * math.sin(st.heading)]),
                self.length / 2, self.width / 2)

    def corners(self, st: CarState) -> np.ndarray:
        """(4, 2) corners of the footprint (front-left, front-right, rear-right, rear-left)."""
        ctr, hl, hw = self.footprint(st)
        ch, sh = math.cos(st.heading), math.sin(st.heading)
        f, lft = np.array([ch, sh]), np.array([-sh, ch])
        return np.array([ctr + hl * f + hw * lft, ctr + hl * f - hw * lft, ctr - hl * f - hw * lft,
                         ctr - hl * f + hw * lft])

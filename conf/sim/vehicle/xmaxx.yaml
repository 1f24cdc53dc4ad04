# The paper's scaled vehicle: a 1/6-scale Traxxas X-Maxx (approximate dimensions), as a kinematic bicycle.
# Every number is checked on load (finite, in range): the limits are in docs/deploy.md.
name: xmaxx
wheelbase: 0.52          # m, rear axle to front axle
length: 0.78             # m, bumper to bumper (the footprint that moves cones)
width: 0.54              # m
rear_overhang: 0.13      # m, rear axle to rear bumper
max_steering_deg: 30     # wheel angle at steering +-100
steering_rate_deg_s: 400 # servo slew rate
max_speed: 3.0           # m/s at throttle 1.0 (speed = throttle * max_speed)
speed_time_constant: 0.35  # s, first-order lag of speed to the throttle's target
# receiver PWM: the same PwmCalibration the editor reads back from the lap log
calibration: {left_us: 1100, center_us: 1520, right_us: 1940}
throttle_pwm: {neutral_us: 1500, full_us: 2000}   # throttle 0 -> neutral, 1 -> full forward

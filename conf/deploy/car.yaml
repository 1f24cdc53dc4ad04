# The real car: a 1/6-scale X-Maxx with a ZED (OpenCV, side-by-side 1344x376) and an Arduino Mega on USB
# serial speaking hmt's line protocol (docs/deploy.md).
name: xmaxx
track: five_zone          # written into the lap logs' attributes
direction: ccw            # the direction driven in this session (cw | ccw), written into the lap log
camera:
  device: 0               # OpenCV device index or path (a side-by-side video file works too)
  width: 1344
  height: 376
  frame_rate: 15
  max_failed_reads: 5     # this many failed camera reads in a row end the run (one is skipped: neutral throttle)
arduino:
  port: /dev/ttyACM0
  baudrate: 115200
  max_age_ms: 100         # a receiver reading older than this is not used (neutral); must exceed 1000 / rate_hz
rate_hz: 15               # loop rate
calibration: {left_us: 1100, center_us: 1520, right_us: 1940}   # steering PWM (the editor reads it back)
throttle_pwm: {neutral_us: 1500, full_us: 2000}

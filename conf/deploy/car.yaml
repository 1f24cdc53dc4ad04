# The real car: a 1/6-scale X-Maxx with a ZED (OpenCV, side-by-side 1344x376) and an Arduino Mega on USB
# serial running firmware/ and speaking the framed protocol of docs/protocol.md (docs/deploy.md).
name: xmaxx
track: five_zone          # written into the lap logs' attributes
direction: ccw            # the direction driven in this session (cw | ccw), written into the lap log
camera:
  device: 0               # OpenCV device index or path (a side-by-side video file works too)
  width: 1344
  height: 376
  frame_rate: 15
  max_failed_reads: 5     # this many failed camera reads in a row end the run (one is skipped: neutral throttle)
  max_frame_age_ms: 150   # autonomous: a command from a frame older than this goes out with neutral throttle
arduino:
  port: /dev/ttyACM0
  baudrate: 115200
  max_age_ms: 100         # a receiver reading older than this is not used (neutral); must exceed 1000 / rate_hz
  board_id: null          # the board id the firmware must report (null: any; BOARD_ID in firmware/Makefile)
  handshake_s: 3.0        # the handshake at open (the Mega resets when the port opens: its bootloader ~1 s)
  stall_ms: 100           # autonomous: no command from the loop for this long -> the host sends neutral throttle
start_mode: manual        # the car starts in manual (the board too, after every reset); `recording` requests
                          # recording at once (a data session: the human drives); autonomous is never a start
mode_request:             # what changes the mode (the board must acknowledge it): the run's `mode` is what
  source: switch          # switch (the transmitter's aux channel, on D2) | key (stdin: e + Enter / m + Enter) | none
  engage_above_us: 1700   # aux above: request `mode` (autonomous only after the switch was seen released)
  release_below_us: 1300  # aux below: request manual
intent_channel:           # the transmitter's intent channel (on D3; a 3-position switch or a momentary lever):
  left_below_us: 1300     # autonomous on a track with forks: a move to at or below this queues `left` for the
  right_above_us: 1700    # next fork, to at or above this `right`; back to the middle before the next one;
                          # null: no intent channel (a channel that never pulses does nothing either)
rate_hz: 15               # loop rate
calibration: {left_us: 1100, center_us: 1520, right_us: 1940}   # steering PWM (the editor reads it back)
throttle_pwm: {neutral_us: 1500, full_us: 2000}

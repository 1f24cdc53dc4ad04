# hmt drive [platform=sim|car] [mode=autonomous|recording|manual] [pilot=expert|<checkpoints>]
# One drive loop: source (camera) -> pilot -> actuator. On `sim` the simulator is the source and the
# actuator and the expert stands in for the driver with the transmitter; on `car` it is the ZED and the
# Arduino (deploy/car.yaml, docs/deploy.md).
defaults:
  - deploy: car
  - zoo: paper              # the classifier and the servant of each task (conf/zoo/: paper | lean)
  - override hydra/job_logging: stdout
  - _self_
platform: sim             # sim | car
mode: autonomous          # manual | recording | autonomous
pilot: expert             # expert (simulator only) | deploy bundle (hmt export; onnxruntime, no torch) |
                          # folder of checkpoints (mcn + servants) | one servant's .safetensors
pilot_throttle: 0.5       # throttle of a servant driving alone (PilotNet)
smoothing: null           # steering low-pass of every servant: null keeps each checkpoint's (trainer.smoothing); 0 turns it off;
                          # {srn_zone5: 0.2, ...}: those servants' (the others keep theirs)
handover: null            # frames from a task switch on in which the outgoing and the incoming servant share the steering
                          # (Dispatcher); auto: the value evaluate fitted (a checkpoint folder's handover.json, a
                          # bundle's own); null: a bundle's own, a hard switch (0) for checkpoints
task_filter: null         # the MCN's probabilities filtered over time (Dispatcher): the probability the task stays from one
                          # frame to the next; auto: evaluate's fit (task_filter.json, a bundle's own); null: a bundle's own, 0 (off) for checkpoints
threads: 1                # a bundle pilot: onnxruntime intra-op threads per network (docs/deploy.md: a 4-core ARM board)
providers: null           # a bundle pilot: onnxruntime execution providers, preferred first (null: CPU; a Jetson:
                          # [TensorrtExecutionProvider, CUDAExecutionProvider, CPUExecutionProvider])
eager: true               # car: every servant encodes every frame (constant latency, no catch-up at a task switch)
fuse: true                # checkpoints: the live step runs the first layers that its models share (the same kernels
                          # and strides: zoo=lean's convolutions) in one call for all of them (docs/performance.md)
warm: null                # eager=false: also encode, every frame, the servants of the tasks the MCN gives at least this
                          # probability (e.g. 0.05): most switches find their servant warm, implausible ones cost nothing
intents: null             # a track with forks (docs/tracks.md#forks): the route at each fork passage, in driving
                          # order ([swerve, left, any, ...]) or random; the hierarchy's decision engine follows them
                          # (hmt_core.decision), the expert drives them (recording, pilot=expert)
destination: null         # or a route / named segment that the planner turns into such a queue
out_dir: data/drive       # recording mode: lap logs go here
max_seconds: 0            # stop after this long (simulated time on sim, wall time on the car); 0: no limit
profile: true             # print per-part timing at the end
monitor:                  # the live page (docs/view.md): frames, the MCN, commands, timing, faults, mode buttons
  enabled: false          # monitor.enabled=true (or monitor=true) serves it while the loop runs, from its own thread
  host: 127.0.0.1         # loopback only; listening beyond this machine needs an explicit monitor.host=0.0.0.0
  port: 8765              # 0: any free port (printed at start, with the token that mode changes need)
sim:
  track: five_zone
  direction: ccw
  laps: 1                 # stop after this many laps; 0: run until max_seconds / Ctrl-C
  seed: 0
  randomize: false
  vehicle: xmaxx
  camera: zed
  frame_rate: null
plugins: null
hydra:
  output_subdir: null
  run:
    dir: .

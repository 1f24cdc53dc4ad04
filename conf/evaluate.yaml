# hmt evaluate checkpoints=<folder of <model>.safetensors> [data=...] [closed_loop.laps=3]
#   [experiment=demo (default)|quality|paper: the laps of that demo configuration]
# The held-out laps are the data config's test split (the same split training used: give the same
# data.* lap counts, or the same experiment; a mismatch with the laps the MCN was tested on is warned).
# A test set no training saw at all: laps of another simulator seed, every one held out:
#   data.seed=1 data.train_laps_per_direction=0 data.val_laps_per_direction=0 data.test_laps_per_direction=24
# (data.seed=[1,2,3]: the laps of three seeds, 24 per direction each, in one report)
# Tracks no model saw: tracks=[tracks/gen/gen_s0_000.yaml,tracks/gen/gen_s0_001.yaml] (docs/tracks.md)
defaults:
  - paths: default
  - data: sim
  - tracking: mlflow
  - zoo: paper              # the classifier and the servant of each task (conf/zoo/: paper | lean)
  - _self_
  - experiment: demo         # the laps of the demo (whose checkpoints are the default below)

checkpoints: ${paths.output_dir}/demo/checkpoints
baseline: pilotnet          # null: no baseline
baseline_throttle: 0.5
handover: 0                # frames from a task switch on in which the outgoing and the incoming servant share the steering
                           # (Dispatcher); 0: the paper's hard switch; auto: the value that steers the validation laps best
task_filter: 0              # the MCN's probabilities filtered over time (Dispatcher): the probability that the task stays
                            # from one frame to the next (0: off, the paper's per-frame choice); auto: the value whose
                            # choices are right on the most validation frames (saved as task_filter.json beside the checkpoints)
smoothing: null             # steering low-pass of every servant: null keeps each checkpoint's; 0 compares without it;
                            # {srn_zone5: 0.2, ...}: those servants' (the others keep theirs)
out_dir: null               # null: <checkpoints>/../report
tracks: null                # the held-out-track benchmark: [name or file, ...] (bundled or `hmt sim generate`'s);
                           # drives the checkpoints closed loop on each (closed_loop.laps/directions/seed),
                           # prints laps clean, cones, MCN accuracy, steering MSE vs the expert per track and
                           # direction (<out_dir or checkpoints/../report/tracks>/tracks.md); no offline scoring
plugins: null
closed_loop:
  enabled: true
  track: ${data.track}
  laps: 3                   # per direction; the paper's criterion: three consecutive clean laps each way
  directions: [cw, ccw]
  seed: 1
  video: true
  baseline: true            # drive PilotNet too
  intents: null             # a track with forks (docs/tracks.md#forks): the route to take at each fork passage, in
                            # driving order ([swerve, left, any, ...]), or random (a seeded draw per passage); the
                            # hierarchy's decision engine follows them (hmt_core.decision), PilotNet cannot
  destination: null         # or a route / named segment that the engine's planner turns into such a queue
  randomize: false          # drive under the simulator's domain randomization (lighting, floor, cone shades, camera pitch)
  attribution: false        # where the closed-loop error lies: each run's frames also go through the other pilots
                            # (the hierarchy routed by the true zone, PilotNet; the hierarchy on PilotNet's run),
                            # and the error is split by misrouted frames, zone boundaries and the low-pass (slower)
  workers: 1                # tracks=[...]: this many tracks driven at once, one process each (the same runs)
  zone_routed: false        # tracks=[...]: also drive pilot `zone_routed`, the same servants, handover, filter and per-task
                            # throttle routed by each frame's true zone (a perfect MCN): whether the MCN or the servants
                            # lose a track
expert_reference:           # offline against the noise-free expert (hmt_core.evaluate.reference): each servant on its
  laps: 0                   # zone's frames of this many fresh laps each way (closed_loop.track, driven as a recording
  seed: 101                 # is, at this simulator seed, which no recorded data uses); 0: off
hydra:
  output_subdir: null
  run:
    dir: ${paths.output_dir}/evaluate/${now:%Y-%m-%d_%H-%M-%S}

# hmt sim generate [n=10] [seed=0] [out=tracks/generated] [lane_width=[1.3,1.6]] [min_radius=1.4] ...
# Writes `n` closed cone tracks <out>/<prefix>_s<seed>_<k>.yaml in the track schema (docs/tracks.md): the
# registered driving tasks' pieces (each plugin says how its task's piece is drawn: hook
# hmt_segment_generators) in random order with random geometry, each checked by the track validator and
# the vehicle's drivability check. The same seed writes byte-identical files. A non-empty `out` is refused
# unless overwrite=true. Drive one with `hmt sim track=<file>`, `hmt drive sim.track=<file>`, or benchmark
# checkpoints on several with `hmt evaluate tracks=[...]`.
defaults:
  - override hydra/job_logging: stdout
  - _self_
n: 10                     # tracks to write
seed: 0                   # track k comes from numpy's default_rng([seed, k])
out: tracks/generated     # folder to write into (made if missing)
overwrite: false          # write into a folder that holds files already (same names are replaced)
prefix: gen               # file names: <prefix>_s<seed>_<k>.yaml
vehicle: xmaxx            # conf/sim/vehicle/<name>.yaml or a path: its width and turning radius bound the track
tasks: null               # the driving tasks (names or ids) on the tracks; null: every task a plugin generates
lane_width: [1.3, 1.6]    # m, [low, high] (or one number): drawn per track; must leave the car room
min_radius: 1.4           # m, the tightest arc (>= 1.1 x the vehicle's minimum turning radius)
max_radius: 12.0          # m, the widest arc
straight: [1.5, 6.0]      # m, a straight's length [low, high] (closing the loop may stretch one to 1.5 x high)
pieces: [7, 11]           # pieces (one driving task each) per track [low, high]; at least one per task
cone_spacing: 0.7         # m between cones along each row
cone_radius: 0.06         # m
max_tries: 400            # draws per track before giving up (one line naming what failed)
ranges: null              # a task's own draws narrowed, {task: {key: [low, high]}}, e.g.
                          # '{tight_turn: {radius: [1.25, 1.5]}}' (the keys each task's generator reads: docs/tracks.md)
progress: true
plugins: null
hydra:
  output_subdir: null
  run:
    dir: .

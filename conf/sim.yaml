# hmt sim [laps=2] [track=five_zone|path/to/track.yaml] [out_dir=data/laps] [randomize=true]
# Records `laps` laps clockwise and `laps` counter-clockwise with the expert driver, one hmt-lap file per
# lap (ground-truth zones). Laps whose file exists are skipped: reruns reuse data, nothing is overwritten.
defaults:
  - override hydra/job_logging: stdout
  - _self_
track: five_zone          # a bundled track (conf/sim/track/<name>.yaml, or a plugin's) or a path to a YAML file
vehicle: xmaxx            # conf/sim/vehicle/<name>.yaml or a path
camera: zed               # conf/sim/camera/<name>.yaml or a path
laps: 2                   # per direction
directions: [cw, ccw]
seed: 0
frame_rate: null          # null: the camera's rate (15 fps)
randomize: false          # seeded domain randomization (brightness, cone shades, noise, floor texture)
out_dir: data/laps
progress: true
profile: true             # print the drive loop's per-part timing (p50, p99)
plugins: null
hydra:
  output_subdir: null
  run:
    dir: .

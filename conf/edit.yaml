# hmt edit input=data/laps output=data/frames [zone_spec=zones.yaml] [key=value ...]
# The post-processing editor: every hmt-lap log of `input` -> one hmt-frames file in `output`
# (<lap name>.frames.h5). Steering PWM -> [-100, 100], frames -> 6x94x168, zone labels checked.
# Inputs are never modified; outputs are written atomically; a rerun reuses outputs made from the same
# lap with the same settings. Formats (and the zone-spec file): docs/lap-log.md.
defaults:
  - override hydra/job_logging: stdout
  - _self_
input: ???                # a folder of lap logs, one lap log, or a list: input=[a.h5,b.h5]
output: ???               # the folder for the hmt-frames files (created if needed)
calibration: null         # null: each lap's own pwm_calibration attribute. Or {left_us: 1000, center_us: 1500,
                          # right_us: 2000} for every lap, or {<vehicle>: {left_us: .., center_us: .., right_us: ..}}
zone_spec: null           # a YAML file of zone frame ranges per lap (overrides the log's labels where it says)
allow_unlabelled: false   # keep frames whose zone is -1 (the classifier dataset skips them) instead of refusing
overwrite: false          # replace outputs that exist but were made from another lap or other settings
compression: lzf          # lzf | gzip | null (hmt-frames chunk compression)
progress: true
plugins: null
hydra:
  output_subdir: null
  run:
    dir: .

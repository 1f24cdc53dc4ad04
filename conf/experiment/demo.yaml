# @package _global_
# The one-command demo's schedule (hmt demo): the paper's Table 1 shape, scaled down for a 2-core
# CPU (its run times and figures: docs/results.md, "demo"). Base laps are totals (half clockwise, half
# counter-clockwise); as in the paper, the SRNs of zones 1, 4 and 5 train on 8 base laps.
schedule:
  name: demo          # the demo writes runs/demo
  scale: 1.0          # multiplies every model's epochs
  lap_scale: 1.0      # multiplies base laps (and the recorded laps of data.*_laps_per_direction below)
  models:
    mcn:       {base_laps: 8, epochs: 10}
    srn_zone1: {base_laps: 8, epochs: 12}
    srn_zone2: {base_laps: 8, epochs: 25}
    srn_zone3: {base_laps: 8, epochs: 10}
    srn_zone4: {base_laps: 8, epochs: 8}
    srn_zone5: {base_laps: 8, epochs: 8}
    pilotnet:  {base_laps: 8, epochs: 6}
data:
  train_laps_per_direction: 4
  val_laps_per_direction: 1   # early stopping and the kept epoch; the test laps are only seen at the end
  test_laps_per_direction: 2
trainer:
  segment_len: 48
  smoothing: auto     # each servant's steering low-pass, fitted on the validation laps (0 where it does not help)
  grad_clip: 5        # max gradient norm, as experiment=quality (docs/training.md)
  scheduler:
    name: cosine
  augment:
    mirror: 0.5
  early_stopping:
    patience: 4

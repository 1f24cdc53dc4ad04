# @package _global_
# The decision engine on a track that forks (docs/tracks.md#forks, docs/results.md "forks"): the demo's
# schedule on the bundled fork track, whose recorded laps take the straight or the swerve route at random
# (seeded), so that the MCN learns both as options at the split; closed loop with a random intent per fork
# passage (seeded), 10 laps each way: the table of intended against taken routes, the hierarchy and PilotNet.
#   hmt demo experiment=fork
schedule:
  name: fork          # the demo writes runs/fork
  scale: 1.0
  lap_scale: 1.0
  models:
    mcn:       {base_laps: 8, epochs: 10}
    srn_zone1: {base_laps: 8, epochs: 12}
    srn_zone2: {base_laps: 8, epochs: 25}
    srn_zone3: {base_laps: 8, epochs: 10}
    srn_zone4: {base_laps: 8, epochs: 8}
    srn_zone5: {base_laps: 8, epochs: 8}
    pilotnet:  {base_laps: 8, epochs: 6}
data:
  track: fork
  train_laps_per_direction: 4
  val_laps_per_direction: 1   # the kept epoch, the low-pass and the option thresholds
  test_laps_per_direction: 2
closed_loop:
  track: fork
  laps: 10
  intents: random
trainer:
  segment_len: 48
  smoothing: auto
  grad_clip: 5
  scheduler:
    name: cosine
  augment:
    mirror: 0.5
  early_stopping:
    patience: 4

# @package _global_
# The decision engine on a track that forks (docs/tracks.md#forks, docs/results.md "forks"): the demo's
# schedule on the bundled fork track, whose recorded laps take the straight and the swerve route in turn
# (so both are in every split, both ways); the classifier is `mcn_options`, the MCN with an option head trained on the recorded option
# sets, so that it names both routes' tasks at the split; closed loop with a random intent per fork
# passage (seeded), 10 laps each way: the table of intended against taken routes, the hierarchy and PilotNet.
#   hmt demo experiment=fork
# (then drive or export its checkpoints with classifier=mcn_options)
classifier: mcn_options
schedule:
  name: fork          # the demo writes runs/fork
  scale: 1.0
  lap_scale: 1.0
  models:
    mcn_options: {base_laps: 12, epochs: 10}
    srn_zone1: {base_laps: 8, epochs: 12}
    srn_zone2: {base_laps: 12, epochs: 40, trainer: {zone_margin: 32}}
    # the swerve is on every other lap: all 12 training laps; and the 32 frames either side of its runs: at
    # the fork the intent hands SRN 2 the car as soon as the MCN names both routes, which the option labels
    # place 3.5 m before the split (OPTION_LOOKAHEAD + LABEL_LOOKAHEAD; ~31 frames at the straightaway's
    # 1.7 m/s and 15 fps), so it must drive the approach, and turn in where the expert does
    srn_zone3: {base_laps: 12, epochs: 30}   # one short tight turn a lap (30 frames): 8 laps x 10 epochs underfit
    srn_zone4: {base_laps: 8, epochs: 12, trainer: {scheduler: {warmup_epochs: 1}}}
    # SRN 4 without the warm-up stalled here (train and validation MSE 600-700 over 8 epochs: a constant
    # output, as PilotNet's in experiment=quality); its first epoch now runs at a tenth of the learning rate
    srn_zone5: {base_laps: 8, epochs: 8}
    pilotnet:  {base_laps: 8, epochs: 6}
data:
  track: fork
  train_laps_per_direction: 6
  val_laps_per_direction: 2   # the kept epoch, the low-pass and the option thresholds (both routes)
  test_laps_per_direction: 2
closed_loop:
  track: fork
  laps: 10
  intents: random
trainer:
  label_lead: 1     # the servants steer as the expert does a frame later, without its hands' lag
                    # (docs/training.md "Label lead"): this experiment is judged closed loop, at the fork
  segment_len: 48
  smoothing: auto
  grad_clip: 5
  scheduler:
    name: cosine
  augment:
    mirror: 0.5
  early_stopping:
    patience: 6

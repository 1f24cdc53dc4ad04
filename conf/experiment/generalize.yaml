# @package _global_
# Tracks never seen (docs/tracks.md, docs/results.md "tracks never seen"): the hierarchy and PilotNet train
# on 4 generated tracks (domain randomization on: data across tracks) and are tested on 10 other generated
# tracks that no training saw (their laps are all test laps), and on the bundled five-zone track, which
# none of them trained on either (closed loop here; offline with data.test_tracks=[five_zone]).
#   hmt demo experiment=generalize                      # record, train the seven models, evaluate, drive
#   hmt evaluate experiment=generalize checkpoints=runs/generalize/checkpoints 'tracks=${data.test_tracks}'
# Sized for a 2-core CPU: every model trains on all 16 training laps (2 per direction on each track) for a
# few epochs; 1 validation lap per direction per track picks the kept epoch and the low-pass.
schedule:
  name: generalize    # the demo writes runs/generalize
  scale: 1.0
  lap_scale: 1.0
  models:
    mcn:       {base_laps: 16, epochs: 5}
    srn_zone1: {base_laps: 16, epochs: 5}
    srn_zone2: {base_laps: 16, epochs: 8}
    srn_zone3: {base_laps: 16, epochs: 5}
    srn_zone4: {base_laps: 16, epochs: 5}
    srn_zone5: {base_laps: 16, epochs: 5}
    pilotnet:  {base_laps: 16, epochs: 4}
data:
  track:        # training (and validation) tracks
    - {generated: 4, seed: 1000, tasks: [straightaway, swerve, tight_turn, gradual_turn, chicane]}
  test_tracks:  # every lap of these is a test lap
    - {generated: 10, seed: 2000, tasks: [straightaway, swerve, tight_turn, gradual_turn, chicane]}
  randomize: auto               # on: more than one training track
  test_randomize: false         # the plain test; true: the same tracks under randomization
  keep_laps: false              # a randomized lap's raw log is ~0.8 GB: keep only the frames files
  train_laps_per_direction: 2
  val_laps_per_direction: 1
  test_laps_per_direction: 1
closed_loop:
  track: five_zone    # the bundled track, unseen in this training
trainer:
  segment_len: 48
  smoothing: auto
  zone_margin: 10
  grad_clip: 5
  scheduler:
    name: cosine
  augment:
    mirror: 0.5
  early_stopping:
    patience: 4

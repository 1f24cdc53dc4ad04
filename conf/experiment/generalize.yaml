# @package _global_
# Tracks never seen (docs/tracks.md, docs/results.md "tracks never seen"): 60 generated training tracks, one
# lap each way on each (domain randomization on: data across tracks), on the noise-free expert's steering.
# The MCN (the lean one: the paper's at 5x the training time was no better on 12 tracks) reads all 120 laps:
# which task a road is needs many roads (on 6, 12 tracks it named 62%, 72% of the validation frames right).
# The servants and PilotNet read the first 24, the 12 tracks of seed 1000 (a servant's zone is the same task
# on any road: their time grows with the laps); the tight-turn servant also the next 24, 12 tracks whose tight
# turns are drawn nearer the car's limit (r 1.25-1.55 m against 1.4-1.9: the bundled turn, r 1.40 m, was the
# generator's tightest, and where SRN 3 left the lane). 3 other generated tracks are the validation laps (the kept
# epoch and the fits chosen on roads no training saw); 10 more are the test laps; and the bundled five-zone
# track, which none of them trained on either, is driven closed loop (offline with data.test_tracks=[five_zone]).
# The MCN's choice is filtered over time (task_filter: auto, fitted on the validation laps; docs/deploy.md).
# Then DAgger's round (dagger: 1): the trained hierarchy drives the tight-turn servant's 24 tracks, the expert taking the
# wheel off the line, and SRN 3 (the tight-turn servant, where every closed-loop failure was) trains again on its
# 48 base laps and those 48; the first round's checkpoints stay in checkpoints-round0.
#   hmt demo experiment=generalize                      # record, train the seven models, DAgger, evaluate, drive
#   hmt evaluate experiment=generalize checkpoints=runs/generalize/checkpoints 'tracks=${data.test_tracks}'
schedule:
  name: generalize    # the demo writes runs/generalize
  scale: 1.0
  lap_scale: 1.0
  models:           # the MCN on all 120 training laps, the others on the 24 of the first 12 tracks (SRN 3: 24 tracks)
    mcn:       {base_laps: 120, epochs: 10}
    srn_zone1: {base_laps: 24, epochs: 10}
    srn_zone2: {base_laps: 24, epochs: 16}
    srn_zone3: {base_laps: 48, epochs: 10}
    srn_zone4: {base_laps: 24, epochs: 10}
    srn_zone5: {base_laps: 24, epochs: 10}
    pilotnet:  {base_laps: 24, epochs: 10, trainer: {scheduler: {warmup_epochs: 1}}}   # as quality: without it, it stalled at a constant (test MSE = the steering variance)
data:
  track:        # training tracks: 1 lap per direction each (more roads, not more laps of one road); a model's
                # base laps take the tracks in order, so the first 24 are the 12 tracks of seed 1000
    - {generated: 12, seed: 1000, tasks: [straightaway, swerve, tight_turn, gradual_turn, chicane]}
    - {generated: 12, seed: 1200, tasks: [straightaway, swerve, tight_turn, gradual_turn, chicane],
       min_radius: 1.2, ranges: {tight_turn: {radius: [1.25, 1.55]}}}   # tight turns near the car's limit
    - {generated: 36, seed: 1100, tasks: [straightaway, swerve, tight_turn, gradual_turn, chicane]}
  val_tracks:   # every lap of these is a validation lap: the kept epoch and the fits chosen on roads no training saw
    - {generated: 3, seed: 1500, tasks: [straightaway, swerve, tight_turn, gradual_turn, chicane]}
  test_tracks:  # every lap of these is a test lap
    - {generated: 10, seed: 2000, tasks: [straightaway, swerve, tight_turn, gradual_turn, chicane]}
  randomize: auto               # on: more than one training track (the validation tracks too)
  test_randomize: false         # the plain test; true: the same tracks under randomization
  keep_laps: false              # a randomized lap's raw log is ~0.8 GB: keep only the frames files
  train_laps_per_direction: 1
  val_laps_per_direction: 1
  test_laps_per_direction: 0    # the training tracks hold no test laps: the test is on tracks no model saw
  test_track_laps_per_direction: 1
  pilot_laps:                   # DAgger (docs/tracks.md): laps the trained hierarchy drives, the expert taking over off
    tracks: 24                  # the line, on the 24 tracks SRN 3 trains on; checkpoints: the demo gives its first
    models: [srn_zone3]         # round's (by hand: data.pilot_laps.checkpoints=runs/generalize/checkpoints-round0)
dagger: 1             # the demo's DAgger round: the trained hierarchy drives SRN 3's 24 tracks (data.pilot_laps below),
                      # the tight-turn servant trains again with those laps (docs/results.md "DAgger")
dagger_trainer:       # ... with the weights averaged over 2 epochs: its validation curve jumps from epoch to epoch; chosen
  ema_epochs: 2       # on the 10 closed-loop validation tracks (seed 1600) against the raw weights
classifier: lean_mcn  # the MCN of zoo=lean, with the paper's servants
task_filter: auto     # evaluate fits it on the validation tracks (task_filter.json beside the checkpoints)
closed_loop:
  track: five_zone    # the bundled track, unseen in this training
trainer:
  target: expert      # the simulator's noise-free steering (docs/training.md): closed loop scores against it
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

# @package _global_
# experiment=quality_expert, then one round of DAgger for the swerve's and the chicane's servants (docs/tracks.md,
# "Laps the network drives"): the trained hierarchy drives 10 laps each way on the bundled track, the expert taking
# the wheel off the line, every frame labelled with the noise-free expert's steering, and SRNs 2 and 5 train again on
# their 20 base laps and those 20, their weights averaged over their last 2 epochs (generalize's round). The laps a
# hierarchy drives are the states the car meets closed loop, which the expert's own laps (training and validation)
# do not show. Its figures, measured once (the recipe was set before any run; nothing was chosen on them):
# docs/results.md ("DAgger on the bundled track", dagger-quality-2026-12-22).
#   hmt demo experiment=quality_dagger               # writes runs/quality-dagger (round 0 in checkpoints-round0)
defaults:
  - quality_expert
  - _self_
schedule:
  name: quality-dagger
data:
  pilot_laps:
    laps_per_direction: 10      # as many laps as the 20 base laps; the demo gives checkpoints (its round 0)
    models: [srn_zone2, srn_zone5]
dagger: 1
dagger_trainer:
  ema_epochs: 2

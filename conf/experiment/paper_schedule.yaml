# @package _global_
# The paper's training schedule (Table 1): base laps (half clockwise, half counter-clockwise) and epochs
# per model. The paper trained on up to 10 laps per direction and tested on 8 held-out laps (4 per
# direction). PilotNet "was trained with the same data set as used for the MCN" (epochs not given: the
# MCN's 100 here).
#   hmt train model=srn_zone5 experiment=paper_schedule                # the paper's scale
#   hmt train model=srn_zone5 experiment=paper_schedule schedule.scale=0.1 schedule.lap_scale=0.4
# schedule.scale multiplies every model's epochs; schedule.lap_scale its base laps (rounded to an even
# number, at least 2) and the recorded train/test laps per direction. An explicit trainer.epochs or
# data.base_laps still wins over the schedule.
schedule:
  name: paper
  scale: 1.0
  lap_scale: 1.0
  models:
    mcn:       {base_laps: 20, epochs: 100}
    srn_zone1: {base_laps: 8, epochs: 200}
    srn_zone2: {base_laps: 20, epochs: 200}
    srn_zone3: {base_laps: 20, epochs: 200}
    srn_zone4: {base_laps: 8, epochs: 300}
    srn_zone5: {base_laps: 8, epochs: 200}
    pilotnet:  {base_laps: 20, epochs: 100}
data:
  train_laps_per_direction: ${hmt.scaled:10,${schedule.lap_scale},1}
  test_laps_per_direction: ${hmt.scaled:4,${schedule.lap_scale},1}
trainer:
  early_stopping:
    patience: null   # the paper ran the scheduled epochs, judging by the loss curve

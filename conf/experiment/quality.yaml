# @package _global_
# The quality bar's configuration (README, "Quality bar"): the paper's Table 1 lap counts at a number of
# epochs a 2-core CPU gets through in about an hour. 10 training laps per direction (20 base laps for the
# MCN, SRN 2, SRN 3 and PilotNet; 8 for SRNs 1, 4 and 5, as in the paper), 1 validation lap per
# direction for early stopping and the kept epoch, 4 held-out test laps per direction that only the
# final evaluation sees (the paper's "four in each direction"); mirror augmentation, a cosine learning
# rate, each SRN trained on its zone's runs widened by 10 frames either side (trainer.zone_margin) and
# each servant's steering low-pass.
#   python -m hmt_core.demo experiment=quality
schedule:
  name: quality       # the demo writes runs/quality
  scale: 1.0
  lap_scale: 1.0
  models:
    mcn:       {base_laps: 20, epochs: 20}
    srn_zone1: {base_laps: 8, epochs: 30}
    srn_zone2: {base_laps: 20, epochs: 40}
    srn_zone3: {base_laps: 20, epochs: 20}
    srn_zone4: {base_laps: 8, epochs: 25}
    srn_zone5: {base_laps: 8, epochs: 25}
    pilotnet:  {base_laps: 20, epochs: 15}
data:
  train_laps_per_direction: 10
  val_laps_per_direction: 1
  test_laps_per_direction: 4
trainer:
  segment_len: 48
  smoothing: auto     # each servant's steering low-pass, fitted on the validation laps (0 where it does not help)
  zone_margin: 10     # each SRN also trains on the 10 frames either side of its zone's runs (the transitions)
  scheduler:
    name: cosine
  augment:
    mirror: 0.5
  early_stopping:
    patience: 10

# @package _global_
# The quality bar's configuration (README, "Quality bar"): the paper's Table 1 lap counts at a number of
# epochs a 2-core CPU gets through in one to two hours. 10 training laps per direction (20 base laps for the
# MCN, SRN 2, SRN 3 and PilotNet; 8 for SRNs 1, 4 and 5, as in the paper), 2 validation laps per
# direction for early stopping, the kept epoch and each servant's low-pass, 8 held-out test laps per
# direction that only the final evaluation sees. The paper tests on four laps each way, but its laps
# are about 3,600 frames and these about 460: four of these hold 88 swerve frames a direction, where
# Table 1 has 2,542 SRN 2 test frames, so one disturbed swerve moved SRN 2's MSE by 5; eight halve
# that. Mirror augmentation, a cosine learning rate, each SRN trained on its zone's runs widened by 10
# frames either side (trainer.zone_margin) and each servant's steering low-pass. PilotNet trains as
# many epochs as the MCN (the same data; as experiment=paper_schedule does). SRNs 4 and 5 train 50
# epochs: on the earlier split 50 took their test MSE from 5.3 to 4.8 and from 8.3 to 7.2, where SRN 3
# at 40 (early stopping on a noisy validation) and SRN 1 at 60 gained nothing or little.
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
    srn_zone4: {base_laps: 8, epochs: 50}
    srn_zone5: {base_laps: 8, epochs: 50}
    pilotnet:  {base_laps: 20, epochs: 20, trainer: {scheduler: {warmup_epochs: 1}}}
    # PilotNet's first epoch runs at a tenth of the learning rate (a warm-up of one epoch; the rate is
    # set per epoch, from lr/10 towards lr over warmup_epochs), then the cosine: its five convolutions and
    # three hidden layers, untrained, can stall in their first steps. In the data-efficiency study, on
    # 8 base laps, without the warm-up its validation MSE was still 122 after 10 epochs; with it, 13.
    # On 20 base laps it costs PilotNet a little (README: the quality run and the study's 20-lap point).
handover: auto        # the dispatcher's handover at a task switch (Dispatcher), fitted on the validation laps by
                      # evaluate (and the data-efficiency study, per point); handover=0 is the paper's hard switch
data:
  train_laps_per_direction: 10
  val_laps_per_direction: 2
  test_laps_per_direction: 8
trainer:
  segment_len: 48
  smoothing: auto     # each servant's steering low-pass, fitted on the validation laps (0 where it does not help)
  zone_margin: 10     # each SRN also trains on the 10 frames either side of its zone's runs (the transitions)
  grad_clip: 5        # max gradient norm: without it SRN 4 on 20 base laps (the data-efficiency study) collapsed in
                      # its first 20 steps to a constant output (test MSE 285; with the clip 4.65)
  scheduler:
    name: cosine
  augment:
    mirror: 0.5
  early_stopping:
    patience: 20      # the trainer's default: with 10, SRN 2 stopped at epoch 16 of 40 (the cosine rate still
                      # high), keeping epoch 6 (counter-clockwise MSE 14.0); with 20 it ran its 40 (9.4)

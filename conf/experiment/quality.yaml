# @package _global_
# The quality bar's configuration: the paper's Table 1 lap counts at a number of epochs a 2-core CPU gets
# through. 10 training laps per direction (20 base laps for the MCN, SRN 2, SRN 3 and PilotNet; 8 for SRNs
# 1, 4 and 5, as in the paper), 2 validation laps per direction, 8 held-out test laps per direction that
# only the final evaluation sees (twice the paper's four: these laps are an eighth of the paper's length).
# Its measured figures, and why each setting is what it is: docs/results.md ("quality bar").
#   hmt demo experiment=quality
schedule:
  name: quality       # the demo writes runs/quality
  scale: 1.0          # multiplies every model's epochs
  lap_scale: 1.0      # multiplies base laps (and the recorded laps of data.*_laps_per_direction below)
  models:             # per model: base laps (half clockwise, half counter-clockwise), epochs, trainer keys
    mcn:       {base_laps: 20, epochs: 20}
    srn_zone1: {base_laps: 8, epochs: 30}
    srn_zone2: {base_laps: 20, epochs: 40}
    srn_zone3: {base_laps: 20, epochs: 20}
    srn_zone4: {base_laps: 8, epochs: 50}
    srn_zone5: {base_laps: 8, epochs: 50}
    pilotnet:  {base_laps: 20, epochs: 20, trainer: {scheduler: {warmup_epochs: 1}}}
    # zoo=lean: a lean model trains as its paper counterpart (its `schedule_as`) unless named here; these
    # epochs were chosen on the validation laps against the counterpart's (docs/results.md, lean-epochs-2026-12-24)
    lean_mcn:       {base_laps: 20, epochs: 20, trainer: {augment: {erase: 0.35}}}  # random erasing: lean-mcn-erase-2026-12-24
    lean_srn_zone1: {base_laps: 8, epochs: 120}
    lean_srn_zone2: {base_laps: 20, epochs: 60}
    lean_srn_zone3: {base_laps: 20, epochs: 30}
    lean_srn_zone4: {base_laps: 8, epochs: 120}  # 80 on lean-epochs-2026-12-24; 120: lean-mcn-erase-2026-12-24
    lean_srn_zone5: {base_laps: 8, epochs: 80}
    # PilotNet as many epochs as the MCN (the same data, as experiment=paper_schedule); its first epoch
    # runs at a tenth of the learning rate (warmup_epochs: from lr/10 towards lr, set per epoch), then the cosine.
expert_reference:     # the report's offline figure against the noise-free expert: each servant and PilotNet on 6 fresh
  laps: 6             # laps each way (simulator seed 101, no recorded data's), which the recorded steering's own noise
                      # does not swamp (hmt_core.evaluate.reference; docs/results.md, "why closed loop is worse");
                      # 6, not 2: on 2 laps a chicane's figure moves by 2x from one seed to the next
handover: auto        # the dispatcher's handover at a task switch (Dispatcher), fitted on the validation laps by
                      # evaluate (and the data-efficiency study, per point); handover=0 is the paper's hard switch
data:
  train_laps_per_direction: 10   # laps recorded per direction for training
  val_laps_per_direction: 2      # early stopping, the kept epoch, each servant's low-pass and the handover fit
  test_laps_per_direction: 8     # held out: only the final evaluation reads them
trainer:
  segment_len: 48     # recurrent servants: consecutive windows per training item
  smoothing: auto     # each servant's steering low-pass, fitted on the validation laps (0 where it does not help)
  zone_margin: 10     # each SRN also trains on the 10 frames either side of its zone's runs (the transitions)
  grad_clip: 5        # max gradient norm before each optimizer step (large first-step gradients can stall a servant)
  scheduler:
    name: cosine      # cosine learning-rate schedule over the epochs
  augment:
    mirror: 0.5       # half the training items mirrored (views flipped and swapped, steering negated)
  early_stopping:
    patience: 20      # epochs without a better val_loss before training stops (the trainer's default)

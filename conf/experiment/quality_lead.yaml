# @package _global_
# experiment=quality with the settings chosen on the simulator's noise-free reference (docs/results.md, "more
# laps for SRNs 1 and 5, shorter segments for SRN 3", servant-variants-2026-12-22): every servant learns the
# steering a frame later (trainer.label_lead), SRNs 1 and 5 train on PilotNet's 20 base laps instead of Table
# 1's 8, and SRN 3 on segments of 16 windows. Chosen on 6 fresh laps each way at simulator seed 7, never on test
# laps; the figures there came from the same settings given on the command line, model by model.
#   hmt demo experiment=quality_lead                 # writes runs/quality-lead
defaults:
  - quality
  - _self_
schedule:
  name: quality-lead
  models:
    srn_zone1: {base_laps: 20}                    # 8 in Table 1: its train loss ended at a third of validation's
    srn_zone3: {trainer: {segment_len: 16}}       # 2 segments a step; 16 made SRNs 2 and 5 worse, so only SRN 3
    srn_zone5: {base_laps: 20}
trainer:
  label_lead: 1       # the simulator's hands lag 1.2 frames (hand_tau 0.08 s at 15 fps): docs/training.md

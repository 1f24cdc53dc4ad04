# @package _global_
# experiment=quality on three times the laps, for zoo=lean: the 20 training laps of experiment=quality and 40
# more at simulator seeds 21, 22 and 23 (data.train_seeds: after the dataset's own, moving no validation or test
# lap), 60 base laps for the MCN, lean SRNs 1, 2, 4 and 5 and PilotNet, each at about the optimizer steps of its
# 20-lap run (epochs x 20/60) but SRN 1 (1.5x that); SRNs 2 and 5 average their weights (trainer.ema_epochs).
# Our laps are an eighth of the paper's length, so Table 1's lap counts give every network an eighth of the
# paper's frames; on 16 fresh laps (simulator seed 11) the MCN and these four servants did better on more laps,
# and so did PilotNet, which trains on the same laps so that the comparison stays fair. SRN 3 did better on
# experiment=quality's 20 and stays there. All chosen on the seed-11 and validation laps, never on test laps
# (docs/results.md: lean-laps-2026-12-25, lean-more-laps-2026-12-25, lean-epochs-ema-2026-12-25, and
# lean-srn2-seeds-2026-12-25, where SRN 2's settings won on their mean over 4 training seeds). It leaves the
# quality bar's own rule (SRNs 1, 4 and 5 on at most 8 base laps, the paper's data-efficiency claim), which
# evaluate's check then marks unmet.
#   hmt demo experiment=quality_laps zoo=lean       # writes runs/quality-laps-lean
defaults:
  - quality
  - _self_
data:
  train_seeds: [21, 22, 23]      # 10 more training laps each way at each seed (train_laps_per_direction)
schedule:
  name: quality-laps
  models:
    lean_mcn: {base_laps: 60, epochs: 7}          # quality: 20 laps, 20 epochs (its random erasing stays)
    lean_srn_zone1: {base_laps: 60, epochs: 24}   # quality: 8 laps, 120 epochs (16 at first: 24 did better on the seed-11 laps)
    lean_srn_zone2: {base_laps: 60, epochs: 20, trainer: {ema_epochs: 2}}   # quality: 20 laps, 60 epochs; the weights averaged
    lean_srn_zone4: {base_laps: 60, epochs: 12}   # quality: 8 laps, 120 epochs (16 did better on the seed-11 laps, past the time bound)
    lean_srn_zone5: {base_laps: 60, epochs: 16, trainer: {ema_epochs: 2}}   # quality: 8 laps, 80 epochs; the weights averaged
    pilotnet: {base_laps: 60, epochs: 15}         # quality: 20 laps, 20 epochs (45 in the records); its warm-up stays

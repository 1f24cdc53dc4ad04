# @package _global_
# experiment=quality with lean SRNs 1, 4 and 5 on every training lap (20 base laps) instead of Table 1's 8, at
# about the same number of steps (epochs x 8/20; SRN 4 at 36, under the training-time bound), and the lean MCN
# on 60 base laps (its 20 and 40 more recorded at simulator seeds 21-23, data.train_seeds) at 7 epochs, about
# the steps of 20 laps at 20, for zoo=lean. The paper cut a servant's base laps "in cases where robust network
# performance was readily evident"; on 16 fresh laps (simulator seed 11) these three were not robust on 8, and
# the MCN named more of those laps' frames right with more laps than with more epochs: all chosen there and on
# the validation laps, never on test laps (docs/results.md, lean-laps-2026-12-25 and lean-mcn-laps-2026-12-25).
# Every other model reads the laps it reads in experiment=quality (the extra laps come after them). It leaves
# the quality bar's own rule (SRNs 1, 4 and 5 on at most 8 base laps, the paper's data-efficiency claim), which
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
    lean_srn_zone1: {base_laps: 20, epochs: 48}   # quality: 8 laps, 120 epochs
    lean_srn_zone4: {base_laps: 20, epochs: 36}   # quality: 8 laps, 120 epochs
    lean_srn_zone5: {base_laps: 20, epochs: 48}   # quality: 8 laps, 80 epochs

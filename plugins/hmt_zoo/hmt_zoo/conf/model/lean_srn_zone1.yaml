# The lean SRN for zone 1, straightaways (issue 26, `zoo=lean`): the paper servant's two convolutions and
# hidden layer, the first convolution 4x4 at stride 4 (its costliest layer; the paper's: 5x5, stride 2),
# narrower throughout. The widths are the finalist of hparams_search=lean_srn_zone1 on validation laps
# (docs/results.md, "the lean zoo": trial #4); its pooling came out at 1 (none). The second convolution's
# 32 kernels (the search's: 24) were chosen on 2026-12-22 on the validation laps of experiment=quality
# (val_loss 4.87 against 5.12: docs/results.md, lean-quality-2026-12-22). The third convolution (32 kernels
# 3x3, stride 1, in place of the no-op pooling) was chosen on 2026-12-24 on the same validation laps: kept
# val_loss 3.63 / 3.78 / 3.68 at seeds 0 / 1 / 2 against 3.84 / 4.96 / 4.44 without it (docs/results.md,
# lean-conv3-2026-12-24). Experiment schedules train it as the paper's `srn_zone1`.
name: lean_srn_zone1
role: servant
task: straightaway
schedule_as: srn_zone1
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, out: 16, kernel: 4, stride: 4}
  - {op: conv2d, out: 32, kernel: 3, stride: 2}
  - {op: conv2d, out: 32, kernel: 3, stride: 1}
  - {op: flatten}
  - {op: linear, out: 16}
  - {op: linear, out: 1}

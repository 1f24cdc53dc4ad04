# The lean SRN for zone 3, tight turns (issue 26, `zoo=lean`): the paper servant's two convolutions and an
# Elman RNN over the 30 past frames, on the zoo's shared stem (12 kernels 4x4, stride 4; the paper's first
# convolution: 24 kernels 5x5, stride 2). Its widths, pooling and cell are the finalist of
# hparams_search=lean_srn_zone3 on validation laps (docs/results.md, "the lean zoo": trial #1, within the
# bound at the search's 8 epochs). The third convolution (16 kernels 3x3, stride 1, before the pooling) was
# chosen on 2026-12-24 on the validation laps of experiment=quality: kept val_loss 1.709 / 1.545 / 1.564
# at seeds 0 / 1 / 2 against 1.830 / 1.712 / 1.692 without it (docs/results.md, lean-conv3-2026-12-24).
# Experiment schedules train it as the paper's `srn_zone3`.
name: lean_srn_zone3
role: servant
task: tight_turn
schedule_as: srn_zone3
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, name: conv1, out: 12, kernel: 4, stride: 4}
  - {op: conv2d, name: conv2, out: 16, kernel: 3, stride: 2}
  - {op: conv2d, name: conv3, out: 16, kernel: 3, stride: 1}
  - {op: maxpool, kernel: 2}
  - {op: flatten}
  - {op: rnn, hidden: 64, frames: 30}
  - {op: linear, out: 1}

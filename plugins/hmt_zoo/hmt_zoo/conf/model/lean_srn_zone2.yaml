# The lean SRN for zone 2, the swerve (issue 26, `zoo=lean`): the paper servant's shape (convolution,
# pooling, a GRU over the 20 past frames) on the zoo's shared stem (12 kernels 4x4, stride 4; the paper's
# first convolution: 24 kernels 5x5, stride 2) and a second, cheap convolution. Its widths, pooling and
# cell are the finalist of hparams_search=lean_srn_zone2 on validation laps (docs/results.md, "the lean
# zoo": trial #2, within the bound at the search's 12 epochs; its pooling came out at 1, none).
# Experiment schedules train it as the paper's `srn_zone2`.
name: lean_srn_zone2
role: servant
task: swerve
schedule_as: srn_zone2
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, name: conv1, out: 12, kernel: 4, stride: 4}
  - {op: conv2d, name: conv2, out: 24, kernel: 3, stride: 2}
  - {op: maxpool, kernel: 1}
  - {op: flatten}
  - {op: rnn, hidden: 16, frames: 20, cell: gru}
  - {op: linear, out: 1}

# The lean SRN for zone 2, the swerve (issue 26, `zoo=lean`): the paper servant's shape (a convolution,
# pooling, a GRU over the 20 past frames) with a strided first convolution and a second, cheap one
# before the pooling, so that the GRU reads a small frame vector. Chosen by hparams_search=lean_srn_zone2
# on validation laps (docs/results.md, "the lean zoo"); experiment schedules train it as `srn_zone2`.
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
  - {op: maxpool, kernel: 2}
  - {op: flatten}
  - {op: rnn, hidden: 32, frames: 20, cell: lstm}
  - {op: linear, out: 1}

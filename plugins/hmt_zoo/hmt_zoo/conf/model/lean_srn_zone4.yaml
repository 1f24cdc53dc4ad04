# The lean SRN for zone 4, gradual turns (issue 26, `zoo=lean`): two convolutions and an LSTM over the 40
# past frames (the paper's history), the first convolution 4x4 at stride 4 (the paper's: 5x5, stride 2),
# narrower throughout. The widths, the pooling and the cell are the finalist of
# hparams_search=lean_srn_zone4 on validation laps (docs/results.md, "the lean zoo": trial #4, within
# the bound at the search's 15 epochs). Experiment schedules train it as the paper's `srn_zone4`.
name: lean_srn_zone4
role: servant
task: gradual_turn
schedule_as: srn_zone4
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, name: conv1, out: 8, kernel: 4, stride: 4}
  - {op: conv2d, name: conv2, out: 16, kernel: 3, stride: 2}
  - {op: maxpool, kernel: 2}
  - {op: flatten}
  - {op: rnn, hidden: 32, frames: 40, cell: lstm}
  - {op: linear, out: 1}

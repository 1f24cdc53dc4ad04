# The lean SRN for zone 4, gradual turns (issue 26, `zoo=lean`): two convolutions and a GRU over the 40
# past frames (the paper's history), the first convolution 4x4 at stride 4, narrower throughout.
# Chosen by hparams_search=lean_srn_zone4 on validation laps (docs/results.md, "the lean zoo");
# experiment schedules train it as `srn_zone4`.
name: lean_srn_zone4
role: servant
task: gradual_turn
schedule_as: srn_zone4
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, name: conv1, out: 12, kernel: 4, stride: 4}
  - {op: conv2d, name: conv2, out: 24, kernel: 3, stride: 2}
  - {op: maxpool, kernel: 2}
  - {op: flatten}
  - {op: rnn, hidden: 32, frames: 40, cell: lstm}
  - {op: linear, out: 1}

# The lean SRN for zone 3, tight turns (issue 26, `zoo=lean`): the paper servant's two convolutions and
# an RNN over the 30 past frames, the first convolution 4x4 at stride 4, narrower throughout.
# Chosen by hparams_search=lean_srn_zone3 on validation laps (docs/results.md, "the lean zoo");
# experiment schedules train it as `srn_zone3`.
name: lean_srn_zone3
role: servant
task: tight_turn
schedule_as: srn_zone3
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, name: conv1, out: 12, kernel: 4, stride: 4}
  - {op: conv2d, name: conv2, out: 24, kernel: 3, stride: 2}
  - {op: maxpool, kernel: 2}
  - {op: flatten}
  - {op: rnn, hidden: 32, frames: 30, cell: lstm}
  - {op: linear, out: 1}

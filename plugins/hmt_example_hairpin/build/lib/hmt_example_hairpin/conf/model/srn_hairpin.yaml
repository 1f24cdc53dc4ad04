# Servant for the hairpin: a near-180-degree turn needs memory of where the turn began, so two
# convolutions and an RNN over 30 past frames, like the paper's tight-turn SRN.
name: srn_hairpin
role: servant
task: hairpin
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, out: 24, kernel: 5, stride: 2}
  - {op: conv2d, out: 36, kernel: 5, stride: 2}
  - {op: maxpool, kernel: 4}
  - {op: flatten}
  - {op: rnn, hidden: 48, frames: 30}
  - {op: linear, out: 1}

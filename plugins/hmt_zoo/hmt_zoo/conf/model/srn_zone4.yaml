# SRN Zone 4, the gradual turn: Zone 2's network with a very deep first convolution (64 kernels)
# and an RNN over a long sequence (40 past frames).
name: srn_zone4
role: servant
task: gradual_turn
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, name: conv1, out: 64, kernel: 5, stride: 2}
  - {op: maxpool, kernel: 4}
  - {op: flatten}
  - {op: rnn, hidden: 64, frames: 40}
  - {op: linear, out: 1}

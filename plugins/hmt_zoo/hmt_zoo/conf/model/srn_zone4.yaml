# SRN Zone 4, the gradual turn: "builds on the Zone 2 SRN by simply including a very deep initial
# convolutional layer" (64 kernels) in front of Zone 2's convolution (24 kernels), and an RNN over a
# long sequence (40 past frames), a GRU as in Zone 2.
name: srn_zone4
role: servant
task: gradual_turn
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, name: conv0, out: 64, kernel: 5, stride: 2}
  - {op: conv2d, name: conv1, out: 24, kernel: 5, stride: 2}
  - {op: maxpool, kernel: 2}
  - {op: flatten}
  - {op: rnn, hidden: 64, frames: 40, cell: gru}
  - {op: linear, out: 1}

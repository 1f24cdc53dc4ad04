# SRN Zone 5, the chicane: the first convolution (24 kernels) splits. One branch feeds an RNN over the
# 40 past frames (primary cones, directly in the car's path); the other a second convolution
# (36 kernels, larger receptive field: secondary cones further down the scene) with its own RNN.
# The two memory states (GRUs, as in Zone 2) are concatenated into a fully connected layer of 100
# nodes, then the output.
name: srn_zone5
role: servant
task: chicane
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, name: conv1, out: 24, kernel: 5, stride: 2}
  - {op: maxpool, name: pool_a, kernel: 4}
  - {op: flatten, name: flat_a}
  - {op: rnn, name: rnn_a, hidden: 64, frames: 40, cell: gru}
  - {op: conv2d, name: conv2, from: conv1, out: 36, kernel: 5, stride: 2}
  - {op: maxpool, name: pool_b, kernel: 2}
  - {op: flatten, name: flat_b}
  - {op: rnn, name: rnn_b, hidden: 64, frames: 40, cell: gru}
  - {op: concat, name: memory, from: [rnn_a, rnn_b]}
  - {op: linear, name: fc, out: 100}
  - {op: linear, name: out, out: 1}

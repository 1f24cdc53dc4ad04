# SRN Zone 3, tight turns: Zone 2's network plus a second convolution, with an RNN over 30 past
# frames on the second convolution's output.
name: srn_zone3
role: servant
task: tight_turn
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, name: conv1, out: 24, kernel: 5, stride: 2}
  - {op: conv2d, name: conv2, out: 36, kernel: 5, stride: 2}
  - {op: maxpool, kernel: 2}
  - {op: flatten}
  - {op: rnn, hidden: 64, frames: 30}
  - {op: linear, out: 1}

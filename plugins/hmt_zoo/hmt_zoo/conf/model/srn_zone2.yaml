# SRN Zone 2, the swerve: one convolution and state memory, an RNN over the 20 past frames ("20 frames
# in the past tense proving optimal"), then the output. The paper does not name the cell; a GRU
# (cell: gru) beat the Elman cell here on the quality configuration (docs/training.md).
name: srn_zone2
role: servant
task: swerve
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, name: conv1, out: 24, kernel: 5, stride: 2}
  - {op: maxpool, kernel: 4}
  - {op: flatten}
  - {op: rnn, hidden: 64, frames: 20, cell: gru}
  - {op: linear, out: 1}

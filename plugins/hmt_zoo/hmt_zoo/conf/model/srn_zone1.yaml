# SRN Zone 1, straightaways: "a simple network". Two convolutions, a fully connected layer of 50 nodes,
# the output. The hidden layer is for a straightaway's first frames, where the car comes out of a turn
# and the steering unwinds: a linear read-out of the convolutions misses them (docs/training.md,
# "The zoo's servants").
name: srn_zone1
role: servant
task: straightaway
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, out: 24, kernel: 5, stride: 2}
  - {op: conv2d, out: 36, kernel: 5, stride: 2}
  - {op: maxpool, kernel: 2}
  - {op: flatten}
  - {op: linear, out: 50}
  - {op: linear, out: 1}

# SRN Zone 1, straightaways: "a simple network". Two convolutions, one fully connected output.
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
  - {op: linear, out: 1}

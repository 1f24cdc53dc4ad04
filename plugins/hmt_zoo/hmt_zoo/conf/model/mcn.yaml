# Master Classifier Network: the 6-channel stereo frame -> one logit per registered driving task.
# Three strided convolutions and the model's one fully connected layer (the output).
name: mcn
role: classifier
input: [6, 94, 168]
layers:
  - {op: normalize}
  - {op: conv2d, out: 24, kernel: 5, stride: 2}
  - {op: conv2d, out: 36, kernel: 5, stride: 2}
  - {op: conv2d, out: 48, kernel: 3, stride: 2}
  - {op: maxpool, kernel: 2}
  - {op: flatten}
  - {op: dropout, p: 0.3}
  - {op: linear, out: tasks}

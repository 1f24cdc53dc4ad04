# The lean MCN (issue 26, `zoo=lean`): the MCN's shape (strided convolutions, one pooling, the one fully
# connected output) at a fraction of its cost per live step. The first convolution, the costliest layer
# of every model that reads the full 6x94x168 frame, takes 12 kernels of 4x4 at a stride of 4 (the paper MCN:
# stride 2, 24 kernels, 13.3 M MACs alone). Chosen by hparams_search=lean_mcn on validation laps
# (docs/results.md, "the lean zoo"); experiment schedules train it as the paper's `mcn`.
name: lean_mcn
role: classifier
schedule_as: mcn
input: [6, 94, 168]
layers:
  - {op: normalize}
  - {op: conv2d, out: 12, kernel: 4, stride: 4}
  - {op: conv2d, out: 24, kernel: 3, stride: 2}
  - {op: conv2d, out: 32, kernel: 3, stride: 2}
  - {op: maxpool, kernel: 2}
  - {op: flatten}
  - {op: dropout, p: 0.3}
  - {op: linear, out: tasks}

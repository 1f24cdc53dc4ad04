# The lean SRN for zone 5, the chicane (issue 26, `zoo=lean`): the paper servant's two branches off the
# first convolution (one RNN on the near cones, one on a second convolution's wider view), each over the
# 40 past frames, concatenated into a fully connected layer. The first convolution is the zoo's shared
# stem (12 kernels 4x4, stride 4); the pooling, widths and cells are the finalist of
# hparams_search=lean_srn_zone5 on validation laps (docs/results.md, "the lean zoo": trial #4). The dropout
# before the fully connected layer was added on 2026-12-22, chosen on the validation laps of experiment=quality
# (val_loss 3.22 against 3.57; weight decay instead: 4.25; docs/results.md, lean-quality-2026-12-22).
# Experiment schedules train it as the paper's `srn_zone5`.
name: lean_srn_zone5
role: servant
task: chicane
schedule_as: srn_zone5
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, name: conv1, out: 12, kernel: 4, stride: 4}
  - {op: maxpool, name: pool_a, kernel: 2}
  - {op: flatten, name: flat_a}
  - {op: rnn, name: rnn_a, hidden: 32, frames: 40, cell: lstm}
  - {op: conv2d, name: conv2, from: conv1, out: 16, kernel: 3, stride: 2}
  - {op: maxpool, name: pool_b, kernel: 2}
  - {op: flatten, name: flat_b}
  - {op: rnn, name: rnn_b, hidden: 16, frames: 40, cell: lstm}
  - {op: concat, name: memory, from: [rnn_a, rnn_b]}
  - {op: dropout, name: drop, p: 0.3}
  - {op: linear, name: fc, out: 16}
  - {op: linear, name: out, out: 1}

# The lean MCN (issue 26, `zoo=lean`): the MCN's shape (strided convolutions, the one fully connected
# output) at a fraction of its cost per live step. The first convolution, the costliest layer of every
# model that reads the full 6x94x168 frame (the paper MCN's: 24 kernels 5x5 at stride 2, 13.3 M MACs), is
# the zoo's shared stem: 12 kernels 4x4 at stride 4. The later widths, the pooling and the dropout are the
# finalist of hparams_search=lean_mcn on validation laps (docs/results.md, "the lean zoo": trial #3; its
# pooling came out at 1, none). A hidden layer of 128 before the output was added on 2026-12-22, chosen on the
# validation laps of experiment=quality (val_loss 0.085 against 0.104 without, 0.086 at 64: docs/results.md,
# lean-quality-2026-12-22).
# Experiment schedules train it as the paper's `mcn`; experiment=quality adds random erasing (trainer.augment.erase=0.35,
# chosen on its validation laps: docs/results.md, lean-mcn-erase-2026-12-24).
name: lean_mcn
role: classifier
schedule_as: mcn
input: [6, 94, 168]
layers:
  - {op: normalize}
  - {op: conv2d, out: 12, kernel: 4, stride: 4}
  - {op: conv2d, out: 32, kernel: 3, stride: 2}
  - {op: conv2d, out: 24, kernel: 3, stride: 2}
  - {op: maxpool, kernel: 1}
  - {op: flatten}
  - {op: dropout, p: 0.1}
  - {op: linear, out: 128}
  - {op: dropout, p: 0.1}
  - {op: linear, out: tasks}

# An MCN that reads the floor from above (issue 29, tracks never seen): the frame's floor resampled onto a
# 48x64 grid 0.4-6.4 m ahead and 2.4 m either side (`floor_view`, the ZED's geometry), so that a road's
# shape looks the same wherever it lies ahead; then the lean MCN's convolutions at stride 1, 2, 2.
# Measured (docs/results.md, tight-turns-2026-12-25): on experiment=generalize's first 12 tracks it named 72.0%
# of the validation tracks' frames right against the lean MCN's 71.5%, at 1.5x its training time: no better.
name: floor_mcn
role: classifier
schedule_as: mcn
input: [6, 94, 168]
layers:
  - {op: normalize}
  - {op: floor_view, out: [48, 64], ahead: [0.4, 6.4], side: 2.4}
  - {op: conv2d, out: 16, kernel: 3, stride: 1}
  - {op: conv2d, out: 32, kernel: 3, stride: 2}
  - {op: conv2d, out: 32, kernel: 3, stride: 2}
  - {op: maxpool, kernel: 2}
  - {op: flatten}
  - {op: dropout, p: 0.1}
  - {op: linear, out: 128}
  - {op: dropout, p: 0.1}
  - {op: linear, out: tasks}

# NVIDIA PilotNet (Bojarski et al. 2016, "End to End Learning for Self-Driving Cars"), the baseline:
# a fixed normalization layer, five convolutions (24, 36, 48 kernels 5x5 stride 2; 64, 64 kernels
# 3x3), then fully connected 100-50-10-1. At its original 3x66x200 input it has 252,219 parameters
# (python -m hmt_core.summary model=pilotnet model.input=[3,66,200]); here it takes the same 6x94x168
# stereo frame as the MCN and is trained on the same laps, on steering.
name: pilotnet
role: servant
input: [6, 94, 168]
output_scale: 100
layers:
  - {op: normalize}
  - {op: conv2d, out: 24, kernel: 5, stride: 2}
  - {op: conv2d, out: 36, kernel: 5, stride: 2}
  - {op: conv2d, out: 48, kernel: 5, stride: 2}
  - {op: conv2d, out: 64, kernel: 3}
  - {op: conv2d, out: 64, kernel: 3}
  - {op: flatten}
  - {op: linear, out: 100}
  - {op: linear, out: 50}
  - {op: linear, out: 10}
  - {op: linear, out: 1}

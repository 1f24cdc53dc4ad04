# Quick runs on a small machine: few epochs, short patience, bigger steps.
defaults:
  - default
epochs: 5
batch_size: 16
segment_len: 8
optimizer:
  lr: 2.0e-3
early_stopping:
  patience: 3

# python -m hmt_core.demo: record -> train MCN, SRNs 1-5, PilotNet -> evaluate -> drive closed loop.
# Sized for 2 CPU cores in about 15 minutes.
defaults:
  - paths: default
  - tracking: mlflow
  - _self_

out_dir: ${paths.output_dir}/demo
seed: 0
plugins: null
classifier: mcn
baseline: pilotnet
reuse_models: false        # true: keep checkpoints already in out_dir/checkpoints
data:                      # simulated laps, recorded once into paths.data_dir and reused
  source: sim
  track: five_zone
  seed: 0
  train_laps_per_direction: 4
  test_laps_per_direction: 2
train_overrides:           # applied to every model's training config (conf/train.yaml keys)
  trainer.progress: true
  trainer.segment_len: 48
  trainer.early_stopping.patience: 4
epoch_scale: 1.0           # multiplies every model's epochs (e.g. 0.2 for a smoke run)
models:                    # per model: epochs, and base laps (paper Table 1: SRNs 1, 4 and 5 on 8 laps)
  mcn:       {epochs: 6}
  srn_zone1: {epochs: 12, base_laps: 8}
  srn_zone2: {epochs: 25}
  srn_zone3: {epochs: 10}
  srn_zone4: {epochs: 8, base_laps: 8}
  srn_zone5: {epochs: 8, base_laps: 8}
  pilotnet:  {epochs: 6}
closed_loop:
  laps: 3
  seed: 1
  video: true
  baseline: true
hydra:
  output_subdir: null
  run:
    dir: ${out_dir}

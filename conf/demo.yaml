# python -m hmt_core.demo: record -> train MCN, SRNs 1-5, PilotNet -> evaluate -> drive closed loop.
# Sized for 2 CPU cores in about 15 minutes. experiment=paper is the paper's scale (Table 1).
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
models:                    # per-model overrides: base laps (paper Table 1: SRNs 1, 4, 5 on 8) and epochs
  mcn:       {trainer.epochs: 6}
  srn_zone1: {trainer.epochs: 12, data.base_laps: 8}
  srn_zone2: {trainer.epochs: 25}
  srn_zone3: {trainer.epochs: 10}
  srn_zone4: {trainer.epochs: 8, data.base_laps: 8}
  srn_zone5: {trainer.epochs: 8, data.base_laps: 8}
  pilotnet:  {trainer.epochs: 6}
closed_loop:
  laps: 3
  seed: 1
  video: true
  baseline: true
hydra:
  output_subdir: null
  run:
    dir: ${out_dir}

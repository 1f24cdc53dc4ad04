# hmt efficiency [base_laps=[2,4,8]] [experiment=demo|paper]
# Hierarchical model vs PilotNet as the base laps shrink (the paper's data-efficiency claim).
defaults:
  - paths: default
  - tracking: mlflow
  - zoo: paper              # the classifier and the servant of each task (conf/zoo/: paper | lean)
  - _self_
  - experiment: demo

out_dir: ${paths.output_dir}/efficiency
seed: 0
plugins: null
classifier_checkpoint: null  # a trained MCN (.safetensors) to reuse instead of training one on every training lap
baseline: pilotnet
base_laps: [2, 4, 8]       # totals, half per direction; at most 2 x data.train_laps_per_direction
handover: 0                # frames from a task switch on in which the outgoing and the incoming servant share the steering
                           # (Dispatcher); 0: the paper's hard switch; auto: the value that steers the validation laps best
reuse_models: false        # true: load a model whose checkpoint is already in out_dir/laps<N>/<model> (or out_dir/mcn)
                           # instead of training it: resume a stopped study, or add a base-lap count to a finished one
data:
  source: sim
  track: five_zone
  seed: 0
trainer:
  progress: true
closed_loop:
  enabled: true
  laps: 1                  # per direction
  seed: 1
hydra:
  output_subdir: null
  run:
    dir: ${out_dir}

# @package _global_
# The lean hierarchy's search (issue 26) for the MCN: the cheapest classifier at drive time (MACs per live step,
# what the car pays every frame; `hmt summary model=lean_mcn` counts them) whose val_accuracy on the validation
# laps meets accuracy >= 98%. Trials are scored on the validation laps only (the objective refuses a test_*
# metric); the test laps stay unseen until the chosen model's final figure.
#   hmt train hparams_search=lean_mcn                       (multirun is implied)
#   hmt runs pareto=<the sweep's parent run id>           (cost against validation figure, the front marked)
# Data: experiment=quality's laps (20 base laps, 2 validation laps per direction), at 5 epochs a trial
# against the quality schedule's 20 (the finalists train on the full schedule). Budget and what it
# chose: docs/results.md, "the lean zoo". History lengths stay the paper's (1).
# objective=shallow: log10(MACs per live step) within the bound, + 10 * (1 + relative miss) outside it.
# The first convolution (12 kernels, 4x4, stride 4) is the zoo's shared stem, not searched: models that share it
# run it in one call at drive time (models/fuse.py). Layer keys are list indices of plugins/hmt_zoo/hmt_zoo/conf/model/lean_mcn.yaml.
defaults:
  - override /model: lean_mcn
  - override /experiment: quality
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe

objective: shallow
search:
  metric: val_accuracy
  bound: 0.98
  penalty: 10.0
  cost: macs
trainer:
  epochs: 5

hydra:
  mode: MULTIRUN
  sweeper:
    direction: minimize
    study_name: lean_mcn
    storage: null
    n_trials: 4
    n_jobs: 1
    sampler:
      seed: ${seed}
      n_startup_trials: 4
    params:
      model.layers.2.out: choice(16, 24, 32)
      model.layers.3.out: choice(24, 32, 48)
      model.layers.4.kernel: choice(1, 2)
      model.layers.3.kernel: choice(2, 3)
      model.layers.6.p: choice(0.1, 0.3)
      model.layers.7.out: choice(32, 64, 128)

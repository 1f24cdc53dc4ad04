# @package _global_
# The lean hierarchy's search (issue 26) for zone 1 (straightaway): the cheapest servant at drive time (MACs per live step,
# what the car pays every frame; `hmt summary model=lean_srn_zone1` counts them) whose val_mse on the validation
# laps meets MSE <= 8 on its zone. Trials are scored on the validation laps only (the objective refuses a test_*
# metric); the test laps stay unseen until the chosen model's final figure.
#   hmt train hparams_search=lean_srn_zone1                       (multirun is implied)
#   hmt runs pareto=<the sweep's parent run id>           (cost against validation figure, the front marked)
# Data: experiment=quality's laps (8 base laps, 2 validation laps per direction), at 12 epochs a trial
# against the quality schedule's 30 (the finalists train on the full schedule). Budget and what it
# chose: docs/results.md, "the lean zoo". History lengths stay the paper's (1, no rnn).
# objective=shallow: log10(MACs per live step) within the bound, + 10 * (1 + relative miss) outside it.
# Layer keys are list indices of plugins/hmt_zoo/hmt_zoo/conf/model/lean_srn_zone1.yaml (the search of docs/results.md
# ran on its two-convolution form, whose index 3 was the pooling).
defaults:
  - override /model: lean_srn_zone1
  - override /experiment: quality
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe

objective: shallow
search:
  metric: val_mse
  bound: 8.0
  penalty: 10.0
  cost: macs
trainer:
  epochs: 12

hydra:
  mode: MULTIRUN
  sweeper:
    direction: minimize
    study_name: lean_srn_zone1
    storage: null
    n_trials: 10
    n_jobs: 1
    sampler:
      seed: ${seed}
      n_startup_trials: 5
    params:
      model.layers.1.out: choice(8, 12, 16)
      model.layers.1.stride: choice(3, 4)
      model.layers.2.out: choice(16, 24, 32)
      model.layers.2.stride: choice(2, 3)
      model.layers.3.out: choice(16, 24, 32)  # the third convolution (2026-12-24; it took the place of a pooling)
      model.layers.5.out: choice(16, 32, 64)

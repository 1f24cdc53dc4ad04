# @package _global_
# The lean hierarchy's search (issue 26) for zone 3 (tight turn): the cheapest servant at drive time (MACs per live step,
# what the car pays every frame; `hmt summary model=lean_srn_zone3` counts them) whose val_mse on the validation
# laps meets MSE <= 8 on its zone. Trials are scored on the validation laps only (the objective refuses a test_*
# metric); the test laps stay unseen until the chosen model's final figure.
#   hmt train hparams_search=lean_srn_zone3                       (multirun is implied)
#   hmt runs pareto=<the sweep's parent run id>           (cost against validation figure, the front marked)
# Data: experiment=quality's laps (20 base laps, 2 validation laps per direction), at 8 epochs a trial
# against the quality schedule's 20 (the finalists train on the full schedule). Budget and what it
# chose: docs/results.md, "the lean zoo". History lengths stay the paper's (30).
# objective=shallow: log10(MACs per live step) within the bound, + 10 * (1 + relative miss) outside it.
# The first convolution (12 kernels, 4x4, stride 4) is the zoo's shared stem, not searched: models that share it
# run it in one call at drive time (models/fuse.py). Layer keys are list indices of plugins/hmt_zoo/hmt_zoo/conf/model/lean_srn_zone3.yaml
# (the search of docs/results.md ran on its two-convolution form: the pooling at 3, the rnn at 5).
defaults:
  - override /model: lean_srn_zone3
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
  epochs: 8

hydra:
  mode: MULTIRUN
  sweeper:
    direction: minimize
    study_name: lean_srn_zone3
    storage: null
    n_trials: 4
    n_jobs: 1
    sampler:
      seed: ${seed}
      n_startup_trials: 4
    params:
      model.layers.2.out: choice(16, 24, 32)
      model.layers.3.out: choice(8, 16, 24)  # the third convolution (2026-12-24)
      model.layers.4.kernel: choice(1, 2)
      model.layers.6.hidden: choice(16, 32, 64)
      model.layers.6.cell: choice(elman, gru, lstm)
      model.layers.2.kernel: choice(2, 3)

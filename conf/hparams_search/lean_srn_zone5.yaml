# @package _global_
# The lean hierarchy's search (issue 26) for zone 5 (chicane): the cheapest servant at drive time (MACs per live
# step, what the car pays every frame; `hmt summary model=srn_zone5` counts them) whose val_mse on the
# validation laps meets MSE <= 8. Trials are scored on the validation laps only (the objective
# refuses a test_* metric); the test laps stay unseen until the chosen model's final figure.
#   hmt train hparams_search=lean_srn_zone5                       (multirun is implied)
#   hmt runs pareto=<the sweep's parent run id>           (cost against validation figure, the front marked)
# Budget: 20 trials x 6 epochs, estimated at 2.5 h on a 2-core CPU from the demo's epoch times (not yet run
# at this budget); the finalists then train on the full schedule of experiment=quality. History lengths stay the paper's (40).
# objective=shallow: log10(MACs per live step) within the bound, + 10 * (1 + relative miss) outside it.
# Layer keys are list indices of plugins/hmt_zoo/hmt_zoo/conf/model/srn_zone5.yaml.
defaults:
  - override /model: srn_zone5
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe

objective: shallow
search:
  metric: val_mse
  bound: 8.0
  penalty: 10.0
  cost: macs
data:
  val_laps_per_direction: 1
trainer:
  epochs: 6

hydra:
  mode: MULTIRUN
  sweeper:
    direction: minimize
    study_name: lean_srn_zone5
    storage: null
    n_trials: 20
    n_jobs: 1
    sampler:
      seed: ${seed}
      n_startup_trials: 8
    params:
      model.layers.1.out: choice(8, 16, 24)
      model.layers.1.stride: choice(2, 3, 4)
      model.layers.2.kernel: choice(4, 6, 8)
      model.layers.4.hidden: choice(16, 32, 64)
      model.layers.5.out: choice(12, 24, 36)
      model.layers.6.kernel: choice(2, 3, 4)
      model.layers.8.hidden: choice(16, 32, 64)
      model.layers.10.out: choice(25, 50, 100)

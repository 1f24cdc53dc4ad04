# @package _global_
# The lean hierarchy's search (issue 26) for zone 1 (straightaway): the cheapest servant at drive time (MACs per live
# step, what the car pays every frame; `hmt summary model=srn_zone1` counts them) whose val_mse on the
# validation laps meets MSE <= 8. Trials are scored on the validation laps only (the objective
# refuses a test_* metric); the test laps stay unseen until the chosen model's final figure.
#   hmt train hparams_search=lean_srn_zone1                       (multirun is implied)
#   hmt runs pareto=<the sweep's parent run id>           (cost against validation figure, the front marked)
# Budget: 20 trials x 8 epochs: 13.8 min on a 2-core CPU on the default (demo-sized) laps, where no trial met
# the bound (docs/results.md, "the lean search, zone 1"); the finalists then train on the full schedule of experiment=quality. History lengths stay the paper's (1, no rnn).
# objective=shallow: log10(MACs per live step) within the bound, + 10 * (1 + relative miss) outside it.
# Layer keys are list indices of plugins/hmt_zoo/hmt_zoo/conf/model/srn_zone1.yaml.
defaults:
  - override /model: srn_zone1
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
  epochs: 8

hydra:
  mode: MULTIRUN
  sweeper:
    direction: minimize
    study_name: lean_srn_zone1
    storage: null
    n_trials: 20
    n_jobs: 1
    sampler:
      seed: ${seed}
      n_startup_trials: 8
    params:
      model.layers.1.out: choice(8, 12, 16, 24)
      model.layers.1.stride: choice(2, 3, 4)
      model.layers.2.out: choice(12, 24, 36)
      model.layers.3.kernel: choice(2, 3, 4)
      model.layers.5.out: choice(16, 32, 50)

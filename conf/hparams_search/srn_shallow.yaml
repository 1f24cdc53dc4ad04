# @package _global_
# Architecture search (Optuna, TPE): the shallowest Zone 2 servant whose validation MSE stays under the
# paper's bound of 20 ("an MSE greater than 20 ... would indicate further refinement is required").
# Trials are scored on the validation laps only; the test laps stay unseen until the chosen model's
# final figure.
#   hmt train hparams_search=srn_shallow            (multirun is implied)
#   hmt train hparams_search=srn_shallow hydra.sweeper.n_trials=30 trainer.epochs=20
# Each trial trains srn_zone2 with the sampled layer sizes; the app returns objective=shallow:
#   log10(parameters)                                  if val_mse < 20
#   log10(parameters) + 10 * (1 + (val_mse - 20) / 20) otherwise
# so every network under the bound beats every network over it, and among those under it the one with
# the fewest parameters wins. The best trial is in <sweep dir>/optimization_results.yaml and on the
# MLflow parent run (tags best.*); hmt runs lists every trial.
# Layer keys are list indices of conf/model/srn_zone2.yaml (hmt summary model=srn_zone2):
#   1 conv1 (out), 2 maxpool (kernel), 4 rnn (hidden, cell: a GRU has 3x an Elman cell's weights).
defaults:
  - override /model: srn_zone2
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe

objective: shallow
search:
  metric: val_mse    # the kept model's MSE on the validation laps
  bound: 20.0        # the paper's MSE bound
  penalty: 10.0      # added outside the bound: above any log10 cost
  cost: params       # params | macs: what "shallow" minimizes
data:
  val_laps_per_direction: 1   # the laps trials are scored on

hydra:
  mode: MULTIRUN
  sweeper:
    direction: minimize
    study_name: srn_shallow
    storage: null
    n_trials: 12
    n_jobs: 1
    sampler:
      seed: ${seed}
      n_startup_trials: 6
    params:
      model.layers.1.out: choice(4, 8, 12, 16, 24)
      model.layers.2.kernel: choice(4, 6, 8)
      model.layers.4.hidden: choice(8, 16, 32, 64)
      model.layers.4.cell: choice(elman, gru)

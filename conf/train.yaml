# hmt train model=<name> [data=...] [trainer=...] [experiment=paper_schedule] [key=value ...]
#   -m ... sweeps (one MLflow parent run, a child per job); hparams_search=srn_shallow runs an Optuna search.
# Groups: model (the zoo: mcn, srn_zone1..5, pilotnet), paths, data, trainer, tracking, experiment,
# hparams_search. trainer/data/tracking/paths are checked against the schemas in hmt_core/config/schema.py.
# See docs/training.md.
defaults:
  - _self_
  - model: mcn
  - paths: default
  - data: sim
  - trainer: default
  - tracking: mlflow
  - experiment: null
  - hparams_search: null

seed: 0           # seeds torch, numpy, random and the data order: the same seed repeats a run exactly
plugins: null     # restrict the hmt plugins loaded (see hmt_core/plugins.py)
schedule: null    # a training schedule (experiment=paper_schedule): base laps and epochs per model
objective: null   # what the app returns to a sweeper: null | a validation metric (val_mse) | shallow
search: null      # the architecture search's objective settings (hparams_search=...)
handover: 0       # the dispatcher's handover at a task switch: training does not read it; it is here so that an
                  # experiment bundle can set it for evaluate, the demo and the data-efficiency study

hydra:
  job:
    chdir: false
  run:
    dir: ${paths.output_dir}/train/${now:%Y-%m-%d}/${now:%H-%M-%S}_${model.name}
  sweep:
    dir: ${paths.output_dir}/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}_${model.name}
    subdir: ${hydra.job.num}
  callbacks:
    mlflow_parent:   # one MLflow parent run per multirun, created before the first job starts
      _target_: hmt_core.train.tracking.MultirunParentCallback

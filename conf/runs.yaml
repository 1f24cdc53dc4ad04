# hmt runs [limit=50] [model=srn_zone2] [parent=<run id>] [format=table|markdown|csv]
defaults:
  - paths: default
  - tracking: mlflow
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled
  - _self_
limit: 50
model: null
parent: null
format: table
plugins: null
hydra:
  output_subdir: null
  run:
    dir: .

# hmt runs [limit=50] [model=srn_zone2] [parent=<run id>] [pareto=<sweep's run id>] [format=table|markdown|csv]
defaults:
  - paths: default
  - tracking: mlflow
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled
  - _self_
limit: 50
model: null
parent: null
pareto: null              # a sweep's parent run id: its trials' MACs per live step against their validation figure
max_params: null          # with pareto: the finalist is the search's best objective among the trials with at most this
                          # many weights (null: among all); its searched layer values are printed below the table
format: table
plugins: null
hydra:
  output_subdir: null
  run:
    dir: .

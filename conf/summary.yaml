# hmt summary model=srn_zone5 [model.input=[3,66,200]] | all=true
defaults:
  - model: mcn
  - override hydra/job_logging: stdout
  - _self_
all: false
readme: null   # with all=true: rewrite the table between the markers of this file
plugins: null
hydra:
  output_subdir: null
  run:
    dir: .

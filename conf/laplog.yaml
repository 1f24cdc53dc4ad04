# hmt laplog check files=[a.h5,b.h5] [repair=false] [keep_original=true]
defaults:
  - override hydra/job_logging: stdout
  - _self_
files: ???             # one lap log or a list of them
repair: true           # repair a log whose writer died (its committed frames are kept); false: only report
keep_original: false   # with repair: keep the crashed original beside it as <name>.crashed
plugins: null
hydra:
  output_subdir: null
  run:
    dir: .

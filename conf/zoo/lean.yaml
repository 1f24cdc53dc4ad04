# @package _global_
# The lean hierarchy (issue 26): the paper's six networks, each in the shape the paper gives it, at a
# fraction of the cost per live step, found by the searches of conf/hparams_search/lean_*.yaml on
# validation laps (docs/results.md, "the lean zoo"). Same tasks, same training (each lean model follows
# its paper counterpart's schedule, `schedule_as` in its YAML, unless the schedule names it: experiment=quality
# gives the lean servants their own epochs), same evaluation:
#   hmt demo experiment=quality zoo=lean          (checkpoints: runs/quality-lean)
#   hmt evaluate zoo=lean checkpoints=...          hmt drive zoo=lean pilot=...    hmt export zoo=lean ...
classifier: lean_mcn
servants:
  straightaway: lean_srn_zone1
  swerve: lean_srn_zone2
  tight_turn: lean_srn_zone3
  gradual_turn: lean_srn_zone4
  chicane: lean_srn_zone5
zoo_suffix: -lean       # the demo's output folder: runs/<schedule>-lean

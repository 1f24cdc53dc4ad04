# @package _global_
# The full reproduction at the paper's scale (Table 1): 10 training laps per direction (20 base laps for
# the MCN, SRN 2, SRN 3 and PilotNet; 8 for SRNs 1, 4 and 5), 4 held-out laps per direction, 100-300
# epochs. For a larger machine or a GPU (trainer.device=cuda):
#   hmt demo experiment=paper
#   hmt train model=srn_zone5 experiment=paper
defaults:
  - paper_schedule

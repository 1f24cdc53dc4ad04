# @package _global_
# experiment=quality_lead with every servant and PilotNet trained on the simulator's noise-free expert steering
# (trainer.target=expert: each frame's `expert_steering`, docs/training.md "Training target") instead of the
# recorded steering, and validated on it (the kept epoch, early stopping, the low-pass fit; evaluate's handover
# fit follows). That label has no lag, so no label lead. The test figure stays the paper's, against the recorded
# steering. Simulated laps only: a car's recording has no expert to learn from (train those with
# experiment=quality_lead). docs/results.md, "the noise-free expert as the label" (expert-target-2026-12-22).
#   hmt demo experiment=quality_expert                # writes runs/quality-expert
defaults:
  - quality_lead
  - _self_
schedule:
  name: quality-expert
  models:
    srn_zone4: {base_laps: 20, epochs: 20}        # 8 in Table 1: 20 laps took it from 1.00 to 0.75 on the seed-7 laps
trainer:
  target: expert
  label_lead: 0

# hmt export checkpoints=<folder> out=<bundle>: the deploy bundle (ONNX models + bundle.json, docs/deploy.md)
defaults:
  - deploy: car            # its calibration block goes into bundle.json
  - zoo: paper              # the classifier and the servant of each task (conf/zoo/: paper | lean)
  - override hydra/job_logging: stdout
  - _self_
checkpoints: ???           # a folder of checkpoints: mcn + the servants of the registered tasks, or one servant (PilotNet)
out: ???                   # the bundle folder to write
pilot_throttle: 0.5        # throttle of a servant exported alone (PilotNet)
handover: null             # null: the folder's fitted handover.json if fresh, else 0; a number of frames; auto: the file must be there
task_filter: null          # the same for the task filter (task_filter.json): null: the fitted one if fresh, else 0 (off); a stay probability; auto
parity_frames: 96          # frames of the seeded switching sequence (torch vs onnxruntime, checked before anything is kept)
parity_sim: 600            # frames of a simulator lap (the expert on parity_track, ccw) checked the same way; 0: none
parity_track: five_zone
seed: 0
overwrite: false           # replace an existing bundle folder
plugins: null
hydra:
  output_subdir: null
  run:
    dir: .

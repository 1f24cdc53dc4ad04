# hmt demo: record -> train MCN, SRNs 1-5, PilotNet -> evaluate -> drive closed loop.
# The schedule (base laps and epochs per model, laps recorded) is an experiment bundle:
#   experiment=demo (default: sized for 2 CPU cores) | experiment=quality (the quality bar: Table 1 lap
#   counts) | experiment=paper (Table 1 in full, a larger machine). Run times: docs/results.md
# Any conf/train.yaml key under data., trainer. or schedule. given here reaches every model's training.
defaults:
  - paths: default
  - tracking: mlflow
  - zoo: paper              # the classifier and the servant of each task (conf/zoo/: paper | lean)
  - _self_
  - experiment: demo

out_dir: ${paths.output_dir}/${schedule.name}${zoo_suffix}   # runs/demo, runs/quality, runs/paper (zoo=lean: runs/demo-lean, ...)
seed: 0
plugins: null
baseline: pilotnet
task_filter: 0             # the MCN's probabilities filtered over time (Dispatcher); auto: fitted on the validation laps
handover: 0                # frames from a task switch on in which the outgoing and the incoming servant share the steering
                           # (Dispatcher); 0: the paper's hard switch; auto: the value that steers the validation laps best
reuse_models: false        # true: keep checkpoints already in out_dir/checkpoints
dagger: 0                  # N: then N rounds of DAgger: the trained hierarchy drives the training tracks (data.pilot_laps,
                           # the expert taking over off the line) and data.pilot_laps.models train again with those laps
                           # and the earlier rounds'; round k's starting checkpoints stay in out_dir/checkpoints-round<k>
dagger_trainer: {}         # trainer keys of the DAgger rounds' trainings (experiment=generalize: ema_epochs)
data:                      # simulated laps, recorded once into paths.data_dir and reused
  source: sim
  track: five_zone
  seed: 0
  val_seeds: null          # more validation / training laps at other simulator seeds (conf/data/sim.yaml)
  train_seeds: null
trainer:
  progress: true
closed_loop:
  laps: 3                  # per direction: the paper's criterion is three consecutive clean laps each way
  seed: 1
  video: true
  baseline: true           # drive PilotNet closed loop too
  intents: null            # a track with forks: the routes to take (evaluate.yaml), e.g. random
  destination: null
expert_reference:          # offline against the noise-free expert on fresh laps (evaluate.yaml); 0: off
  laps: 0
  seed: 101
hydra:
  output_subdir: null
  run:
    dir: ${out_dir}

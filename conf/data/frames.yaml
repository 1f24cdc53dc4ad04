# A folder of hmt-frames files (hmt edit output, e.g. the car's own laps):
#   hmt train data=frames data.frames_dir=/path/to/frames
source: frames
track: five_zone
seed: 0
sim: {}
frames_dir: ???
train_laps_per_direction: 10
test_laps_per_direction: 4
val_laps_per_direction: 0     # laps for per-epoch validation and early stopping; 0: the test laps do it
split_seed: 0
base_laps: null
cache: auto                   # keep the frames in memory: true, false, or auto (when they fit in a
                              # quarter of the memory available); the same numbers, only faster

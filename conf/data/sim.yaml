# Simulated laps of the five-zone track, recorded into ${paths.data_dir}/sim/<track>-seed<seed> on first
# use and reused after. Laps are split by lap: train and held-out test laps per direction.
source: sim
track: five_zone
seed: 0                       # or a list, [1, 2, 3]: one dataset per seed, each recorded with the counts below and
                              # split on its own; each split is the union of the seeds'
sim: {}                       # extra keyword arguments of hmt_core.drive.record_laps
frames_dir: null
train_laps_per_direction: 4
test_laps_per_direction: 2
val_laps_per_direction: 0     # laps for per-epoch validation and early stopping; 0: the test laps do it (as the paper)
split_seed: 0
base_laps: null               # null: the schedule's / the model's / every training lap
cache: false                  # keep the frames in memory (small sets)

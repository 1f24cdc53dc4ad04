# Simulated laps of the five-zone track, recorded into ${paths.data_dir}/sim/<track>-seed<seed> on first
# use and reused after. Laps are split by lap: train and held-out test laps per direction, per track.
source: sim
track: five_zone             # a bundled name or a track file, or a list of them and of generated sets:
                              # [five_zone, my_track.yaml, {generated: 12, seed: 100}] (docs/tracks.md); one
                              # dataset per track, each split on its own
val_tracks: null              # tracks whose laps are all validation laps (val_laps_per_direction each; the training
                              # tracks then record none): epochs and fits chosen on roads no training saw (same forms)
test_tracks: null             # tracks whose laps are all test laps, never trained or validated on (same forms)
randomize: auto               # domain randomization (lighting, floor, cone shades, camera pose, noise) of the
                              # training tracks' laps; auto: on when they come from more than one track
test_randomize: false         # the same for the test-only tracks' laps (true: the evaluation under randomization)
keep_laps: true               # false: delete the raw lap logs once the editor has written the frames files (a
                              # randomized lap's log is ~0.8 GB; its seed records it again, the same, if needed)
seed: 0                       # or a list, [1, 2, 3]: one dataset per seed, each recorded with the counts below and
                              # split on its own; each split is the union of the seeds'
val_seeds: null               # more validation laps without moving the split: each of these seeds (e.g. [11]) records
val_seed_laps_per_direction: null   # this many laps each way (null: val_laps_per_direction) on every training
                              # track, all validation laps beside the training datasets' own
train_seeds: null             # more training laps without moving the split: each of these seeds (e.g. [21, 22])
train_seed_laps_per_direction: null # records this many laps each way (null: train_laps_per_direction) on every
                              # training track, all training laps after the training datasets' own: only a model
                              # with more base laps than those reads them
sim: {}                       # extra keyword arguments of hmt_core.drive.record_laps
frames_dir: null
train_laps_per_direction: 4
test_laps_per_direction: 2    # (0 allowed with test_tracks: the training tracks then hold no test laps)
test_track_laps_per_direction: null   # laps per direction of each test-only track; null: test_laps_per_direction
val_laps_per_direction: 0     # laps for per-epoch validation and early stopping; 0: the test laps do it (as the paper)
split_seed: 0
base_laps: null               # null: the schedule's / the model's / every training lap
cache: auto                   # keep the frames in memory: true, false, or auto (when they fit in a
                              # quarter of the memory available); the same numbers, only faster
pilot_laps:                   # DAgger (docs/training.md): laps a trained hierarchy drives on each training track, the
                              # expert taking the wheel off the line; every frame labelled with the noise-free expert's
                              # steering (trainer.target=expert), added to a model's base laps
  checkpoints: null           # the driving hierarchy's folder (its handover.json / task_filter.json used), or a list of
                              # them (DAgger's rounds: each drives its own laps, all join); null: off
  classifier: null            # its classifier (null: the config's `classifier`, else mcn)
  servants: null              # its servant per task (a zoo's `servants`; null: the config's, else the registry's)
  laps_per_direction: 1       # per training track
  tracks: null                # on the first this many training tracks (null: every one)
  seed: 500                   # these laps' simulator seed
  takeover: 0.5               # the expert drives beyond this fraction of the free half lane off the centreline ...
  giveback: 0.2               # ... until the car is back within this fraction
  models: null                # the models that also train on them (null: every model)

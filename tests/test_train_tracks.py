"""Data across tracks (issue 29): ``data.track`` as a list of bundled names, files and generated sets,
``data.test_tracks`` whose laps are all test laps, domain randomization on by default across tracks, the
raw lap logs dropped with ``data.keep_laps=false``; real recordings (5 fps laps), real track files."""
from __future__ import annotations

import hashlib

import pytest

from hmt_core.config import compose
from hmt_core.config.schema import validate
from hmt_core.data.datasets import base_laps
from hmt_core.drive.record import FORKLESS_DATA_VERSION, SIM_DATA_VERSION
from hmt_core.errors import ConfigError
from hmt_core.sim.generate import GenParams, generate_tracks, generated_set, resolve_tracks
from hmt_core.train import laps as train_data

FIVE = "[straightaway,swerve,tight_turn,gradual_turn,chicane]"
SMALL = ", pieces: [5, 5], straight: [1.5, 2.5], max_radius: 3.0}"  # short laps: fast to record
GEN_A = "{generated: 2, seed: 3, tasks: " + FIVE + SMALL
GEN_T = "{generated: 1, seed: 4, tasks: " + FIVE + SMALL


def _cfg(data, *extra):
    return validate(compose("train", ["model=srn_zone1", f"paths.data_dir={data}", "+data.sim.frame_rate=5",
                                      "data.train_laps_per_direction=1", "data.test_laps_per_direction=1",
                                      "trainer.progress=false", *extra]))


def _sha(paths):
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}


def test_laps_across_tracks_split_by_track_and_by_lap(tmp_path):
    data = tmp_path / "data"
    tracks = [f"data.track=[{GEN_A}]", f"data.test_tracks=[{GEN_T}]", "data.keep_laps=false"]
    auto = _cfg(data, *tracks)  # randomize=auto: on for the training tracks (more than one), off for the test track
    assert train_data._sim_options(auto.data, data, "train")["randomize"] is True
    assert "randomize" not in train_data._sim_options(auto.data, data, "test")
    cfg = _cfg(data, *tracks, "data.randomize=false", "data.test_randomize=true")  # plain laps record faster
    train_tracks, val_tracks, test_tracks = train_data.sim_tracks(cfg.data, data)
    assert len(train_tracks) == 2 and val_tracks == [] and len(test_tracks) == 1
    files = train_data.frames_files(cfg.data, data, progress=False)
    assert len(files) == 2 * 4 + 2  # two training tracks: 1 train + 1 test lap per direction; the test track: 1 per direction
    by_track = {}
    for p in files:
        by_track.setdefault(p.parent.parent.name.split("-seed")[0], []).append(p)
    assert sorted(by_track) == sorted(["gen_s3_000", "gen_s3_001", "gen_s4_000"])
    assert all("seed0_" in p.name for t in ("gen_s3_000", "gen_s3_001") for p in by_track[t])
    assert all("seed0r_" in p.name for p in by_track["gen_s4_000"])  # test_randomize=true
    # keep_laps=false: the raw logs are gone once the frames files are written
    assert all(not any((p.parent.parent / "laps").glob("*.h5")) for p in files)

    train, val, test = train_data.data_splits(cfg, files)
    assert set(by_track["gen_s4_000"]) <= set(test)  # every lap of the test track is a test lap
    assert not set(by_track["gen_s4_000"]) & set(train + val)
    assert {p.parent.parent.name.split("-seed")[0] for p in train} == {"gen_s3_000", "gen_s3_001"}
    assert not set(train) & set(test) and val == []
    two = base_laps(train, 2)  # the first cw and ccw laps: base laps span the tracks (taken in turn)
    assert len({p.parent.parent.name for p in train[:2]}) == 2 and len(two) == 2

    # a second use records nothing (the frames files are there, the logs are not needed)
    stamps = {p: p.stat().st_mtime_ns for p in files}
    train_data._PREPARED.clear()
    assert sorted(train_data.frames_files(cfg.data, data, progress=False)) == sorted(files)
    assert {p: p.stat().st_mtime_ns for p in files} == stamps

    # the model's laps: the same split through the training path's `split`
    tr, va, te = train_data.split(cfg, files, {"name": "srn_zone1"})
    assert set(tr) == set(train) and set(te) == set(test)


def test_validation_tracks_hold_every_validation_lap_and_test_tracks_their_own_count(tmp_path):
    data = tmp_path / "data"
    gen_v = GEN_T.replace("seed: 4", "seed: 5")
    cfg = _cfg(data, "data.track=[{generated: 1, seed: 3, tasks: " + FIVE + SMALL + "]", f"data.val_tracks=[{gen_v}]",
               f"data.test_tracks=[{GEN_T}]", "data.val_laps_per_direction=1", "data.test_laps_per_direction=0",
               "data.test_track_laps_per_direction=2", "data.randomize=false")
    assert train_data.role_laps(cfg.data, "train") == (1, 0, 0)  # validation is on the validation track
    assert train_data.role_laps(cfg.data, "val") == (0, 1, 0)
    assert train_data.role_laps(cfg.data, "test") == (0, 0, 2)
    files = train_data.frames_files(cfg.data, data, progress=False)
    by_track = {}
    for p in files:
        by_track.setdefault(p.parent.parent.name.split("-seed")[0], []).append(p)
    assert {t: len(v) for t, v in by_track.items()} == {"gen_s3_000": 2, "gen_s5_000": 2, "gen_s4_000": 4}
    train, val, test = train_data.data_splits(cfg, files)
    assert sorted(train) == sorted(by_track["gen_s3_000"])
    assert sorted(val) == sorted(by_track["gen_s5_000"])
    assert sorted(test) == sorted(by_track["gen_s4_000"])
    assert train_data.role_dirs(cfg.data, data, "val") == {by_track["gen_s5_000"][0].parent}


def test_validation_seeds_add_validation_laps_and_move_no_other_lap(tmp_path):
    # data.val_seeds: a training track's laps at another recording seed, all validation laps, beside the track's
    # own validation laps; the training and test laps are those of the config without them
    data = tmp_path / "data"
    base = ["data.track=[{generated: 1, seed: 3, tasks: " + FIVE + SMALL + "]", "data.val_laps_per_direction=1",
            "data.randomize=false"]
    plain, more = _cfg(data, *base), _cfg(data, *base, "data.val_seeds=[7]", "data.val_seed_laps_per_direction=2")
    assert train_data.role_laps(more.data, train_data.VAL_SEED) == (0, 2, 0)
    assert train_data.role_laps(more.data, "train") == train_data.role_laps(plain.data, "train") == (1, 1, 1)
    before = train_data.data_splits(plain, progress=False)
    after = train_data.data_splits(more, progress=False)
    assert after.train == before.train and after.test == before.test
    extra = [p for p in after.val if p not in before.val]
    assert set(before.val) < set(after.val) and len(before.val) == 2 and len(extra) == 4
    assert {p.parent.parent.name.split("-")[1] for p in extra} == {"seed7"}
    assert {p.parent for p in extra} == train_data.role_dirs(more.data, data, train_data.VAL_SEED)
    assert train_data.role_dirs(plain.data, data, train_data.VAL_SEED) == set()
    # without their own count, each seed records data.val_laps_per_direction laps
    assert train_data.role_laps(_cfg(data, *base, "data.val_seeds=7").data, train_data.VAL_SEED) == (0, 1, 0)


@pytest.mark.parametrize("extra, message", [
    (["data.seed=[0,7]", "data.val_seeds=[7]", "data.val_laps_per_direction=1"],
     r"data.val_seeds: seed 7 is a training seed too \(data.seed\)"),
    (["data.val_seeds=[7]"], r"data.val_seeds: needs data.val_seed_laps_per_direction \(or data.val_laps_per_direction\) >= 1"),
    (["data.val_seeds=[7,7]", "data.val_laps_per_direction=1"], r"data.val_seeds: must be an integer or a list of distinct"),
    (["data.val_seeds=[seven]", "data.val_laps_per_direction=1"], r"data.val_seeds: must be an integer or a list of distinct"),
    (["data.source=frames", "data.frames_dir=x", "data.val_seeds=[7]", "data.val_laps_per_direction=1"],
     r"data.val_seeds: simulated laps only \(data.source=sim\)"),
    (["data.seed=[0,7]", "data.train_seeds=[7]"], r"data.train_seeds: seed 7 is a seed of data.seed too"),
    (["data.val_seeds=[7]", "data.val_laps_per_direction=1", "data.train_seeds=[7]"],
     r"data.train_seeds: seed 7 is a seed of data.val_seeds too: its laps would be trained on and validated on"),
    (["data.train_seeds=[7]", "data.train_seed_laps_per_direction=0"],
     r"data.train_seeds: needs data.train_seed_laps_per_direction \(or data.train_laps_per_direction\) >= 1"),
    (["data.train_seeds=[7,7]"], r"data.train_seeds: must be an integer or a list of distinct"),
    (["data.source=frames", "data.frames_dir=x", "data.train_seeds=[7]"],
     r"data.train_seeds: simulated laps only \(data.source=sim\)"),
])
def test_bad_extra_seeds_are_one_line(tmp_path, extra, message):
    with pytest.raises(ConfigError, match=message) as e:
        _cfg(tmp_path, *extra)
    assert "\n" not in str(e.value)
    assert not (tmp_path / "sim").exists()  # nothing recorded


def test_training_seeds_add_training_laps_after_the_datasets_own_and_move_no_other_lap(tmp_path):
    # data.train_seeds: a training track's laps at another recording seed, all training laps, after the track's
    # own; a model with at most the own laps as base laps reads what it read without them, more reach into them
    data = tmp_path / "data"
    base = ["data.track=[{generated: 1, seed: 3, tasks: " + FIVE + SMALL + "]", "data.val_laps_per_direction=1",
            "data.randomize=false"]
    plain = _cfg(data, *base)
    more = _cfg(data, *base, "data.train_seeds=[7,8]", "data.train_seed_laps_per_direction=2")
    assert train_data.role_laps(more.data, train_data.TRAIN_SEED) == (2, 0, 0)
    before = train_data.data_splits(plain, progress=False)
    after = train_data.data_splits(more, progress=False)
    assert after.val == before.val and after.test == before.test
    assert after.train[:len(before.train)] == before.train and len(before.train) == 2
    extra = after.train[len(before.train):]
    assert len(extra) == 8 and {p.parent.parent.name.split("-")[1] for p in extra} == {"seed7", "seed8"}
    assert {p.parent for p in extra} == train_data.role_dirs(more.data, data, train_data.TRAIN_SEED)
    assert train_data.role_dirs(plain.data, data, train_data.TRAIN_SEED) == set()
    assert base_laps(after.train, 2) == base_laps(before.train, 2)
    # the first extra laps alternate between the seeds, so that 4 more base laps span both
    assert {p.parent.parent.name.split("-")[1] for p in base_laps(after.train, 6)[2:]} == {"seed7", "seed8"}
    # without their own count, each seed records data.train_laps_per_direction laps
    assert train_data.role_laps(_cfg(data, *base, "data.train_seeds=7").data, train_data.TRAIN_SEED) == (1, 0, 0)


def test_one_track_keeps_its_dataset_and_no_randomization(tmp_path):
    cfg = _cfg(tmp_path)
    root = train_data.sim_dataset_dir(cfg.data, tmp_path)
    # v5 changed only what a track with forks records: the five-zone track's laps keep v4's folder
    assert root.name == f"five_zone-seed0-v{FORKLESS_DATA_VERSION}-" + root.name.split("-")[-1]
    fork = train_data.sim_dataset_dir(cfg.data, tmp_path, track="fork")
    assert fork.name.startswith(f"fork-seed0-v{SIM_DATA_VERSION}-") and SIM_DATA_VERSION >= FORKLESS_DATA_VERSION
    assert train_data._sim_options(cfg.data, tmp_path, "train") == {"frame_rate": 5}  # randomize=auto, one track: off
    assert train_data._sim_options(_cfg(tmp_path, "data.randomize=true").data, tmp_path, "train")["randomize"] is True
    assert train_data._sim_options(_cfg(tmp_path, "data.randomize=true").data, tmp_path, "val")["randomize"] is True
    assert "randomize" not in train_data._sim_options(cfg.data, tmp_path, "test")  # test tracks: test_randomize=false


def test_a_generated_set_is_written_once_and_is_the_generator_s_tracks(tmp_path):
    spec = {"generated": 2, "seed": 9, "tasks": ["straightaway", "swerve", "tight_turn", "gradual_turn", "chicane"],
            "pieces": [5, 6]}
    paths = generated_set(spec, tmp_path / "d")
    assert [p.name for p in paths] == ["gen_s9_000.yaml", "gen_s9_001.yaml"]
    sums = _sha(paths)
    again = resolve_tracks([dict(spec)], tmp_path / "d")
    assert again == [str(p) for p in paths] and _sha(paths) == sums  # reused, not written again
    direct = generate_tracks(2, 9, tmp_path / "g", tasks=spec["tasks"],
                             params=GenParams(pieces=(5, 6)))
    assert [hashlib.sha256(p.read_bytes()).hexdigest() for p in direct] == list(sums.values())
    assert not list((tmp_path / "d" / "tracks").glob(".*"))  # no temporary folder left


@pytest.mark.parametrize("extra, message", [
    (["data.track=[five_zone]", "data.test_tracks=[five_zone]"],
     r"data.test_tracks: .*five_zone.yaml is a training track too \(data.track\)"),
    (["data.track=[five_zone]", "data.val_tracks=[five_zone]", "data.val_laps_per_direction=1"],
     r"data.val_tracks: .*five_zone.yaml is a training track too \(data.track\)"),
    (["data.val_tracks=[fork]", "data.test_tracks=[fork]", "data.val_laps_per_direction=1"],
     r"data.test_tracks: .*fork.yaml is a validation track too \(data.val_tracks\)"),
    (["data.val_tracks=[fork]"], r"data.val_tracks: needs data.val_laps_per_direction >= 1"),
    (["data.track=[{generated: 0}]"], r"data.track: generated must be a number of tracks >= 1, got 0"),
    (["data.track=[{generated: 1, colour: red}]"], r"data.track: unknown key\(s\) \['colour'\] in a generated set"),
    (["data.test_tracks=[{seed: 1}]"], r"data.test_tracks: an entry that is a mapping must be a generated set"),
    (["data.track=[{generated: 1, lane_width: 0.3}]"], r"data.track: lane_width"),
])
def test_bad_track_lists_are_one_line(tmp_path, extra, message):
    cfg = _cfg(tmp_path, *extra)
    with pytest.raises(ConfigError, match=message) as e:
        train_data.frames_files(cfg.data, tmp_path, progress=False)
    assert "\n" not in str(e.value)
    assert not (tmp_path / "sim").exists()  # nothing recorded


def test_bad_randomize_is_one_line(tmp_path):
    cfg = _cfg(tmp_path, "data.randomize=sometimes")
    with pytest.raises(ConfigError, match=r"data.randomize: must be true, false or auto, got 'sometimes'"):
        train_data.sim_dataset_dir(cfg.data, tmp_path)


@pytest.mark.parametrize("extra, message", [
    (["data.test_laps_per_direction=0"], r"data.test_laps_per_direction: must be >= 1, got 0"),  # no test tracks
    (["data.test_tracks=[fork]", "data.test_laps_per_direction=-1"], r"data.test_laps_per_direction: must be >= 0, got -1"),
    (["data.test_track_laps_per_direction=0"], r"data.test_track_laps_per_direction: must be >= 1 \(or null\), got 0"),
])
def test_bad_lap_counts_are_one_line(tmp_path, extra, message):
    with pytest.raises(ConfigError, match=message) as e:
        _cfg(tmp_path, *extra)
    assert "\n" not in str(e.value)

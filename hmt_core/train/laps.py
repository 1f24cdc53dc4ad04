"""Training data: which laps, generated on first use, split by lap, and each model's base laps.

By default (``data.source=sim``) the laps are the simulator's: on first use `ensure_sim_data` records
``train + test`` laps per direction into ``<data_dir>/sim/<track>-seed<seed>[-<sim options hash>]/laps``
(`hmt_core.drive.record_laps`) and turns them into hmt-frames files in ``.../frames``
(`hmt_core.data.editor.process_folder`); later runs reuse them (both steps skip what exists). A file lock
around the two steps serializes parallel jobs of a multirun, so they never record the same lap twice.
``data.seed`` may also be a list of seeds (`sim_seeds`): each seed is its own dataset, recorded with
the config's lap counts and split on its own, and each split is the union of the seeds' (a test set
of several seeds no training saw: ``data.seed=[1,2,3]`` with 0 training and validation laps).
``data.val_seeds`` adds validation laps recorded at other seeds on every training track (role `VAL_SEED`,
``val_seed_laps_per_direction`` each way), all validation laps beside each dataset's own, moving no other lap.
``data.train_seeds`` adds training laps the same way (role `TRAIN_SEED`, ``train_seed_laps_per_direction`` each
way), after every dataset's own training laps: a model whose base laps are at most those trains on what it did
without them; more base laps reach into them (the laps per model are the schedule's, as ever).

``data.source=frames`` uses a folder of hmt-frames files instead (for example the car's edited logs).

``data.pilot_laps.checkpoints=<folder>`` adds DAgger's data (`pilot_laps`): on every training track the
hierarchy of that folder drives ``laps_per_direction`` laps each way, the expert taking the wheel when
the car is off the line (`hmt_core.drive.record.Takeover`); each frame keeps the noise-free expert's
steering at its pose, the label of the poses the network drives into. They are recorded once per
checkpoint set into their own dataset folders and added to the base laps of ``pilot_laps.models``.

Laps are split by lap (`split_laps`, never frames of one lap on both sides); a model then trains on
its base laps (`base_laps`: half clockwise, half counter-clockwise) of the training split, chosen by,
in order: ``data.base_laps``, the schedule's entry for the model (``experiment=paper_schedule``), the
model config's ``base_laps``, else every training lap. Held-out metrics always use the test split.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
from pathlib import Path

from filelock import FileLock
from omegaconf import ListConfig

from hmt_core.config.schema import sim_seeds, train_seed_laps, train_seed_list, val_seed_laps, val_seed_list
from hmt_core.data.datasets import base_laps
from hmt_core.data.splits import Splits, laps_per_direction, split_data
from hmt_core.data.editor import output_name, process_folder
from hmt_core.drive.record import lap_file_name, record_laps, sim_data_version
from hmt_core.errors import ConfigError
from hmt_core.models.checkpoint import (HANDOVER_FILE, TASK_FILTER_FILE, file_digest, load_handover_fit, load_models,
                                       load_task_filter_fit)
from hmt_core.models.dispatcher import Dispatcher
from hmt_core.sim.generate import resolve_tracks
from hmt_core.sim.track import find_track_file, track_name
from hmt_core.tasks import DIRECTIONS, get_tasks

log = logging.getLogger("hmt_core.train")
FRAME_SUFFIXES = (".h5", ".hdf5")
_PREPARED: dict[tuple[str, int], list[Path]] = {}  # datasets this process has already checked


def _h5_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix in FRAME_SUFFIXES and not p.name.startswith("."))


def _one_seed(dcfg) -> int:
    seeds = sim_seeds(dcfg)
    if len(seeds) > 1:
        raise ConfigError(f"data.seed names {len(seeds)} datasets ({seeds}): say which seed")
    return seeds[0]


ROLES = ("train", "val", "test")  # a simulated dataset's part: a training track's, or all validation / all test laps
VAL_SEED = "val_seed"  # a training track's laps at a seed of data.val_seeds: all validation laps, beside the others
TRAIN_SEED = "train_seed"  # a training track's laps at a seed of data.train_seeds: all training laps, after the others
EXTRA_SEEDS = {VAL_SEED: val_seed_list, TRAIN_SEED: train_seed_list}  # each extra role's seeds


def sim_tracks(dcfg, data_dir) -> tuple[list[str], list[str], list[str]]:
    """(training, validation-only, test-only tracks) of a sim data config: ``data.track``, ``data.val_tracks``
    and ``data.test_tracks``, each a name, a file or a list of names, files and generated sets
    (`resolve_tracks`). A track on two lists is refused: a validation or test track is one no training saw."""
    train = resolve_tracks(dcfg.track, data_dir, "data.track")
    val = resolve_tracks(dcfg.get("val_tracks"), data_dir, "data.val_tracks")
    test = resolve_tracks(dcfg.get("test_tracks"), data_dir, "data.test_tracks")
    if not train and not test:
        raise ConfigError("data.track: no tracks given")
    if val and int(dcfg.get("val_laps_per_direction") or 0) < 1:
        raise ConfigError("data.val_tracks: needs data.val_laps_per_direction >= 1 (the laps recorded per direction "
                          "on each validation track)")
    files = [{str(find_track_file(t).resolve()) for t in ts} for ts in (train, val, test)]
    for (a, b), key in (((0, 2), "data.test_tracks"), ((0, 1), "data.val_tracks"), ((1, 2), "data.test_tracks")):
        both = sorted(files[a] & files[b])
        if both:
            other = "a training track too (data.track)" if a == 0 else "a validation track too (data.val_tracks)"
            raise ConfigError(f"{key}: {both[0]} is {other}; validation and test tracks must be tracks no "
                              "training saw, and not each other's")
    return train, val, test


def _randomize(dcfg, data_dir, role: str = "train") -> bool | None:
    """Domain randomization of one dataset's laps. Training and validation tracks: ``data.randomize``,
    true/false or auto (the default): on when the training laps come from more than one track (data across
    tracks), off for one track (the bundled track's laps as ever). Test-only tracks: ``data.test_randomize``
    (default false: the plain evaluation; true for the one under randomization). None when
    ``data.sim.randomize`` says it."""
    if "randomize" in (dcfg.get("sim") or {}):
        return None
    test_only = role == "test"
    key = "data.test_randomize" if test_only else "data.randomize"
    r = dcfg.get("test_randomize", False) if test_only else dcfg.get("randomize", "auto")
    if r == "auto" and not test_only:
        return len(resolve_tracks(dcfg.track, data_dir, "data.track")) > 1
    if not isinstance(r, bool):
        raise ConfigError(f"{key}: must be true, false{'' if test_only else ' or auto'}, got {r!r}")
    return r


def _sim_options(dcfg, data_dir, role: str = "train") -> dict:
    extra = dict(dcfg.get("sim") or {})
    if _randomize(dcfg, data_dir, role):
        extra["randomize"] = True
    return extra


def role_laps(dcfg, role: str = "train") -> tuple[int, int, int]:
    """(training, validation, test) laps per direction one dataset of this role records: a training track
    the config's counts (no validation laps when ``data.val_tracks`` are given: validation is then on them),
    a validation track ``val_laps_per_direction`` validation laps, a test track
    ``test_track_laps_per_direction`` (null: ``test_laps_per_direction``) test laps."""
    train, val, test = laps_per_direction(dcfg)
    if role == "val":
        return 0, val, 0
    if role == VAL_SEED:
        return 0, val_seed_laps(dcfg), 0
    if role == TRAIN_SEED:
        return train_seed_laps(dcfg), 0, 0
    if role == "test":
        own = dcfg.get("test_track_laps_per_direction")
        return 0, 0, test if own is None else int(own)
    if role != "train":
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    return train, (0 if dcfg.get("val_tracks") else val), test


def sim_dataset_dir(dcfg, data_dir: str | Path, seed: int | None = None, track: str | None = None,
                    role: str = "train") -> Path:
    """The folder of one simulated dataset (track, seed and record_laps options name it, a track file by its
    contents); `seed`: one of `sim_seeds` (None: the only one); `track`: one of `sim_tracks` (None:
    ``data.track``, one track); `role`: train, val or test (a test-only track's randomization is
    ``data.test_randomize``)."""
    track = str(dcfg.track if track is None else track)
    is_file = track.endswith((".yaml", ".yml"))
    stem = Path(track).stem if is_file else track
    name = f"{stem}-seed{_one_seed(dcfg) if seed is None else int(seed)}-v{sim_data_version(track)}"
    extra = _sim_options(dcfg, data_dir, role)
    if is_file:
        extra["track_sha256"] = hashlib.sha256(find_track_file(track).read_bytes()).hexdigest()
    if extra:
        name += "-" + hashlib.sha256(json.dumps(extra, sort_keys=True, default=str).encode()).hexdigest()[:8]
    return Path(data_dir) / "sim" / name


def ensure_sim_data(dcfg, data_dir: str | Path, progress: bool = True, seed: int | None = None,
                    track: str | None = None, role: str = "train") -> list[Path]:
    """Record and edit the simulated laps the config asks for if they are not there yet; returns the
    hmt-frames files of those laps (`role_laps` per direction: train + validation + test laps of a training
    track, only the validation or test laps of a validation- or test-only track) of one seed and track (as
    `sim_dataset_dir`)."""
    seed = _one_seed(dcfg) if seed is None else int(seed)
    track = str(dcfg.track if track is None else track)
    root = sim_dataset_dir(dcfg, data_dir, seed, track, role)
    return _prepare(dcfg, root, track, seed, sum(role_laps(dcfg, role)), _sim_options(dcfg, data_dir, role), progress)


def _prepare(dcfg, root: Path, track: str, seed: int, n: int, kwargs: dict, progress: bool) -> list[Path]:
    """`ensure_sim_data`'s work on one dataset folder: record `n` laps each way (`record_laps` with `kwargs`)
    and edit them into frames files, whatever of it is not there yet."""
    laps_dir, frames_dir = root / "laps", root / "frames"
    key = (str(root.resolve()), n)
    if key in _PREPARED and all(p.exists() for p in _PREPARED[key]):
        return list(_PREPARED[key])
    root.mkdir(parents=True, exist_ok=True)
    kwargs = {**kwargs}
    kwargs.setdefault("progress", progress)
    names = [lap_file_name(track_name(track), d, seed, bool(kwargs.get("randomize")), k)
             for d in DIRECTIONS for k in range(n)]
    frames = [frames_dir / output_name(laps_dir / name) for name in names]
    with FileLock(str(root / ".prepare.lock")):  # parallel jobs: one records, the others wait and reuse
        if not all(p.is_file() for p in frames):  # every frames file there: the lap logs are not needed
            rep: dict = {}
            laps = [Path(p) for p in record_laps(laps_dir, n, track=track, seed=seed, report=rep, **kwargs)]
            for d, r in rep["directions"].items():
                if "takeovers" in r:  # pilot laps: how much of them the network drove
                    log.info("pilot laps %s %s: the expert drove %d of %d frames (%d takeovers)", track_name(track), d,
                             r["expert_frames"], r["driven_frames"], r["takeovers"])
            process_folder(laps, frames_dir, progress=progress)
            frames = [frames_dir / output_name(p) for p in laps]
            if not dcfg.get("keep_laps", True):
                for lap in laps:  # a simulated lap is recorded again, the same, from its seed if ever needed
                    lap.unlink(missing_ok=True)
    missing = [p.name for p in frames if not p.is_file()]
    if missing:
        raise ConfigError(f"the editor did not write {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}",
                          path=frames_dir)
    _PREPARED[key] = list(frames)
    return frames


_DRIVERS: dict[str, Dispatcher] = {}  # checkpoint folder + classifier -> the hierarchy driving pilot laps


def _driver(folder: Path, classifier: str, tasks) -> Dispatcher:
    """The hierarchy of a checkpoint folder as it drives (`hmt evaluate tracks=` does the same): the folder's
    fitted handover and task filter where it has them, else none."""
    key = f"{folder.resolve()}|{classifier}"
    if key not in _DRIVERS:
        names = [classifier, *tasks.servants()]
        d = Dispatcher.from_registry(load_models(folder, names), classifier=classifier, tasks=tasks)
        d.handover = load_handover_fit(folder, names)["chosen"] if (folder / HANDOVER_FILE).is_file() else 0
        d.task_filter = load_task_filter_fit(folder, names)["chosen"] if (folder / TASK_FILTER_FILE).is_file() else 0.0
        _DRIVERS[key] = d
    return _DRIVERS[key]


def pilot_laps(cfg, model_cfg: dict | None = None, progress: bool = True) -> list[Path]:
    """DAgger's data (``data.pilot_laps``): the frames files of the laps the hierarchy of
    ``pilot_laps.checkpoints`` (a folder, or a list of them: DAgger's rounds, each driving its own laps)
    drives on every training track (the first ``pilot_laps.tracks``), recorded once per checkpoint set into
    ``<training dataset folder>-pilot<hash>``; [] when off or when `model_cfg` is not among
    ``pilot_laps.models``. Their label is the expert's, so a servant needs ``trainer.target=expert``."""
    d, pl = cfg.data, cfg.data.get("pilot_laps") or {}
    if not pl.get("checkpoints"):
        return []
    models = pl.get("models")
    if model_cfg is not None and models is not None and str(model_cfg.get("name")) not in [str(m) for m in models]:
        return []
    if d.source != "sim":
        raise ConfigError("data.pilot_laps: needs data.source=sim (a network drives the simulator)")
    if model_cfg is not None and model_cfg.get("role") != "classifier" and str(cfg.trainer.get("target")) != "expert":
        raise ConfigError("data.pilot_laps: their recorded steering is the network's own command; train on the "
                          "expert's (trainer.target=expert)")
    spec = pl.checkpoints
    folders = [Path(str(f)) for f in (spec if isinstance(spec, (list, tuple, ListConfig)) else [spec])]
    for folder in folders:
        if not folder.is_dir():
            raise ConfigError("data.pilot_laps.checkpoints: no such folder", path=folder)
    tasks = get_tasks().with_servants(pl.get("servants") or cfg.get("servants"))
    classifier = str(pl.get("classifier") or cfg.get("classifier") or "mcn")
    names = [classifier, *tasks.servants()]
    n = int(pl.get("laps_per_direction", 1))
    if n < 1:
        raise ConfigError(f"data.pilot_laps.laps_per_direction: must be >= 1, got {n}")
    takeover, giveback, seed = float(pl.get("takeover", 0.5)), float(pl.get("giveback", 0.2)), int(pl.get("seed", 500))
    tracks = list(dict.fromkeys(t for t, _s, role in sim_datasets(d, cfg.paths.data_dir) if role == "train"))
    first = pl.get("tracks")
    if first is not None:
        if isinstance(first, bool) or not isinstance(first, int) or not 1 <= first <= len(tracks):
            raise ConfigError(f"data.pilot_laps.tracks: must be a number of training tracks in 1..{len(tracks)} "
                              f"(null: all), got {first!r}")
        tracks = tracks[:first]
    out: list[Path] = []
    for folder in folders:  # DAgger's rounds: each hierarchy drives its own laps, all of them join
        files = [folder / f"{n}.safetensors" for n in names] + [folder / HANDOVER_FILE, folder / TASK_FILTER_FILE]
        drives = {p.name: file_digest(p) for p in files if p.is_file()}  # what the driver is: weights and fits
        tag = hashlib.sha256(json.dumps([drives, takeover, giveback], sort_keys=True).encode()).hexdigest()[:8]
        driver = None
        for track in tracks:
            base = sim_dataset_dir(d, cfg.paths.data_dir, seed, track, "train")
            if driver is None:
                driver = _driver(folder, classifier, tasks)  # one that fails to load is one line before any recording
            kwargs = {**_sim_options(d, cfg.paths.data_dir, "train"), "driver": driver, "takeover": takeover,
                      "giveback": giveback}
            out += _prepare(d, base.with_name(f"{base.name}-pilot{tag}"), track, seed, n, kwargs, progress)
    return out


def sim_datasets(dcfg, data_dir) -> list[tuple[str, int, str]]:
    """(track, seed, role) of every simulated dataset of a data config: each training track with each seed,
    then each validation-only track, then each test-only track, with each seed, then each training track with
    each seed of ``data.val_seeds`` (role `VAL_SEED`), then of ``data.train_seeds`` (role `TRAIN_SEED`)."""
    seeds, tracks = sim_seeds(dcfg), sim_tracks(dcfg, data_dir)
    return ([(t, s, role) for role, ts in zip(ROLES, tracks) for t in ts for s in seeds]
            + [(t, s, role) for role, seeds_of in EXTRA_SEEDS.items() for t in tracks[0] for s in seeds_of(dcfg)])


def frames_files(dcfg, data_dir: str | Path, progress: bool = True) -> list[Path]:
    """Every hmt-frames file of a data config (``cfg.data``): the simulated laps of every track and seed
    under `data_dir` (recorded and edited first if needed), or ``frames_dir``'s files."""
    d = dcfg
    if d.source == "sim":
        return [p for t, s, role in sim_datasets(d, data_dir)
                for p in ensure_sim_data(d, data_dir, progress=progress, seed=s, track=t, role=role)]
    folder = Path(str(d.frames_dir))
    if not folder.is_dir():
        raise ConfigError("data.frames_dir: no such folder", path=folder)
    files = _h5_files(folder)
    if not files:
        raise ConfigError("data.frames_dir: the folder holds no hmt-frames (.h5) files", path=folder)
    return files


def role_dirs(dcfg, data_dir, role: str) -> set[Path]:
    """The frames folders of the datasets of one role (`ROLES`, `VAL_SEED` or `TRAIN_SEED`); empty for a frames
    folder's data."""
    if dcfg.source != "sim" or (role in ("val", "test") and not dcfg.get(f"{role}_tracks")) or (
            role in EXTRA_SEEDS and not EXTRA_SEEDS[role](dcfg)):
        return set()
    return {sim_dataset_dir(dcfg, data_dir, s, t, r) / "frames" for t, s, r in sim_datasets(dcfg, data_dir)
            if r == role}


def held_out_dirs(dcfg, data_dir) -> set[Path]:
    """The frames folders whose laps are all test laps: those of ``data.test_tracks``."""
    return role_dirs(dcfg, data_dir, "test")


def data_splits(cfg, files: list[Path] | None = None, progress: bool = True) -> Splits:
    """The (training, validation, test) laps of ``cfg.data`` (`split_data`, with the validation- and
    test-only tracks' laps all on their side); `files`: `frames_files` if None."""
    if files is None:
        files = frames_files(cfg.data, cfg.paths.data_dir, progress=progress)
    return split_data(cfg.data, files, held_out=held_out_dirs(cfg.data, cfg.paths.data_dir),
                      val_only=role_dirs(cfg.data, cfg.paths.data_dir, "val"),
                      extra_val=role_dirs(cfg.data, cfg.paths.data_dir, VAL_SEED),
                      extra_train=role_dirs(cfg.data, cfg.paths.data_dir, TRAIN_SEED))


def model_task(model_cfg: dict, role: str, tasks) -> int | None:
    """The task id a servant trains on: the model's ``task`` key (name or id), else the registered task
    whose ``servant`` is this model; None (every frame with steering) for PilotNet and classifiers."""
    if role == "classifier":
        return None
    key = model_cfg.get("task")
    if key is not None:
        return tasks.by_id(int(key)).id if isinstance(key, int) or str(key).isdigit() else tasks.by_name(str(key)).id
    for t in tasks:
        if t.servant == model_cfg.get("name"):
            return t.id
    return None


def schedule_entry(cfg, model_name: str, schedule_as: str | None = None) -> tuple[int | None, int | None]:
    """(base laps, epochs) of the active schedule for a model, scaled; (None, None) without one. A model
    the schedule does not name follows the entry of its config's `schedule_as` (a lean servant trains as
    the paper servant of its task does)."""
    s = cfg.get("schedule")
    if s is not None and model_name not in s.models and schedule_as is not None:
        model_name = str(schedule_as)
    if s is None or model_name not in s.models:
        return None, None
    e = s.models[model_name]
    laps = None if e.base_laps is None else max(2, 2 * math.floor(e.base_laps / 2 * float(s.lap_scale) + 0.5))
    epochs = None if e.epochs is None else max(1, math.floor(e.epochs * float(s.scale) + 0.5))
    return laps, epochs


def choose_base_laps(cfg, model_cfg: dict) -> int | None:
    """Total base laps for this model (None: every training lap)."""
    if cfg.data.base_laps is not None:
        return int(cfg.data.base_laps)
    laps, _ = schedule_entry(cfg, str(model_cfg.get("name")), model_cfg.get("schedule_as"))
    if laps is not None:
        return laps
    if model_cfg.get("base_laps") is not None:
        return int(model_cfg["base_laps"])
    return None


def choose_epochs(cfg, model_cfg: dict, default: int = 10) -> int:
    if cfg.trainer.epochs is not None:
        return int(cfg.trainer.epochs)
    _, epochs = schedule_entry(cfg, str(model_cfg.get("name")), model_cfg.get("schedule_as"))
    if epochs is not None:
        return epochs
    return int(model_cfg.get("epochs") or default)


def split(cfg, files: list[Path], model_cfg: dict) -> tuple[list[Path], list[Path], list[Path]]:
    """(training base laps and its pilot laps, validation laps, held-out test laps) for a model."""
    train, val, test = data_splits(cfg, files)
    n = choose_base_laps(cfg, model_cfg)
    if n is not None:
        if n > len(train):
            raise ConfigError(f"data.base_laps: model {model_cfg.get('name')} wants {n} base laps but the training "
                              f"split has {len(train)} (raise data.train_laps_per_direction)")
        train = base_laps(train, n)
    train = [*train, *pilot_laps(cfg, model_cfg, progress=bool(cfg.trainer.get("progress", True)))]
    return [Path(p) for p in train], [Path(p) for p in val], [Path(p) for p in test]

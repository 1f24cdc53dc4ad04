"""Structured-config schemas of the training app (`python -m hmt_core.train`) and their validation.

The YAML files of the config groups ``trainer/``, ``data/``, ``tracking/`` and ``paths/`` (and the
``schedule`` node that ``experiment=paper_schedule`` adds) are checked against the dataclasses below:
an unknown or mistyped key, or a value of the wrong type, ends with one line such as::

    error: trainer.optimiser: unknown key (did you mean 'optimizer'? allowed: batch_size, ...)

The schemas are also registered in Hydra's ConfigStore (group ``schema``) so that
``python -m hmt_core.train --info searchpath`` and other Hydra tooling can see them.

The resolvers that the YAML files use live in `hmt_core.config.resolvers`.
"""
from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException, ValidationError

from hmt_core.errors import ConfigError

# --- schemas ---------------------------------------------------------------------------------------


@dataclass
class OptimizerConf:
    """torch.optim optimizer. ``name``: adam | adamw | sgd | rmsprop."""

    name: str = "adam"
    lr: float = 1e-3
    weight_decay: float = 0.0
    momentum: float = 0.9  # sgd, rmsprop
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])  # adam, adamw
    eps: float = 1e-8


@dataclass
class SchedulerConf:
    """Learning-rate schedule, stepped once per epoch. ``name``: none | step | exponential | cosine | plateau."""

    name: str = "none"
    step_size: int = 30  # step
    gamma: float = 0.1  # step, exponential, plateau (factor)
    patience: int = 5  # plateau: epochs without val_loss improvement before the LR drops
    min_lr: float = 0.0  # cosine (eta_min), plateau
    warmup_epochs: int = 0  # linear warm-up from lr/10 before the schedule starts


@dataclass
class AugmentConf:
    """Training-batch augmentation (hmt_core/augment.py); held-out metrics never see it."""

    mirror: float = 0.0  # probability an item is mirrored (views flipped and swapped, steering negated)
    brightness: float = 0.0  # relative brightness jitter per item: a factor in [1 - b, 1 + b]
    erase: float = 0.0  # probability an item has one random rectangle painted its mean colour


@dataclass
class InitFromConf:
    """Start from a trained checkpoint's layers instead of random weights (hmt_core.models.checkpoint.copy_layers)."""

    checkpoint: str | None = None  # a model checkpoint (.safetensors); null: random initialisation
    layers: dict[str, str] | None = None  # this model's layer -> the checkpoint's; null: every layer of the same name and shapes
    freeze: list[str] = field(default_factory=list)  # this model's copied layers that stay fixed while it trains


@dataclass
class DistillConf:
    """A classifier also learns a trained teacher's softened probabilities (knowledge distillation)."""

    teacher: str | None = None  # a classifier checkpoint (.safetensors) with the same tasks; null: off
    weight: float = 0.5  # the loss: (1 - weight) * cross-entropy + weight * T^2 * KL(teacher || student) at T
    temperature: float = 2.0  # T: both models' logits divided by it before the softmax


@dataclass
class EarlyStoppingConf:
    """Stop when ``monitor`` (a per-epoch held-out metric) has not improved by ``min_delta`` for
    ``patience`` epochs; the best epoch's weights are kept. ``patience: null`` disables it."""

    patience: int | None = 20
    min_delta: float = 0.0
    monitor: str = "val_loss"
    mode: str = "min"  # min | max


@dataclass
class TrainerConf:
    """The training loop."""

    epochs: int | None = None  # null: the schedule's (experiment=paper_schedule), else the model's, else 10
    batch_size: int = 32  # samples per step: frames, or windows (batch_size // segment_len segments)
    eval_batch_size: int = 64  # the same for held-out evaluation (with eval_segment_len)
    segment_len: int = 16  # recurrent servants: consecutive windows per training item
    eval_segment_len: int = 64
    zone_margin: int = 0  # servants: also train on this many frames either side of each run of their zone
    label_lead: int = 0  # servants: the target is the steering recorded this many frames later (the driver's lag)
    target: str = "steering"  # servants' training label: steering (recorded) | expert (the sim's noise-free expert)
    val_target: str | None = None  # the validation figure's (kept epoch, early stopping, low-pass fit); null: target
    ema_epochs: float = 0.0  # validate, keep and save a moving average of the weights over ~this many epochs; 0: off
    optimizer: OptimizerConf = field(default_factory=OptimizerConf)
    scheduler: SchedulerConf = field(default_factory=SchedulerConf)
    early_stopping: EarlyStoppingConf = field(default_factory=EarlyStoppingConf)
    augment: AugmentConf = field(default_factory=AugmentConf)
    init_from: InitFromConf = field(default_factory=InitFromConf)
    distill: DistillConf = field(default_factory=DistillConf)
    grad_clip: float | None = None  # max gradient norm
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    num_threads: int | None = None  # torch CPU threads; null: torch's default (cores / processes if DDP)
    num_workers: int = 0  # DataLoader workers
    nproc: int = 1  # >1: spawn this many local data-parallel processes (gloo on CPU, NCCL on GPUs)
    backend: str = "auto"  # torch.distributed backend: auto | gloo | nccl
    deterministic: bool = True  # torch.use_deterministic_algorithms (warn-only)
    max_minutes: float | None = None  # stop after the epoch that crosses this wall-clock budget
    resume: str | None = None  # a training-state file (<run>/checkpoints/last.state.safetensors)
    save_every: int = 1  # write the training state every N epochs
    progress: bool = True  # tqdm bars
    limit_batches: int | None = None  # at most this many training batches per epoch (smoke runs)
    smoothing: str | None = None  # servants' steering low-pass: null keeps the model's, auto fits it, or a number in [0, 1)


@dataclass
class PilotLapsConf:
    """DAgger's data (hmt_core.train.laps.pilot_laps): laps a trained hierarchy drives on every training track,
    the expert taking over off the line, each frame labelled with the noise-free expert's steering."""

    checkpoints: Any = None  # the hierarchy that drives (its folder; handover.json, task_filter.json used), or a list of
    # folders (DAgger's rounds: each drives its own laps, all of them join); null: off
    classifier: str | None = None  # its classifier (null: the config's `classifier`, else mcn)
    servants: dict[str, str] | None = None  # its servant per task (a zoo's `servants`; null: the config's, else the registry's)
    laps_per_direction: int = 1  # per training track
    tracks: int | None = None  # on the first this many training tracks (null: every one)
    seed: int = 500  # the simulator seed of these laps (not the expert laps')
    takeover: float = 0.5  # the expert takes the wheel beyond this fraction of the free half lane off the line
    giveback: float = 0.2  # ... and gives it back within this fraction
    models: list[str] | None = None  # the models that train on them besides their base laps (null: every model)


@dataclass
class DataConf:
    """Where the laps come from and how they are split. Laps are split by lap, never by frame."""

    source: str = "sim"  # sim: simulated laps recorded on first use | frames: a folder of hmt-frames files
    track: Any = "five_zone"  # sim: a track name or YAML path, or a list of names, paths and {generated: n, seed: s}
    val_tracks: Any = None  # sim: tracks whose laps are all validation laps (val_laps_per_direction each; the
    # training tracks then give none): the kept epoch and every fit chosen on roads no training saw; same forms
    test_tracks: Any = None  # sim: tracks whose laps are all test laps (no training sees them); same forms as track
    randomize: Any = "auto"  # sim: domain randomization of the training tracks' laps; auto: on for more than one track
    test_randomize: bool = False  # sim: domain randomization of the test-only tracks' laps
    keep_laps: bool = True  # sim: keep the raw lap logs after the editor (false: only the frames files; a randomized
    # lap's log is ~0.8 GB, its noise does not compress; the same seed records it again, the same, if ever needed)
    seed: Any = 0  # sim: recording seed, or a list of seeds (one dataset each, split on its own, splits joined)
    val_seeds: Any = None  # sim: more validation laps: each of these recording seeds records
    # val_seed_laps_per_direction laps each way on every training track, all validation laps, joining the training
    # datasets' own (which, and so the training and test laps, do not move); a seed of data.seed is refused
    val_seed_laps_per_direction: int | None = None  # null: val_laps_per_direction
    train_seeds: Any = None  # sim: more training laps: each of these recording seeds records
    # train_seed_laps_per_direction laps each way on every training track, all training laps, after the training
    # datasets' own (a model whose base laps are at most those reads the laps it read without them); no validation
    # or test lap moves; a seed of data.seed or data.val_seeds is refused
    train_seed_laps_per_direction: int | None = None  # null: train_laps_per_direction
    sim: dict[str, Any] = field(default_factory=dict)  # sim: extra keyword arguments of record_laps
    frames_dir: str | None = None  # frames: folder of hmt-frames files
    train_laps_per_direction: int = 4
    test_laps_per_direction: int = 2
    test_track_laps_per_direction: int | None = None  # sim: laps per direction of each test-only track (null: as above)
    val_laps_per_direction: int = 0  # per-epoch validation / early stopping laps; 0: the test laps (as the paper)
    split_seed: int = 0
    base_laps: int | None = None  # laps the model trains on (half cw, half ccw); null: schedule/model/all
    cache: Any = "auto"  # keep the frames in memory: true, false, or auto (when they fit in a quarter of the
    # memory available; hmt_core.data.datasets.cache_fits)
    pilot_laps: PilotLapsConf = field(default_factory=PilotLapsConf)  # sim: DAgger's laps, added to the base laps


@dataclass
class TrackingConf:
    """MLflow. The store is a SQLite database (MLflow 3 has no file store); artifacts are files."""

    enabled: bool = True
    uri: str = "sqlite:///runs/mlflow.db"
    artifact_dir: str = "runs/mlartifacts"
    experiment: str = "hmt"
    run_name: str | None = None
    parent_run_id: str | None = None  # nest this run under an existing run (multiruns set it themselves)
    log_checkpoint: bool = True  # also store the safetensors checkpoint as an artifact
    tags: dict[str, str] = field(default_factory=dict)


@dataclass
class PathsConf:
    root: str = "."
    data_dir: str = "data"
    output_dir: str = "runs"
    run_dir: str | None = None  # null: Hydra's run folder, else <output_dir>/train/<time>_<model>


@dataclass
class ScheduleEntry:
    base_laps: int | None = None
    epochs: int | None = None
    # trainer keys for this model alone, merged over `trainer`, e.g. {scheduler: {warmup_epochs: 1}}; a
    # trainer.* key on the command line still wins (`command_line_wins`)
    trainer: dict[str, Any] = field(default_factory=dict)


@dataclass
class ScheduleConf:
    """A training schedule (the paper's Table 1): base laps and epochs per model config name."""

    name: str = "custom"  # the schedule's name: the demo's output folder (runs/<name>)
    scale: float = 1.0  # multiplies every model's epochs
    lap_scale: float = 1.0  # multiplies every model's base laps (rounded to an even number >= 2)
    models: dict[str, ScheduleEntry] = field(default_factory=dict)


@dataclass
class SearchConf:
    """Architecture search objective (hparams_search=...): see `hmt_core.train.objective_value`."""

    metric: str = "val_mse"  # a validation figure (val_mse, val_accuracy): never a test one
    bound: float = 20.0  # the paper: MSE above 20 (10% of the steering range) needs more work
    penalty: float = 10.0
    cost: str = "params"  # params | macs (multiply-accumulates per live step)


SCHEMAS: dict[str, type] = {
    "trainer": TrainerConf,
    "data": DataConf,
    "tracking": TrackingConf,
    "paths": PathsConf,
    "schedule": ScheduleConf,
    "search": SearchConf,
}


# --- the apps' own keys ----------------------------------------------------------------------------
# Each command's top-level keys (conf/<verb>.yaml) with their types. `check_app` checks a composed app
# config against its schema before the app runs: ``hmt sim laps=abc`` ends with
# ``error: laps: Value 'abc' of type 'str' could not be converted to int``. Only the keys named here are
# checked (an experiment bundle may add others); Hydra itself refuses a key the config does not have.


@dataclass
class SimAppConf:
    track: str = "five_zone"
    vehicle: str = "xmaxx"
    camera: str = "zed"
    laps: int = 2
    directions: list[str] = field(default_factory=lambda: ["cw", "ccw"])
    seed: int = 0
    frame_rate: float | None = None
    randomize: bool = False
    out_dir: str = "data/laps"
    progress: bool = True
    profile: bool = True


@dataclass
class SimGenerateAppConf:
    """`hmt sim generate` (conf/sim_generate.yaml): procedural tracks (hmt_core.sim.generate)."""

    n: int = 10
    seed: int = 0
    out: str = "tracks/generated"
    overwrite: bool = False
    prefix: str = "gen"
    vehicle: str = "xmaxx"
    tasks: Any = None  # a list of task names or ids
    lane_width: Any = field(default_factory=lambda: [1.3, 1.6])  # a number or [low, high]
    min_radius: float = 1.4
    max_radius: float = 12.0
    straight: Any = field(default_factory=lambda: [1.5, 6.0])
    pieces: Any = field(default_factory=lambda: [7, 11])
    cone_spacing: float = 0.7
    cone_radius: float = 0.06
    max_tries: int = 400
    progress: bool = True


@dataclass
class DriveSimConf:
    track: str = "five_zone"
    direction: str = "ccw"
    laps: int = 1
    seed: int = 0
    randomize: bool = False
    vehicle: str = "xmaxx"
    camera: str = "zed"
    frame_rate: float | None = None


@dataclass
class DeployCameraConf:
    device: Any = 0  # an OpenCV device index or a path
    width: int = 1344
    height: int = 376
    frame_rate: float = 15.0
    max_failed_reads: int = 5
    max_frame_age_ms: float = 150.0


@dataclass
class DeployArduinoConf:
    port: str = "/dev/ttyACM0"
    baudrate: int = 115200
    max_age_ms: float = 100.0
    board_id: Any = None
    handshake_s: float = 3.0
    stall_ms: float = 100.0


@dataclass
class ThrottlePwmConf:
    neutral_us: float = 1500.0
    full_us: float = 2000.0


@dataclass
class DeployConf:
    name: str = "xmaxx"
    track: str = "five_zone"
    direction: str = "ccw"
    camera: DeployCameraConf = field(default_factory=DeployCameraConf)
    arduino: DeployArduinoConf = field(default_factory=DeployArduinoConf)
    rate_hz: float = 15.0
    calibration: Any = None
    throttle_pwm: ThrottlePwmConf = field(default_factory=ThrottlePwmConf)
    start_mode: str = "manual"
    mode_request: Any = None  # {source: switch|key|none, engage_above_us, release_below_us}: checked by the drive app
    intent_channel: Any = None  # {left_below_us, right_above_us} or null (no intent channel): checked by the drive app


@dataclass
class DriveAppConf:
    platform: str = "sim"
    mode: str = "autonomous"
    pilot: str = "expert"
    classifier: str = "mcn"
    pilot_throttle: float = 0.5
    smoothing: Any = None
    handover: Any = None
    task_filter: Any = None  # the MCN's probabilities filtered over time: a stay probability, auto (the fit), null: off
    threads: int = 1
    providers: Any = None
    eager: bool = True
    warm: Any = None
    intents: Any = None  # a track with forks: the route per fork passage (a queue, or "random")
    destination: str | None = None  # or where to go: the planner makes the queue
    out_dir: str = "data/drive"
    max_seconds: float = 0.0
    profile: bool = True
    sim: DriveSimConf = field(default_factory=DriveSimConf)
    deploy: DeployConf = field(default_factory=DeployConf)


@dataclass
class EditAppConf:
    input: Any = None  # a folder, a file or a list of files
    output: str | None = None
    calibration: Any = None
    zone_spec: str | None = None
    allow_unlabelled: bool = False
    overwrite: bool = False
    compression: str | None = "lzf"
    progress: bool = True


@dataclass
class LaplogAppConf:
    files: Any = None
    repair: bool = True
    keep_original: bool = False


@dataclass
class RunsAppConf:
    limit: int = 50
    model: str | None = None
    parent: str | None = None
    pareto: str | None = None
    max_params: int | None = None
    format: str = "table"
    tracking: TrackingConf = field(default_factory=TrackingConf)
    paths: PathsConf = field(default_factory=PathsConf)


@dataclass
class SummaryAppConf:
    all: bool = False
    readme: str | None = None


@dataclass
class TrainAppConf:
    seed: int = 0
    objective: str | None = None


@dataclass
class EvalClosedLoopConf:
    enabled: bool = True
    track: str = "five_zone"
    laps: int = 3
    directions: list[str] = field(default_factory=lambda: ["cw", "ccw"])
    seed: int = 1
    video: bool = True
    baseline: bool = True
    intents: Any = None  # a track with forks: a queue of routes per fork passage, or "random"
    destination: str | None = None  # or a route / named segment the decision engine's planner reaches
    randomize: bool = False  # the simulator's domain randomization while driving (lighting, floor, cones, camera)
    attribution: bool = False  # also run the other pilots on each run's frames: where the closed-loop error lies
    workers: int = 1  # the held-out-track benchmark (tracks=[...]): tracks driven at once, one process each
    zone_routed: bool = False  # tracks=[...]: also drive the hierarchy routed by the true zone (a perfect MCN)


@dataclass
class EvalReferenceConf:
    laps: int = 0  # fresh laps each way scored against the noise-free expert (hmt_core.evaluate.reference); 0: off
    seed: int = 101  # their simulator seed (no recorded data uses it)


@dataclass
class EvaluateAppConf:
    checkpoints: str = ""
    classifier: str = "mcn"
    baseline: str | None = "pilotnet"
    baseline_throttle: float = 0.5
    handover: Any = 0
    task_filter: Any = 0
    smoothing: Any = None
    out_dir: str | None = None
    tracks: Any = None  # the held-out-track benchmark: a list of track names or files
    closed_loop: EvalClosedLoopConf = field(default_factory=EvalClosedLoopConf)
    expert_reference: EvalReferenceConf = field(default_factory=EvalReferenceConf)
    tracking: TrackingConf = field(default_factory=TrackingConf)
    paths: PathsConf = field(default_factory=PathsConf)


@dataclass
class StudyClosedLoopConf:
    enabled: bool = True
    laps: int = 1
    seed: int = 1
    video: bool = True
    baseline: bool = True


@dataclass
class DemoAppConf:
    out_dir: str = "runs/demo"
    seed: int = 0
    classifier: str = "mcn"
    baseline: str = "pilotnet"
    handover: Any = 0
    task_filter: Any = 0
    reuse_models: bool = False
    dagger: int = 0  # rounds of DAgger after the first training: data.pilot_laps.models again on the laps the hierarchy drives
    dagger_trainer: dict[str, Any] = field(default_factory=dict)  # trainer keys of the DAgger rounds' trainings
    closed_loop: StudyClosedLoopConf = field(default_factory=StudyClosedLoopConf)
    expert_reference: EvalReferenceConf = field(default_factory=EvalReferenceConf)
    tracking: TrackingConf = field(default_factory=TrackingConf)
    paths: PathsConf = field(default_factory=PathsConf)


@dataclass
class EfficiencyAppConf:
    out_dir: str = "runs/efficiency"
    seed: int = 0
    classifier: str = "mcn"
    classifier_checkpoint: str | None = None
    baseline: str = "pilotnet"
    base_laps: list[int] = field(default_factory=lambda: [2, 4, 8])
    handover: Any = 0
    reuse_models: bool = False
    closed_loop: StudyClosedLoopConf = field(default_factory=StudyClosedLoopConf)
    tracking: TrackingConf = field(default_factory=TrackingConf)
    paths: PathsConf = field(default_factory=PathsConf)


# config name (conf/<name>.yaml) -> the schema of its own keys
APP_SCHEMAS: dict[str, type] = {
    "sim": SimAppConf, "sim_generate": SimGenerateAppConf, "drive": DriveAppConf, "edit": EditAppConf, "laplog": LaplogAppConf,
    "runs": RunsAppConf, "summary": SummaryAppConf, "train": TrainAppConf, "evaluate": EvaluateAppConf,
    "demo": DemoAppConf, "efficiency": EfficiencyAppConf,
}


def register_schemas() -> None:
    """Store every schema in Hydra's ConfigStore (group ``schema``); idempotent."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    for name, cls in SCHEMAS.items():
        cs.store(group="schema", name=name, node=cls, provider="hmt")


def smoothing_value(value, what: str, path=None) -> float:
    """A steering low-pass coefficient (a model's `smoothing`, `trainer.smoothing`, drive/evaluate
    `smoothing=`) as a float in [0, 1); anything else is a one-line ConfigError naming `what`."""
    try:
        v = -1.0 if isinstance(value, bool) else float(value)
    except (TypeError, ValueError):
        v = -1.0
    if not 0.0 <= v < 1.0:
        raise ConfigError(f"{what} must be a number in [0, 1), got {value!r}", path=path)
    return v


def warm_value(value) -> float | None:
    """A live step's ``warm`` (the MCN probability from which a servant encodes every frame ahead of a
    switch to it): None (off) or a number in (0, 1]; anything else is a one-line ConfigError."""
    if value is None:
        return None
    try:
        v = -1.0 if isinstance(value, bool) else float(value)
    except (TypeError, ValueError):
        v = -1.0
    if not 0.0 < v <= 1.0:
        raise ConfigError(f"warm must be null or a probability in (0, 1], got {value!r}")
    return v


def task_filter_value(value, allow_auto: bool = False) -> float | str:
    """A config's ``task_filter`` (the dispatcher's filter of the MCN's probabilities over time: the
    probability that the driving task stays from one frame to the next): 0 or null (off: the paper's
    per-frame choice), a number in [0, 1), or ``auto`` where `allow_auto` (evaluate fits it on the
    validation laps: `Dispatcher.fit_task_filter`); anything else is a one-line ConfigError."""
    if value is None:
        return 0.0
    if isinstance(value, str) and value.strip().lower() == "auto":
        if allow_auto:
            return "auto"
        raise ConfigError("task_filter=auto is fitted on validation laps by evaluate (its report names the value); "
                          "give that number here")
    try:
        v = -1.0 if isinstance(value, bool) else float(value)
    except (TypeError, ValueError):
        v = -1.0
    if not 0.0 <= v < 1.0:
        raise ConfigError("task_filter must be a probability in [0, 1) (0: off)" + (" or auto" if allow_auto else "")
                          + f", got {value!r}")
    return v


def handover_value(value, allow_auto: bool = False) -> int | str:
    """A config's ``handover``: a number of frames >= 0 (null: 0), or ``auto`` where `allow_auto`
    (evaluate, the demo and the study fit it on the validation laps: `Dispatcher.fit_handover`)."""
    if value is None:
        return 0
    if isinstance(value, str) and value.strip().lower() == "auto":
        if allow_auto:
            return "auto"
        raise ConfigError("handover=auto is fitted on validation laps by evaluate (its report names the value); "
                          "give that number of frames here")
    try:
        w = int(value)
    except (TypeError, ValueError):
        w = -1
    if w < 0 or (isinstance(value, float) and value != w):
        raise ConfigError("handover must be a number of frames >= 0" + (" or auto" if allow_auto else "") +
                          f", got {value!r}")
    return w


def _seed_list(value, key: str, what: str = "") -> list[int]:
    """One integer or a list of distinct ones, as a list; anything else is one line naming `key`."""
    seeds = list(value) if isinstance(value, (list, tuple, ListConfig)) else [value]
    if not seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds) or len(set(seeds)) < len(seeds):
        raise ConfigError(f"{key}: must be an integer or a list of distinct integers{what}, got {value!r}")
    return [int(s) for s in seeds]


def sim_seeds(dcfg) -> list[int]:
    """The recording seeds of a sim data config: ``data.seed`` is one integer or a list of distinct ones."""
    return _seed_list(dcfg.seed, "data.seed")


def _extra_seeds(dcfg, key: str, clashes) -> list[int]:
    """The seeds of ``data.<key>`` (null, one integer or a list of distinct ones) as a list; a seed found in
    one of `clashes` ((what it is there, those seeds, what would become of its laps)) is one line."""
    value = dcfg.get(key)
    if value is None:
        return []
    seeds = _seed_list(value, f"data.{key}", " (or null)")
    for what, other, consequence in clashes:
        both = sorted(set(seeds) & set(other))
        if both:
            raise ConfigError(f"data.{key}: seed {both[0]} is {what}: its laps would be {consequence}")
    return seeds


def val_seed_list(dcfg) -> list[int]:
    """The recording seeds of a sim data config's extra validation laps (``data.val_seeds``: null, one integer or
    a list of distinct ones, none of them a training seed of ``data.seed``)."""
    return _extra_seeds(dcfg, "val_seeds", [("a training seed too (data.seed)", sim_seeds(dcfg),
                                              "trained on and validated on")])


def train_seed_list(dcfg) -> list[int]:
    """The recording seeds of a sim data config's extra training laps (``data.train_seeds``: null, one integer or
    a list of distinct ones, none of them a seed of ``data.seed`` or ``data.val_seeds``)."""
    return _extra_seeds(dcfg, "train_seeds", [("a seed of data.seed too", sim_seeds(dcfg), "recorded twice"),
                                              ("a seed of data.val_seeds too", val_seed_list(dcfg),
                                               "trained on and validated on")])


def train_seed_laps(dcfg) -> int:
    """Laps per direction each seed of ``data.train_seeds`` records on each training track."""
    own = dcfg.get("train_seed_laps_per_direction")
    return int(dcfg.train_laps_per_direction) if own is None else int(own)


def val_seed_laps(dcfg) -> int:
    """Laps per direction each seed of ``data.val_seeds`` records on each training track."""
    own = dcfg.get("val_seed_laps_per_direction")
    return int(dcfg.get("val_laps_per_direction") or 0) if own is None else int(own)


# --- validation ------------------------------------------------------------------------------------


def _field_names(cls) -> list[str]:
    return [f.name for f in fields(cls)]


def _unknown_key_message(prefix: str, key: str, cls) -> str:
    names = _field_names(cls)
    close = difflib.get_close_matches(key, names, n=1, cutoff=0.5)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return f"{prefix}{key}: unknown key ({hint}allowed: {', '.join(names)})"


def _schema_at(cls, parts: list[str]):
    """Walk a dotted key through nested dataclasses. Returns (cls, bad part index) or (None, -1)."""
    for i, part in enumerate(parts):
        if cls is None or not is_dataclass(cls):
            return None, -1  # inside a free-form dict (data.sim, tracking.tags, schedule.models)
        names = {f.name: f for f in fields(cls)}
        if part not in names:
            return cls, i
        t = names[part].type
        cls = _resolve_type(cls, t)
    return None, -1


def _resolve_type(owner, t):
    if isinstance(t, str):  # `from __future__ import annotations`: types are strings
        t = t.split("|")[0].strip()
        return globals().get(t)
    return t if is_dataclass(t) else None


def check_overrides(args: list[str]) -> None:
    """Refuse a command-line override of an unknown schema key with one line (before Hydra's own
    multi-line composition error). ``+key=`` (append) overrides are left to the schema check."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    plain = [a for a in args if "=" in a and not a.startswith("-")]
    try:
        parsed = OverridesParser.create().parse_overrides(plain)
    except HydraException:
        return  # let Hydra report its own syntax errors
    for ov in parsed:
        if ov.is_add() or ov.is_force_add() or ov.package is not None:
            continue
        parts = ov.key_or_group.split(".")
        if parts[0] not in SCHEMAS or len(parts) < 2:
            continue
        cls, bad = _schema_at(SCHEMAS[parts[0]], parts[1:])
        if cls is not None:
            prefix = ".".join(parts[: bad + 1]) + "."
            raise ConfigError(_unknown_key_message(prefix, parts[bad + 1], cls))


def _plain_error(e: OmegaConfBaseException, prefix: str, cls) -> ConfigError:
    msg = str(e).splitlines()[0]
    key = getattr(e, "full_key", None) or getattr(e, "key", None) or ""
    if isinstance(e, ConfigKeyError) and key:
        parts = str(key).split(".")
        owner, bad = _schema_at(cls, parts)
        if owner is not None:
            head = prefix + ".".join(parts[:bad]) + ("." if bad else "")
            return ConfigError(_unknown_key_message(head, parts[bad], owner))
    where = f"{prefix}{key}: " if key else prefix.rstrip(".") + ": "
    if isinstance(e, ValidationError):
        msg = msg.replace("Integer", "int").replace("Float", "float").replace("Boolean", "bool")
        if "is not a ListConfig, list or tuple" in msg:
            msg = f"must be a list ([a,b,...]), got {e.value!r}" if getattr(e, "value", None) is not None else "must be a list"
        elif "is not a subclass of" in msg or "is not a DictConfig" in msg or "Invalid type assigned" in msg:
            msg = f"must be a mapping ({{key: value}}), got {e.value!r}" if getattr(e, "value", None) is not None else msg
    return ConfigError(where + msg)


def validate_section(name: str, node) -> DictConfig:
    """A config section merged onto its schema (types converted, defaults filled). Raises ConfigError."""
    cls = SCHEMAS[name]
    base = OmegaConf.structured(cls)
    if node is None:
        return base
    if not isinstance(node, (dict, DictConfig)):
        raise ConfigError(f"{name}: must be a mapping, got {node!r}")
    try:
        return OmegaConf.merge(base, node)
    except OmegaConfBaseException as e:
        raise _plain_error(e, name + ".", cls) from None


def validate(cfg: DictConfig) -> DictConfig:
    """The training config, resolved, with trainer/data/tracking/paths(/schedule/search) checked against
    their schemas. Returns a new (resolved, writable) DictConfig; the input is not changed."""
    try:
        plain = OmegaConf.to_container(cfg, resolve=True)
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", "") or ""
        raise ConfigError(f"{key}: {str(e).splitlines()[0]}" if key else str(e).splitlines()[0]) from None
    plain.pop("hydra", None)
    out = OmegaConf.create(plain)
    for name in ("trainer", "data", "tracking", "paths"):
        out[name] = validate_section(name, plain.get(name))
    for name in ("schedule", "search"):
        if plain.get(name) is not None:
            out[name] = validate_section(name, plain.get(name))
    _apply_schedule_trainer(out, str((plain.get("model") or {}).get("name")))
    _check_values(out)
    return out


def _pick(node: DictConfig, cls, prefix: str = "") -> dict:
    """The keys of `node` that `cls` names (interpolations resolved), nested dataclasses followed; a
    ``???`` value is left out (the app says what is missing)."""
    out: dict = {}
    types = {f.name: f.type for f in fields(cls)}
    for name, t in types.items():
        if name not in node or OmegaConf.is_missing(node, name):
            continue
        value = node[name]
        sub = _resolve_type(cls, t)
        if is_dataclass(sub):
            if not isinstance(value, DictConfig):
                raise ConfigError(f"{prefix}{name}: must be a mapping ({{key: value}}), got {value!r}")
            out[name] = _pick(value, sub, f"{prefix}{name}.")
        elif isinstance(value, (DictConfig, ListConfig)):
            out[name] = OmegaConf.to_container(value, resolve=True)
        else:
            out[name] = value
    return out


def check_app(name: str, cfg: DictConfig, sections: tuple[str, ...] = ()) -> None:
    """Check an app's composed config (conf/<name>.yaml) against its schema (`APP_SCHEMAS`) and the
    training sections it forwards (`sections`, e.g. ``data``, ``trainer``): ConfigError naming the key
    and the type it needs. The config is not changed."""
    cls = APP_SCHEMAS.get(name)
    try:
        if cls is not None:
            try:
                OmegaConf.merge(OmegaConf.structured(cls), _pick(cfg, cls))
            except OmegaConfBaseException as e:
                raise _plain_error(e, "", cls) from None
        for section in sections:
            if section in SCHEMAS and cfg.get(section) is not None:
                validate_section(section, OmegaConf.to_container(cfg[section], resolve=True))
    except ConfigError:
        raise
    except OmegaConfBaseException as e:  # an interpolation that does not resolve
        key = getattr(e, "full_key", "") or ""
        raise ConfigError(f"{key}: {str(e).splitlines()[0]}" if key else str(e).splitlines()[0]) from None


def _apply_schedule_trainer(cfg: DictConfig, model: str) -> None:
    """Merge the schedule entry's ``trainer`` keys for this model over ``cfg.trainer`` (checked against
    the trainer schema: a wrong key names ``schedule.models.<model>.trainer``)."""
    s = cfg.get("schedule")
    if s is None or model not in s.models or not s.models[model].trainer:
        return
    try:
        cfg.trainer = OmegaConf.merge(OmegaConf.structured(TrainerConf), OmegaConf.to_container(cfg.trainer),
                                      OmegaConf.to_container(s.models[model].trainer))
    except OmegaConfBaseException as e:
        raise _plain_error(e, f"schedule.models.{model}.trainer.", TrainerConf) from None


def command_line_wins(cfg: DictConfig, overrides) -> None:
    """Let the command line's ``trainer.*`` keys win over the active schedule entry's ``trainer:`` keys for
    the model (which `validate` merges over ``cfg.trainer``): each key an override names that the entry also
    sets is written into the entry with the value the composed config holds. `overrides`: the run's
    override strings (Hydra's ``overrides.task``: the command line's, a sweep job's parameters)."""
    s, model = cfg.get("schedule"), str(OmegaConf.select(cfg, "model.name", default=None))
    if s is None or model not in (s.get("models") or {}) or not s.models[model].get("trainer"):
        return
    entry = s.models[model].trainer
    for o in overrides:
        key = str(o).lstrip("+").split("=", 1)[0]
        if key.startswith("trainer.") and OmegaConf.select(entry, key[len("trainer."):], default=None) is not None:
            OmegaConf.update(entry, key[len("trainer."):], OmegaConf.select(cfg, key), merge=False)


def _choice(value, allowed, key):
    if value not in allowed:
        raise ConfigError(f"{key}: must be one of {', '.join(allowed)}, got {value!r}")


def _check_values(cfg: DictConfig) -> None:
    t, d = cfg.trainer, cfg.data
    _choice(t.optimizer.name, ("adam", "adamw", "sgd", "rmsprop"), "trainer.optimizer.name")
    _choice(t.scheduler.name, ("none", "step", "exponential", "cosine", "plateau"), "trainer.scheduler.name")
    _choice(t.early_stopping.mode, ("min", "max"), "trainer.early_stopping.mode")
    _choice(t.backend, ("auto", "gloo", "nccl"), "trainer.backend")
    _choice(d.source, ("sim", "frames"), "data.source")
    if not (t.device in ("auto", "cpu", "cuda") or str(t.device).startswith("cuda:")):
        raise ConfigError(f"trainer.device: must be auto, cpu, cuda or cuda:N, got {t.device!r}")
    for key in ("batch_size", "eval_batch_size", "segment_len", "eval_segment_len", "nproc", "save_every"):
        if t[key] < 1:
            raise ConfigError(f"trainer.{key}: must be >= 1, got {t[key]}")
    if t.epochs is not None and t.epochs < 1:
        raise ConfigError(f"trainer.epochs: must be >= 1, got {t.epochs}")
    if not (t.ema_epochs >= 0 and math.isfinite(t.ema_epochs)):
        raise ConfigError(f"trainer.ema_epochs: must be a number of epochs >= 0 (0: off), got {t.ema_epochs}")
    if not 0.0 <= t.distill.weight <= 1.0:
        raise ConfigError(f"trainer.distill.weight: must be in [0, 1], got {t.distill.weight}")
    if not (t.distill.temperature > 0 and math.isfinite(t.distill.temperature)):
        raise ConfigError(f"trainer.distill.temperature: must be > 0, got {t.distill.temperature}")
    if t.zone_margin < 0:
        raise ConfigError(f"trainer.zone_margin: must be >= 0 frames, got {t.zone_margin}")
    if t.label_lead < 0:
        raise ConfigError(f"trainer.label_lead: must be >= 0 frames, got {t.label_lead}")
    if t.target not in ("steering", "expert"):
        raise ConfigError(f"trainer.target: must be steering or expert, got {t.target!r}")
    if t.val_target not in (None, "steering", "expert"):
        raise ConfigError(f"trainer.val_target: must be steering or expert (or null: trainer.target), got {t.val_target!r}")
    if t.optimizer.lr <= 0 or not math.isfinite(t.optimizer.lr):
        raise ConfigError(f"trainer.optimizer.lr: must be > 0, got {t.optimizer.lr}")
    if d.train_laps_per_direction < 1:
        raise ConfigError(f"data.train_laps_per_direction: must be >= 1, got {d.train_laps_per_direction}")
    if d.test_laps_per_direction < (0 if d.test_tracks else 1):  # with test tracks, the training tracks may hold none
        raise ConfigError(f"data.test_laps_per_direction: must be >= {0 if d.test_tracks else 1}, got "
                          f"{d.test_laps_per_direction}")
    if d.test_track_laps_per_direction is not None and d.test_track_laps_per_direction < 1:
        raise ConfigError(f"data.test_track_laps_per_direction: must be >= 1 (or null), got "
                          f"{d.test_track_laps_per_direction}")
    if d.val_laps_per_direction < 0:
        raise ConfigError(f"data.val_laps_per_direction: must be >= 0, got {d.val_laps_per_direction}")
    if d.base_laps is not None and (d.base_laps < 2 or d.base_laps % 2):
        raise ConfigError(f"data.base_laps: must be an even number >= 2 (half cw, half ccw), got {d.base_laps}")
    if d.source == "sim":
        sim_seeds(d)
    for key, seeds_of, laps_of, role in (("val_seeds", val_seed_list, val_seed_laps, "validation"),
                                         ("train_seeds", train_seed_list, train_seed_laps, "training")):
        if d.get(key) is None:
            continue
        if d.source != "sim":
            raise ConfigError(f"data.{key}: simulated laps only (data.source=sim), got data.source={d.source}")
        seeds_of(d)
        if laps_of(d) < 1:
            counts = key.replace("seeds", "laps_per_direction")
            raise ConfigError(f"data.{key}: needs data.{key[:-1]}_laps_per_direction (or data.{counts}) >= 1 (the "
                              f"{role} laps each seed records per direction), got {laps_of(d)}")
    if d.source == "frames" and not d.frames_dir:
        raise ConfigError("data.frames_dir: data.source=frames needs a folder of hmt-frames files")
    if not str(cfg.tracking.uri).strip():
        raise ConfigError("tracking.uri: must not be empty")

"""`python -m hmt_core.train model=<name>`: train one network of the zoo (MCN, SRN zone 1-5, PilotNet).

Config: ``conf/train.yaml`` with groups ``model``, ``paths``, ``data``, ``trainer``, ``tracking``,
``experiment`` (``paper_schedule``: the paper's Table 1) and ``hparams_search`` (Optuna). See
``docs/training.md``. In code, `train(cfg)` does the same on a composed config and returns the metrics,
the checkpoint path and the MLflow run id (the demo calls it in-process).

Losses as in the paper: softmax cross-entropy for classifiers; TensorFlow's ``l2_loss`` (half the sum
of squared errors, steering in [-100, 100]) for servants. Metrics always on held-out laps: accuracy and
confusion matrices (per direction) for classifiers, MSE (per direction) for servants.

Recurrent servants train on segments: an item is ``history - 1 + L`` consecutive frames whose L
windows target L steering values; the frames are encoded once per item and the windows are formed
from their features, about ``history`` times less work than encoding every window separately.
"""
from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from omegaconf import DictConfig, OmegaConf

from . import distributed as ddp
from .augment import augment_batch
from hmt_core.errors import ConfigError
from hmt_core.config.schema import validate

log = logging.getLogger("hmt_core.train")
DEFAULT_EPOCHS = 10
_DIR_ORDER = {"cw": 0, "ccw": 1}


# --- small pieces ----------------------------------------------------------------------------------


def pick_device(name: str, info: ddp.DistInfo | None = None) -> torch.device:
    """``auto``: CUDA when there is one (a rank's own GPU in a data-parallel job), else CPU."""
    info = info or ddp.DistInfo()
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"trainer.device: {name!r} asked for but CUDA is not available (use cpu or auto)")
        if name == "cuda":
            return torch.device("cuda", info.local_rank % torch.cuda.device_count())
    return torch.device(name)


def seed_everything(seed: int) -> None:
    import random

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class LrSchedule:
    """Per-epoch learning rate: optional linear warm-up, then none | step | exponential | cosine, or
    plateau (multiply by ``gamma`` after ``patience`` epochs without val_loss improvement). Its state
    is plain JSON (resume without pickle)."""

    def __init__(self, scfg, base_lr: float, epochs: int):
        self.c, self.base, self.epochs = scfg, float(base_lr), int(epochs)
        self.state = {"factor": 1.0, "best": None, "bad": 0}

    def lr(self, epoch: int) -> float:
        c, w = self.c, int(self.c.warmup_epochs)
        if epoch < w:
            return self.base * (0.1 + 0.9 * epoch / w)
        e = epoch - w
        if c.name == "step":
            f = c.gamma ** (e // max(1, c.step_size))
        elif c.name == "exponential":
            f = c.gamma**e
        elif c.name == "cosine":
            span = max(1, self.epochs - w)
            return c.min_lr + (self.base - c.min_lr) * 0.5 * (1 + math.cos(math.pi * min(e, span) / span))
        elif c.name == "plateau":
            return max(c.min_lr, self.base * self.state["factor"])
        else:
            f = 1.0
        return self.base * f

    def observe(self, val_loss: float) -> None:
        if self.c.name != "plateau":
            return
        s = self.state
        if s["best"] is None or val_loss < s["best"]:
            s["best"], s["bad"] = val_loss, 0
        else:
            s["bad"] += 1
            if s["bad"] > self.c.patience:
                s["factor"] *= self.c.gamma
                s["bad"] = 0


class EarlyStopping:
    """Patience on a held-out metric; remembers the best epoch. State is plain JSON."""

    def __init__(self, ecfg):
        self.c = ecfg
        self.state = {"best": None, "best_epoch": -1, "bad": 0}

    def update(self, value: float, epoch: int) -> bool:
        s, sign = self.state, (1.0 if self.c.mode == "min" else -1.0)
        if s["best"] is None or sign * (s["best"] - value) > self.c.min_delta:
            s["best"], s["best_epoch"], s["bad"] = float(value), epoch, 0
            return True
        s["bad"] += 1
        return False

    @property
    def should_stop(self) -> bool:
        return self.c.patience is not None and self.state["bad"] >= int(self.c.patience)


class WeightAverage:
    """An exponential moving average of a model's weights (``trainer.ema_epochs``), the weights that
    validation, early stopping and the checkpoint then see. After step k the average is
    ``a = d_k * a + (1 - d_k) * w`` with ``d_k = min(1 - 1 / (epochs * steps_per_epoch), (k - 1) / k)``:
    the plain mean of every step's weights until the horizon of about `epochs` epochs is reached, so the
    random initial weights are forgotten at once. Non-float entries (counters) are copied."""

    def __init__(self, model: torch.nn.Module, epochs: float, steps_per_epoch: int):
        self.decay = 1.0 - 1.0 / max(1.0, float(epochs) * max(1, int(steps_per_epoch)))
        self.steps = 0
        self.avg = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.steps += 1
        d = min(self.decay, (self.steps - 1) / self.steps)
        for k, v in model.state_dict().items():
            a = self.avg[k]
            if a.is_floating_point():
                a.mul_(d).add_(v.detach(), alpha=1.0 - d)
            else:
                a.copy_(v)

    @contextlib.contextmanager
    def swapped_in(self, model: torch.nn.Module):
        """The averaged weights in `model` for the block, the trained ones back after it."""
        own = {k: v.detach().clone() for k, v in model.state_dict().items()}
        model.load_state_dict(self.avg)
        try:
            yield
        finally:
            model.load_state_dict(own)

    def state(self) -> dict[str, torch.Tensor]:
        return {f"ema/{k}": v.detach().cpu() for k, v in self.avg.items()}

    def load(self, tensors: dict[str, torch.Tensor], steps: int) -> None:
        for k in self.avg:
            if f"ema/{k}" in tensors:
                self.avg[k].copy_(tensors[f"ema/{k}"])
        self.steps = int(steps)


def make_optimizer(ocfg, params) -> torch.optim.Optimizer:
    n = ocfg.name
    if n == "adam":
        return torch.optim.Adam(params, lr=ocfg.lr, betas=tuple(ocfg.betas), eps=ocfg.eps,
                                weight_decay=ocfg.weight_decay)
    if n == "adamw":
        return torch.optim.AdamW(params, lr=ocfg.lr, betas=tuple(ocfg.betas), eps=ocfg.eps,
                                 weight_decay=ocfg.weight_decay)
    if n == "sgd":
        return torch.optim.SGD(params, lr=ocfg.lr, momentum=ocfg.momentum, weight_decay=ocfg.weight_decay)
    return torch.optim.RMSprop(params, lr=ocfg.lr, momentum=ocfg.momentum, eps=ocfg.eps,
                               weight_decay=ocfg.weight_decay)


def fit_input(x: torch.Tensor, shape: tuple[int, int, int]) -> torch.Tensor:
    """Frames (..., C, H, W) uint8 resized (area) to the model's input H x W when they differ, so a model
    built with a smaller ``model.input`` trains on the full-size frames. Stays uint8."""
    c, h, w = shape
    if x.shape[-3] != c:
        raise ConfigError(f"model.input: the model takes {c} channels, the frames have {x.shape[-3]}")
    if tuple(x.shape[-2:]) == (h, w):
        return x
    lead = x.shape[:-3]
    y = F.interpolate(x.reshape(-1, *x.shape[-3:]).float(), size=(h, w), mode="area")
    return y.round_().clamp_(0, 255).to(torch.uint8).reshape(*lead, c, h, w)


def _stack(values: list) -> torch.Tensor:
    return torch.from_numpy(np.stack([v.numpy() if isinstance(v, torch.Tensor) else np.asarray(v) for v in values]))


def collate(items: list):
    """Batch dataset items ((x, y) tuples or dicts of tensors) with numpy's single-threaded stack: on a
    busy CPU torch.stack of uint8 frames waits on its thread pool (measured 5-70 ms vs 1 ms a batch)."""
    first = items[0]
    if isinstance(first, dict):
        return {k: _stack([it[k] for it in items]) for k in first}
    return tuple(_stack([it[i] for it in items]) for i in range(len(first)))


def segment_predict(model, x: torch.Tensor) -> torch.Tensor:
    """Segment items (B, history-1+L, C, H, W) -> steering (B, L): every frame encoded once, the L
    windows (window j = frames j .. j+history-1) decoded in one call."""
    b, t = x.shape[:2]
    h = model.history
    n = t - h + 1
    feats = model.encode(x.reshape(b * t, *x.shape[2:]))
    idx = (torch.arange(n, device=x.device)[:, None] + torch.arange(h, device=x.device)[None, :])  # (L, h)
    win = {k: v.reshape(b, t, *v.shape[1:])[:, idx].reshape(b * n, h, *v.shape[1:]) for k, v in feats.items()}
    return model.decode(win).reshape(b, n)


# --- the job ---------------------------------------------------------------------------------------


class Job:
    """Everything one training run holds: config, model, data, optimizer, tracker."""

    def __init__(self, cfg: DictConfig):
        from hmt_core.models.builder import build_model
        from hmt_core.tasks import get_tasks
        from .laps import choose_epochs, frames_files, laps_hash, model_task, split

        self.cfg = cfg
        self.info = ddp.env_info()
        self.device = pick_device(str(cfg.trainer.device), self.info)
        self.created_pg = ddp.setup(self.info, str(cfg.trainer.backend), self.device)
        # threads: as configured; else each local data-parallel process gets its share of the cores;
        # else torch's own setting (OMP_NUM_THREADS, or what the caller chose) is left alone
        threads = cfg.trainer.num_threads
        if threads is None and self.info.active:
            threads = max(1, (os.cpu_count() or 1) // max(1, self.info.local_world))
        if threads is not None and torch.get_num_threads() != int(threads):
            torch.set_num_threads(int(threads))
        seed_everything(int(cfg.seed))
        self.tasks = get_tasks()
        self.model_cfg = OmegaConf.to_container(cfg.model, resolve=True)
        self.model = build_model(self.model_cfg)
        self.model.to(self.device)
        ddp.broadcast_params(self.model)
        self.role = self.model.role
        self.recurrent = self.role == "servant" and self.model.history > 1
        self.task = model_task(self.model_cfg, self.role, self.tasks)
        self.epochs = choose_epochs(cfg, self.model_cfg, DEFAULT_EPOCHS)
        self.smoothing_spec = parse_smoothing(cfg.trainer.get("smoothing"))
        self.ema: WeightAverage | None = None  # trainer.ema_epochs > 0: set by the run, after the data
        files = frames_files(cfg)
        for r in range(self.info.world):  # ranks open the files one after another (see _dataset)
            if r == self.info.rank:
                self.train_laps, self.val_laps, self.test_laps = self._retry(
                    lambda: split(cfg, files, self.model_cfg))
                self.laps_hash = laps_hash(self.train_laps)
                self._make_data()
            ddp.barrier()

    # data ----------------------------------------------------------------------------------------
    def _retry(self, fn):
        """`fn()`, retried briefly if a concurrent reader's lock probe made a file look "open for writing"
        (hmt_core.data.laplog.writer_alive takes a short exclusive flock, so two readers can collide; this
        happens with parallel sweep jobs reading the same laps)."""
        from hmt_core.errors import LapLogError

        for attempt in range(6):
            try:
                return fn()
            except LapLogError as e:
                if "open for writing" not in str(e) or attempt == 5:
                    raise
                time.sleep(0.05 * (attempt + 1) * (1 + self.info.rank))
        raise AssertionError("unreachable")  # pragma: no cover

    def _dataset(self, paths, train: bool):
        return self._retry(lambda: self._make_dataset(paths, train))

    def _make_dataset(self, paths, train: bool):
        from hmt_core.data import datasets as D

        c = self.cfg
        if self.role == "classifier":
            return D.ClassifierDataset(paths, self.tasks, cache=bool(c.data.cache))
        margin = int(c.trainer.zone_margin) if train else 0  # validation and test stay on the zone
        if self.recurrent:
            seg = int(c.trainer.segment_len if train else c.trainer.eval_segment_len)
            return D.SegmentDataset(paths, self.task, self.model.history, seg, cache=bool(c.data.cache), margin=margin)
        return D.ServantDataset(paths, self.task, self.model.history, cache=bool(c.data.cache), margin=margin)

    def _make_data(self):
        from torch.utils.data import DataLoader, DistributedSampler

        t = self.cfg.trainer
        self.train_ds = self._dataset(self.train_laps, train=True)
        if len(self.train_ds) == 0:
            what = f"task {self.task}" if self.task is not None else "any task"
            raise ConfigError(f"no training frames of {what} in the {len(self.train_laps)} base laps")
        world = self.info.world
        # batch_size counts samples: frames, or windows for a recurrent servant (segments of segment_len)
        items = max(1, t.batch_size // t.segment_len) if self.recurrent else int(t.batch_size)
        if items % world:
            what = f"{items} segment(s) of {t.segment_len} windows" if self.recurrent else f"{items} samples"
            raise ConfigError(f"trainer.batch_size: a batch of {what} does not divide among {world} processes")
        self.sampler = DistributedSampler(self.train_ds, num_replicas=world, rank=self.info.rank, shuffle=True,
                                          seed=int(self.cfg.seed), drop_last=False)
        nw = int(t.num_workers)
        self.loader = DataLoader(self.train_ds, batch_size=items // world, sampler=self.sampler, collate_fn=collate,
                                 num_workers=nw, persistent_workers=nw > 0,
                                 worker_init_fn=getattr(self.train_ds, "worker_init_fn", None),
                                 pin_memory=self.device.type == "cuda")
        self.test_sets = self._held_out(self.test_laps, "test")  # (path, direction, dataset), one per lap
        # per-epoch validation and early stopping: the validation laps, or the test laps without them
        self.val_sets = self._held_out(self.val_laps, "validation") if self.val_laps else self.test_sets

    def _held_out(self, laps, what: str) -> list:
        sets = []
        for p in laps:
            ds = self._dataset([p], train=False)
            if len(ds):
                sets.append((p, ds.direction[0], ds))
        if not sets:
            raise ConfigError(f"no held-out frames for task {self.task} in the {len(laps)} {what} laps")
        return sets

    # steps ---------------------------------------------------------------------------------------
    def _batch(self, batch, train: bool = False):
        """(prediction, target, weight mask or None) for one batch, on the device; `train`: augmented
        as ``trainer.augment`` says."""
        dev, acfg = self.device, self.cfg.trainer.augment
        if isinstance(batch, dict):
            x, y = batch["x"], batch["y"].float()
            if train:
                x, y = augment_batch(x, y, acfg, servant=True)
            x = fit_input(x.to(dev, non_blocking=True), self.model.input_shape)
            return segment_predict(self.model, x), y.to(dev), batch["mask"].to(dev)
        x, y = batch
        if train:
            x, y = augment_batch(x, y, acfg, servant=self.role == "servant")
        x = fit_input(x.to(dev, non_blocking=True), self.model.input_shape)
        return self.model(x), y.to(dev), None

    def _loss_sum(self, pred, y, mask) -> tuple[torch.Tensor, int]:
        """(summed loss, count): cross-entropy for classifiers, l2_loss = 0.5 * sum of squares for servants."""
        if self.role == "classifier":
            return F.cross_entropy(pred, y.long(), reduction="sum"), int(y.numel())
        err = (pred - y) ** 2
        if mask is not None:
            err = err * mask.to(err.dtype)
            return 0.5 * err.sum(), int(mask.sum().item())
        return 0.5 * err.sum(), int(y.numel())

    def train_epoch(self, epoch: int, lr: float, bar) -> dict[str, float]:
        from tqdm import tqdm

        t = self.cfg.trainer
        for g in self.opt.param_groups:
            g["lr"] = lr
        self.model.train()
        self.sampler.set_epoch(epoch)
        params = [p for p in self.model.parameters() if p.requires_grad]
        tot, n, sq = 0.0, 0, 0.0
        it = tqdm(self.loader, desc=f"epoch {epoch + 1}/{self.epochs}", leave=False, dynamic_ncols=True,
                  disable=not (t.progress and self.info.is_main), file=sys.stderr)
        for i, batch in enumerate(it):
            if t.limit_batches is not None and i >= t.limit_batches:
                break
            pred, y, mask = self._batch(batch, train=True)
            loss, count = self._loss_sum(pred, y, mask)
            # classifiers: mean cross-entropy per batch; servants: TF l2_loss summed over the batch. With
            # data parallelism, gradients are averaged over ranks: scale the sum so the average is the sum.
            obj = loss / max(1, count) if self.role == "classifier" else loss * self.info.world
            self.opt.zero_grad(set_to_none=True)
            obj.backward()
            ddp.average_gradients(params)
            if t.grad_clip:
                torch.nn.utils.clip_grad_norm_(params, float(t.grad_clip))
            self.opt.step()
            if self.ema is not None:
                self.ema.update(self.model)
            tot += float(loss.detach())
            n += count
            if self.role == "servant":
                sq += 2.0 * float(loss.detach())
            if i % 10 == 0:
                it.set_postfix(loss=f"{tot / max(1, n):.4g}")
        tot, n, sq = ddp.all_sum([tot, n, sq])
        out = {"train_loss": tot / max(1, n)}
        if self.role == "servant":
            out["train_mse"] = sq / max(1, n)
        return out

    @torch.no_grad()
    def evaluate(self, shard: bool = True, keep: bool = False, sets: list | None = None) -> dict[str, Any]:
        """Held-out metrics over every test lap (or `sets`, e.g. the validation laps). `shard`: each rank
        takes every world-th item and the sums are all-reduced; `keep`: also return per-direction
        predictions (for plots)."""
        from torch.utils.data import DataLoader, Subset

        self.model.eval()
        bs = int(self.cfg.trainer.eval_batch_size)
        world, rank = (self.info.world, self.info.rank) if shard else (1, 0)
        sums = {"loss": 0.0, "n": 0.0, "sq": 0.0, "correct": 0.0}
        per_dir: dict[str, dict[str, list]] = {}
        for _path, direction, ds in (self.test_sets if sets is None else sets):
            sub = ds if world == 1 else Subset(ds, range(rank, len(ds), world))
            d = per_dir.setdefault(direction, {"y": [], "p": []})
            seg = int(self.cfg.trainer.eval_segment_len)
            for batch in DataLoader(sub, batch_size=max(1, bs // seg) if self.recurrent else bs, collate_fn=collate):
                pred, y, mask = self._batch(batch)
                loss, count = self._loss_sum(pred, y, mask)
                sums["loss"] += float(loss)
                sums["n"] += count
                if self.role == "classifier":
                    p = pred.argmax(1)
                    sums["correct"] += float((p == y).sum())
                    d["y"].append(y.cpu().numpy())
                    d["p"].append(p.cpu().numpy())
                else:
                    sums["sq"] += 2.0 * float(loss)
                    if mask is not None:
                        m = mask.bool()
                        d["y"].append(y[m].cpu().numpy())
                        d["p"].append(pred[m].cpu().numpy())
                    else:
                        d["y"].append(y.cpu().numpy())
                        d["p"].append(pred.cpu().numpy())
        if shard:
            sums = dict(zip(sums, ddp.all_sum(list(sums.values()))))
        n = max(1.0, sums["n"])
        out: dict[str, Any] = {"loss": sums["loss"] / n, "frames": int(sums["n"])}
        if self.role == "classifier":
            out["accuracy"] = sums["correct"] / n
        else:
            out["mse"] = sums["sq"] / n
        if keep:
            out["by_direction"] = {k: (np.concatenate(v["y"]) if v["y"] else np.zeros(0),
                                       np.concatenate(v["p"]) if v["p"] else np.zeros(0))
                                   for k, v in sorted(per_dir.items(), key=lambda kv: _DIR_ORDER.get(kv[0], 9))}
        return out


# --- run -------------------------------------------------------------------------------------------


def checkpoint_path(run_dir: Path, model_name: str) -> Path:
    """Where a training run in `run_dir` writes its model checkpoint."""
    return Path(run_dir) / f"{model_name}.safetensors"


def _run_dir(cfg: DictConfig) -> Path:
    if cfg.paths.run_dir:
        return Path(str(cfg.paths.run_dir))
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        return Path(HydraConfig.get().runtime.output_dir)
    stamp = time.strftime("%Y-%m-%d/%H-%M-%S")
    return Path(str(cfg.paths.output_dir)) / "train" / f"{stamp}_{cfg.model.name}_{os.getpid()}"


@torch.no_grad()
def lap_outputs(job: Job, laps) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(direction, raw steering, ground truth) for every contiguous run of the servant's task frames in
    `laps` (every frame of a lap without a task), each output from its own window as the dispatcher
    computes it on the car."""
    from hmt_core.models.dispatcher import run_starts, servant_outputs
    from hmt_core.data.frames import FramesFile

    model = job.model.eval()
    runs = []
    for p in laps:
        with FramesFile(p) as f:
            zones, gt, direction = np.asarray(f.zone[:]), np.asarray(f.steering[:], dtype=np.float32), f.direction
            rows = np.arange(len(zones)) if job.task is None else np.flatnonzero(zones == int(job.task))
            if not len(rows):
                continue
            x = f.x[:]
        if tuple(x.shape[1:]) != tuple(model.input_shape):
            x = fit_input(torch.as_tensor(x), model.input_shape)
        pred = servant_outputs(model, x, rows, job.device)
        cut = np.flatnonzero(run_starts(rows))[1:]
        runs += [(direction, a, b) for a, b in zip(np.split(pred, cut), np.split(gt[rows], cut))]
    return runs


def parse_smoothing(v) -> str | float | None:
    """``trainer.smoothing`` -> None, "auto" or a float in [0, 1); anything else is a ConfigError."""
    from hmt_core.models.builder import smoothing_value

    if v is None or str(v).strip().lower() == "auto":
        return None if v is None else "auto"
    return smoothing_value(v, "trainer.smoothing (null, auto or a number)")


def choose_smoothing(job: Job) -> dict[str, Any] | None:
    """Apply ``trainer.smoothing`` to a trained servant: null keeps the model config's `smoothing`; a
    number sets it; ``auto`` fits it on the validation laps (the test laps without them), each run of
    the servant's frames filtered from its start (`hmt_core.models.dispatcher.fit_smoothing`). The value goes
    into the model config the checkpoint stores, so the dispatcher applies it. Returns what was chosen
    (with the validation MSE of each candidate for auto), or None."""
    from hmt_core.models.dispatcher import fit_smoothing

    v = job.smoothing_spec
    if v is None or job.role != "servant":
        return None
    table = None
    if v == "auto":
        runs = lap_outputs(job, job.val_laps or job.test_laps)
        value, table = fit_smoothing([r[1] for r in runs], [r[2] for r in runs])
    else:
        value = v
    job.model.smoothing = value
    job.model.cfg["smoothing"] = value
    return {"smoothing": value, **({"val_mse_by_smoothing": table} if table else {})}


def _smoothed_metrics(job: Job, metrics: dict, extra: dict) -> None:
    """Replace a smoothed servant's held-out MSEs (and plotted series) by those of its low-passed
    steering, keeping the unfiltered one as ``test_mse_raw``."""
    from hmt_core.models.dispatcher import low_pass

    runs = lap_outputs(job, job.test_laps)
    by_dir: dict[str, tuple[list, list]] = {}
    for d, pred, gt in runs:
        by_dir.setdefault(d, ([], []))
        by_dir[d][0].append(gt)
        by_dir[d][1].append(low_pass(pred, job.model.smoothing))
    series = {d: (np.concatenate(y), np.concatenate(p)) for d, (y, p) in
              sorted(by_dir.items(), key=lambda kv: _DIR_ORDER.get(kv[0], 9))}
    metrics["test_mse_raw"] = metrics["test_mse"]
    err = np.concatenate([(p - y) ** 2 for y, p in series.values()])
    metrics["test_mse"] = float(err.mean())
    metrics["test_loss"] = 0.5 * metrics["test_mse"]
    for d, (y, p) in series.items():
        metrics[f"test_mse_{d}"] = float(np.mean((y - p) ** 2))
    metrics["smoothing"] = job.model.smoothing
    extra["series"] = series


def _final_metrics(job: Job, res: dict) -> tuple[dict[str, float], dict]:
    """Held-out metrics by direction and the data for the plots."""
    from .plots import confusion_matrix

    metrics = {"test_loss": res["loss"], "test_frames": res["frames"]}
    extra: dict[str, Any] = {}
    if job.role == "classifier":
        metrics["test_accuracy"] = res["accuracy"]
        n = len(job.tasks)
        cms = {}
        for d, (y, p) in res["by_direction"].items():
            cm = confusion_matrix(y, p, n)
            cms[d] = cm
            metrics[f"test_accuracy_{d}"] = float(np.trace(cm) / max(1, cm.sum()))
        if len(cms) > 1:
            cms["all"] = sum(cms.values())
        extra["confusion"] = cms
    else:
        metrics["test_mse"] = res["mse"]
        for d, (y, p) in res["by_direction"].items():
            metrics[f"test_mse_{d}"] = float(np.mean((y - p) ** 2)) if len(y) else float("nan")
        extra["series"] = res["by_direction"]
    return metrics, extra


def objective_value(cfg: DictConfig, result: dict) -> float | None:
    """What the app returns to a sweeper (``objective``):

    - null: nothing;
    - a metric name (``test_mse``, ``test_accuracy``, ...): that final held-out metric;
    - ``shallow``: the architecture-search objective, lower is better:
      ``log10(parameters)`` when ``search.metric`` < ``search.bound`` (the paper's MSE bound of 20),
      else ``log10(parameters) + penalty * (1 + (metric - bound) / bound)``. With ``penalty`` (10) above
      any log10 parameter count, every network under the bound beats every network over it; among those
      under it the smallest wins, among those over it the closest to the bound.
    """
    obj = cfg.get("objective")
    if obj is None:
        return None
    m = result["metrics"]
    if obj != "shallow":
        if obj not in m:
            raise ConfigError(f"objective: no final metric named {obj!r} (have: {', '.join(sorted(m))})")
        return float(m[obj])
    s = cfg.get("search") or OmegaConf.create({"metric": "test_mse", "bound": 20.0, "penalty": 10.0})
    value = float(m[s.metric])
    size = math.log10(max(1, int(result["n_params"])))
    if math.isfinite(value) and value < s.bound:
        return size
    over = (value - s.bound) / s.bound if math.isfinite(value) else 1e3
    return size + float(s.penalty) * (1.0 + over)


def _summary(model) -> str:
    from hmt_core.models.summary import summary_table

    return summary_table(model)


def run_training(cfg: DictConfig) -> dict:
    """One process's share of a run (all of it without data parallelism). `cfg` is validated.
    Whatever happens, the MLflow run is closed (FINISHED, FAILED or KILLED), the process group torn
    down and torch's global settings (deterministic algorithms, threads) restored."""
    from .tracking import Tracker

    t0 = time.time()
    prev_det = torch.are_deterministic_algorithms_enabled()
    prev_threads = torch.get_num_threads()
    if cfg.trainer.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
    res = _Resources(tracker=Tracker.disabled())
    status = "FINISHED"
    try:
        res.job = Job(cfg)
        return _run(cfg, res, t0)
    except BaseException:
        status = "KILLED" if isinstance(sys.exc_info()[1], KeyboardInterrupt) else "FAILED"
        raise
    finally:
        if res.bar is not None:
            res.bar.close()
        res.tracker.end(status)
        ddp.teardown(res.job.created_pg if res.job is not None else torch.distributed.is_initialized())
        torch.use_deterministic_algorithms(prev_det)
        torch.set_num_threads(prev_threads)


@dataclass
class _Resources:
    """What `run_training` must release whatever happens."""

    tracker: Any
    job: Job | None = None
    bar: Any = None


def _run(cfg: DictConfig, res: _Resources, t0: float) -> dict:
    from hmt_core.models.checkpoint import load_training_state, save_checkpoint, save_training_state
    from .tracking import Tracker
    from .plots import plot_confusion, plot_predictions

    job = res.job
    main = job.info.is_main
    t = cfg.trainer
    run_dir = Path(str(cfg.paths.run_dir))
    ckpt_dir = run_dir / "checkpoints"
    state_path = ckpt_dir / "last.state.safetensors"
    job.opt = make_optimizer(t.optimizer, [p for p in job.model.parameters() if p.requires_grad])
    sched = LrSchedule(t.scheduler, t.optimizer.lr, job.epochs)
    stopper = EarlyStopping(t.early_stopping)
    if float(t.ema_epochs) > 0:
        steps = len(job.loader) if t.limit_batches is None else min(len(job.loader), int(t.limit_batches))
        job.ema = WeightAverage(job.model, float(t.ema_epochs), steps)
    history: list[dict] = []
    start_epoch, resumed_run = 0, None
    best_state = None
    if t.resume:
        st = load_training_state(t.resume, job.model, job.opt, job.device)
        start_epoch, history = int(st["epoch"]) + 1, st["history"]
        sched.state, stopper.state = st["lr_schedule"], st["early_stopping"]
        resumed_run = st.get("mlflow_run_id")
        best = {k[len("best/"):]: v for k, v in st["extra_tensors"].items() if k.startswith("best/")}
        best_state = best or None
        if job.ema is not None:
            job.ema.load(st["extra_tensors"], st.get("ema_steps", 0))
        log.info("resumed from %s at epoch %d", t.resume, start_epoch + 1)
    monitor = str(t.early_stopping.monitor)

    tracker = res.tracker
    if main and cfg.tracking.enabled:
        tracker = res.tracker = Tracker.start(cfg.tracking, run_name=str(cfg.tracking.run_name or _default_run_name(cfg)),
                                parent_run_id=cfg.tracking.parent_run_id, resume_run_id=resumed_run, tags={
                                    "hmt.kind": "train", "hmt.model": job.model.name, "hmt.role": job.role,
                                    "hmt.task": "" if job.task is None else str(job.task),
                                    "hmt.run_dir": str(run_dir)})
        from .tracking import flatten

        params = flatten(OmegaConf.to_container(cfg, resolve=True))
        params.update({
            "derived.task": str(job.task), "derived.epochs": str(job.epochs),
            "derived.base_laps": str(len(job.train_laps)), "derived.test_laps": str(len(job.test_laps)),
            "derived.val_laps": str(len(job.val_laps)),
            "derived.train_items": str(len(job.train_ds)), "derived.laps_hash": job.laps_hash,
            "derived.world_size": str(job.info.world), "derived.device": str(job.device),
            "derived.n_params": str(job.model.n_params), "derived.step_macs": str(job.model.step_macs()),
            "derived.window_macs": str(job.model.window_macs()),
        })
        tracker.log_params(params)
        tracker.log_metrics({"n_params": job.model.n_params, "step_macs": job.model.step_macs(),
                             "window_macs": job.model.window_macs()})
        tracker.log_text(_summary(job.model), "summary.txt")
        tracker.log_text(OmegaConf.to_yaml(cfg), "config.yaml")
    if main:
        log.info("training %s (%s%s) on %d base laps, %d held-out laps (%s), %d items, %d epochs, device %s%s",
                 job.model.name, job.role, "" if job.task is None else f", task {job.task}",
                 len(job.train_laps), len(job.test_laps),
                 f"{len(job.val_laps)} validation laps" if job.val_laps else "they also validate",
                 len(job.train_ds), job.epochs, job.device,
                 f", {job.info.world} processes" if job.info.active else "")

    from tqdm import tqdm

    stop_reason = "epochs"
    bar = res.bar = tqdm(range(start_epoch, job.epochs), desc=f"train {job.model.name}", dynamic_ncols=True,
                         disable=not (t.progress and main), file=sys.stderr, initial=start_epoch, total=job.epochs)
    for epoch in bar:
        te = time.time()
        lr = sched.lr(epoch)
        row = {"epoch": epoch + 1, "lr": lr}
        row.update(job.train_epoch(epoch, lr, bar))
        # validation, early stopping and the kept epoch see the averaged weights when there are some
        with job.ema.swapped_in(job.model) if job.ema is not None else contextlib.nullcontext():
            val = job.evaluate(shard=True, sets=job.val_sets)
            row.update({f"val_{k}": v for k, v in val.items() if k != "frames"})
            if monitor not in row:
                raise ConfigError(f"trainer.early_stopping.monitor: no per-epoch metric {monitor!r} "
                                  f"(have: {', '.join(sorted(row))})")
            if stopper.update(float(row[monitor]), epoch):
                best_state = {k: v.detach().cpu().clone() for k, v in job.model.state_dict().items()}
        sched.observe(row["val_loss"])
        row["epoch_seconds"] = time.time() - te
        if main and not t.progress:
            log.info("epoch %d/%d %s (%.1f s)", epoch + 1, job.epochs, " ".join(
                f"{k} {row[k]:.4g}" for k in ("train_loss", "train_mse", "val_loss", "val_mse", "val_accuracy")
                if k in row), row["epoch_seconds"])
        history.append(row)
        tracker.log_metrics({k: v for k, v in row.items() if k != "epoch"}, step=epoch + 1)
        bar.set_postfix({k: f"{row[k]:.4g}" for k in ("train_loss", "val_loss") if k in row})
        last = epoch == job.epochs - 1 or stopper.should_stop
        over_time = t.max_minutes is not None and (time.time() - t0) / 60.0 > float(t.max_minutes)
        over_time = ddp.all_sum([float(over_time)])[0] > 0  # every rank stops at the same epoch
        if main and ((epoch + 1) % int(t.save_every) == 0 or last or over_time):
            st = {"epoch": epoch, "history": history, "lr_schedule": sched.state,
                  "early_stopping": stopper.state, "mlflow_run_id": tracker.run_id,
                  "model": job.model.name, "best_weights": best_state is not None,
                  "ema_steps": job.ema.steps if job.ema is not None else 0}
            extra = {f"best/{k}": v for k, v in (best_state or {}).items()}
            if job.ema is not None:
                extra.update(job.ema.state())
            save_training_state(state_path, job.model, job.opt, st, extra)
        if stopper.should_stop:
            stop_reason = f"early stopping (best epoch {stopper.state['best_epoch'] + 1})"
            break
        if over_time:
            stop_reason = f"max_minutes {t.max_minutes}"
            break
    ddp.barrier()
    if best_state is not None:
        job.model.load_state_dict({k: v.to(job.device) for k, v in best_state.items()})
    result: dict[str, Any] = {}
    if main:
        smoothing = choose_smoothing(job)
        final = job.evaluate(shard=False, keep=True)
        metrics, extra = _final_metrics(job, final)
        if job.role == "servant" and job.model.smoothing:
            _smoothed_metrics(job, metrics, extra)
        metrics["best_epoch"] = stopper.state["best_epoch"] + 1
        metrics["epochs_run"] = len(history)
        metrics["train_minutes"] = (time.time() - t0) / 60.0
        ckpt = checkpoint_path(run_dir, job.model.name)
        meta = {
            "task": job.task, "metrics": metrics, "history": history,
            "laps": {"train": [p.name for p in job.train_laps], "test": [p.name for p in job.test_laps],
                     "validation": [p.name for p in job.val_laps],
                     "laps_hash": job.laps_hash},
            "laps_hash": job.laps_hash, "mlflow_run_id": tracker.run_id,
            **({"smoothing": smoothing} if smoothing else {}),
        }
        save_checkpoint(job.model, ckpt, cfg, meta)
        pngs = []
        if job.role == "classifier":
            pngs.append(plot_confusion(extra["confusion"], [x.name for x in job.tasks],
                                       run_dir / "confusion_matrix.png", title=f"{job.model.name}, held-out laps"))
            cm_json = {k: v.tolist() for k, v in extra["confusion"].items()}
            (run_dir / "confusion_matrix.json").write_text(json.dumps(
                {"classes": [x.name for x in job.tasks], "matrices": cm_json}, indent=1))
            pngs.append(run_dir / "confusion_matrix.json")
        else:
            pngs.append(plot_predictions(extra["series"], run_dir / "predictions.png",
                                         title=f"{job.model.name}: predicted vs ground-truth steering, "
                                               "held-out laps"))
        (run_dir / "summary.txt").write_text(_summary(job.model) + "\n")
        tracker.log_metrics(metrics)
        for p in pngs:
            tracker.log_artifact(p)
        if cfg.tracking.log_checkpoint:
            tracker.log_artifact(ckpt, "checkpoint")
        tracker.set_tags({"hmt.checkpoint": str(ckpt), "hmt.stop_reason": stop_reason})
        result = {
            "model": job.model.name, "role": job.role, "task": job.task, "metrics": metrics,
            "checkpoint": str(ckpt), "state": str(state_path), "run_id": tracker.run_id,
            "experiment_id": tracker.experiment_id, "run_dir": str(run_dir), "n_params": job.model.n_params,
            "step_macs": job.model.step_macs(), "history": history, "stop_reason": stop_reason,
            "train_laps": [str(p) for p in job.train_laps], "test_laps": [str(p) for p in job.test_laps],
            "laps_hash": job.laps_hash,
        }
        key = "test_accuracy" if job.role == "classifier" else "test_mse"
        log.info("%s: %s %.4g on %d held-out frames (%s%s); checkpoint %s", job.model.name, key, metrics[key],
                 metrics["test_frames"], stop_reason,
                 f"; steering low-pass {job.model.smoothing:g}, unfiltered {metrics['test_mse_raw']:.4g}"
                 if "test_mse_raw" in metrics else "", ckpt)
    ddp.barrier()
    return result


def _default_run_name(cfg: DictConfig) -> str:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN:
        return f"{cfg.model.name}#{HydraConfig.get().job.num}"
    return str(cfg.model.name)


def prepare(cfg: DictConfig) -> DictConfig:
    """Validate the config and pin what must be decided once, in the launching process: the run folder,
    the MLflow parent run (a multirun's), and the data (recorded now if absent)."""
    from .tracking import multirun_parent_id
    from .laps import frames_files

    cfg = validate(cfg)
    cfg.paths.run_dir = str(_run_dir(cfg))
    if cfg.tracking.parent_run_id is None:
        cfg.tracking.parent_run_id = multirun_parent_id()
    if cfg.tracking.run_name is None:
        cfg.tracking.run_name = _default_run_name(cfg)
    if not ddp.in_distributed_env() or ddp.env_info().is_main:
        frames_files(cfg)  # record and edit the simulated laps once, before any worker starts
    return cfg


def train(cfg: DictConfig) -> dict:
    """Train one network from a composed training config (``compose("train", overrides)``).

    Returns a dict with ``metrics`` (final held-out metrics: ``test_loss``, ``test_accuracy[_cw|_ccw]``
    or ``test_mse[_cw|_ccw]``, ``best_epoch``, ...), ``checkpoint`` (the safetensors model file),
    ``state`` (the resume file), ``run_id`` (MLflow, None with tracking off), ``run_dir``, ``model``,
    ``role``, ``task``, ``n_params``, ``history`` (per-epoch metrics) and the laps used.
    With ``trainer.nproc > 1`` it spawns that many local data-parallel processes and returns rank 0's.
    """
    cfg = prepare(cfg)
    if int(cfg.trainer.nproc) > 1 and not ddp.in_distributed_env():
        return ddp.spawn_local(cfg, int(cfg.trainer.nproc))
    return run_training(cfg)

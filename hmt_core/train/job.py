"""One training run's job: config, device, model, data, optimizer and weight average, and the steps
over them (a training epoch, a held-out evaluation).

Losses as in the paper: softmax cross-entropy for classifiers; TensorFlow's ``l2_loss`` (half the sum
of squared errors, steering in [-100, 100]) for servants. A classifier with ``head: options`` (issue 30)
learns the recorded option sets instead: binary cross-entropy of each output's sigmoid, summed over the
tasks of a frame (a frame's loss), against 1 for every task in the frame's option set.

Recurrent servants train on segments: an item is ``history - 1 + L`` consecutive frames whose L
windows target L steering values; the frames are encoded once per item and the windows are formed
from their features, about ``history`` times less work than encoding every window separately.
"""
from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader, DistributedSampler, Subset

from hmt_core.data import datasets as D
from hmt_core.errors import ConfigError, LapLogBusy
from hmt_core.config.schema import smoothing_value
from hmt_core.models.builder import build_model, find_model_file
from hmt_core.models.checkpoint import copy_layers, load_checkpoint, task_dicts
from hmt_core.tasks import get_tasks
from . import distributed as ddp
from .augment import augment_batch
from hmt_core.data.splits import laps_hash

from .laps import choose_epochs, frames_files, model_task, split
from .optim import WeightAverage, make_optimizer, pick_device, seed_everything

DEFAULT_EPOCHS = 10
log = logging.getLogger("hmt_core.train")
DIR_ORDER = {"cw": 0, "ccw": 1}  # per-direction results: clockwise first


def by_direction(d: dict) -> list[tuple]:
    """`d`'s items, clockwise first."""
    return sorted(d.items(), key=lambda kv: DIR_ORDER.get(kv[0], 9))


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


def parse_smoothing(v) -> str | float | None:
    """``trainer.smoothing`` -> None, "auto" or a float in [0, 1); anything else is a ConfigError."""
    if v is None or str(v).strip().lower() == "auto":
        return None if v is None else "auto"
    return smoothing_value(v, "trainer.smoothing (null, auto or a number)")


class Job:
    """Everything one training run holds: config, model, data, optimizer and (``trainer.ema_epochs`` >
    0) the weight average. `started`: when the run began (``time.time()``; the time budget and the
    reported training minutes count from it)."""

    def __init__(self, cfg: DictConfig, started: float | None = None):
        self.cfg = cfg
        self.started = time.time() if started is None else float(started)
        self.run_dir = Path(str(cfg.paths.run_dir))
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
        self.frozen = self._init_from(cfg.trainer.get("init_from"))
        self.model.to(self.device)
        self.teacher = self._teacher(cfg.trainer.get("distill"))
        ddp.broadcast_params(self.model)
        self.role = self.model.role
        self.recurrent = self.role == "servant" and self.model.history > 1
        self.task = model_task(self.model_cfg, self.role, self.tasks)
        self.lead = int(cfg.trainer.label_lead) if self.role == "servant" else 0
        self.target = str(cfg.trainer.get("target") or "steering")  # the servant's training label
        self.val_target = str(cfg.trainer.get("val_target") or self.target)  # its validation figure's
        self.epochs = choose_epochs(cfg, self.model_cfg, DEFAULT_EPOCHS)
        self.smoothing_spec = parse_smoothing(cfg.trainer.get("smoothing"))
        files = frames_files(cfg.data, cfg.paths.data_dir, progress=bool(cfg.trainer.progress))
        for r in range(self.info.world):  # ranks open the files one after another (see _dataset)
            if r == self.info.rank:
                self.train_laps, self.val_laps, self.test_laps = self._retry(
                    lambda: split(cfg, files, self.model_cfg))
                self.laps_hash = laps_hash(self.train_laps)
                self._make_data()
            ddp.barrier()
        t = cfg.trainer
        self.opt = make_optimizer(t.optimizer, [p for p in self.model.parameters() if p.requires_grad])
        self.ema: WeightAverage | None = None
        if float(t.ema_epochs) > 0:
            steps = len(self.loader) if t.limit_batches is None else min(len(self.loader), int(t.limit_batches))
            self.ema = WeightAverage(self.model, float(t.ema_epochs), steps)

    def _init_from(self, ini) -> list[str]:
        """``trainer.init_from``: copy a trained checkpoint's layers into the new model (and freeze those
        named); returns the frozen layers, which stay in eval mode while the rest trains."""
        if ini is None or not ini.get("checkpoint"):
            return []
        layers = ini.get("layers")
        layers = OmegaConf.to_container(layers) if isinstance(layers, DictConfig) else layers
        freeze = [str(n) for n in (ini.get("freeze") or [])]
        copied = copy_layers(self.model, str(ini.checkpoint), layers, freeze)
        if self.info.is_main:
            log.info("init_from %s: %s", ini.checkpoint,
                     ", ".join(f"{a} <- {b}" + (" (frozen)" if a in freeze else "") for a, b in copied.items()))
        return freeze

    def _teacher(self, dcfg):
        """``trainer.distill.teacher``: the trained classifier whose softened probabilities the model also
        learns (in eval mode, on the same augmented batches); None when off."""
        if dcfg is None or not dcfg.get("teacher"):
            return None
        path = str(dcfg.teacher)
        if not Path(path).is_file():
            hint = (" is a model's name: hmt demo trains that model first and hands its checkpoint on; hmt train "
                    "needs the checkpoint file") if find_model_file(path) is not None else ": no such file"
            raise ConfigError(f"trainer.distill.teacher: {path!r}{hint}")
        if self.model.role != "classifier" or self.model.head == "options":
            raise ConfigError(f"trainer.distill: only a classifier with the task head learns from a teacher "
                              f"({self.model.name} is a {self.model.role}"
                              f"{' with head: options' if self.model.role == 'classifier' else ''})")
        with torch.random.fork_rng(devices=[]):  # building it draws random weights: keep the run's RNG as it was
            teacher, meta = load_checkpoint(path, map_location=self.device)
        mine = [t["name"] for t in task_dicts()]
        theirs = [t["name"] for t in meta.get("tasks") or []]
        if teacher.role != "classifier" or getattr(teacher, "head", None) == "options" or theirs != mine:
            raise ConfigError(f"trainer.distill.teacher: not a task classifier over this run's tasks "
                              f"({', '.join(mine)}): {teacher.role} over {', '.join(theirs) or 'no tasks'}", path)
        for prm in teacher.parameters():
            prm.requires_grad_(False)
        if self.info.is_main:
            log.info("distill from %s (weight %g, temperature %g)", path, float(dcfg.weight), float(dcfg.temperature))
        return teacher.eval()

    # data ----------------------------------------------------------------------------------------
    def _retry(self, fn):
        """`fn()`, retried briefly if a concurrent reader's lock probe made a file look open for writing
        (`LapLogBusy`: hmt_core.data.laplog.writer_alive takes a short exclusive flock, so two readers can
        collide; this happens with parallel sweep jobs reading the same laps)."""
        for attempt in range(6):
            try:
                return fn()
            except LapLogBusy:
                if attempt == 5:
                    raise
                time.sleep(0.05 * (attempt + 1) * (1 + self.info.rank))
        raise AssertionError("unreachable")  # pragma: no cover

    def _dataset(self, paths, train: bool, target: str = "steering"):
        return self._retry(lambda: self._make_dataset(paths, train, target))

    def _make_dataset(self, paths, train: bool, target: str = "steering"):
        """`target`: the servant's label (`hmt_core.data.datasets.TARGETS`); a classifier's is the zone."""
        c = self.cfg
        if self.role == "classifier":
            return D.ClassifierDataset(paths, self.tasks, cache=c.data.cache,
                                       options=self.model.head == "options")
        margin = int(c.trainer.zone_margin) if train else 0  # validation and test stay on the zone
        if self.recurrent:
            seg = int(c.trainer.segment_len if train else c.trainer.eval_segment_len)
            return D.SegmentDataset(paths, self.task, self.model.history, seg, cache=c.data.cache, margin=margin,
                                    lead=self.lead, target=target)
        return D.ServantDataset(paths, self.task, self.model.history, cache=c.data.cache, margin=margin,
                                lead=self.lead, target=target)

    def _make_data(self):
        t = self.cfg.trainer
        self.train_ds = self._dataset(self.train_laps, train=True, target=self.target)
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
        # the test figure is always against the recorded steering (the paper's); (path, direction, dataset)
        self.test_sets = self._held_out(self.test_laps, "test")
        # per-epoch validation and early stopping: the validation laps, or the test laps without them
        self.val_sets = (self._held_out(self.val_laps, "validation", self.val_target) if self.val_laps else
                         self.test_sets)

    def _held_out(self, laps, what: str, target: str = "steering") -> list:
        sets = []
        for p in laps:
            ds = self._dataset([p], train=False, target=target)
            if len(ds):
                sets.append((p, ds.direction[0], ds))
        if not sets:
            raise ConfigError(f"no held-out frames for task {self.task} in the {len(laps)} {what} laps")
        return sets

    # weights -------------------------------------------------------------------------------------
    def averaged(self):
        """A context in which the model holds the averaged weights (a no-op without a weight average)."""
        return self.ema.swapped_in(self.model) if self.ema is not None else contextlib.nullcontext()

    def weights(self) -> dict[str, torch.Tensor]:
        """A CPU copy of the model's current weights."""
        return {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()}

    def load_weights(self, weights: dict[str, torch.Tensor]) -> None:
        self.model.load_state_dict({k: v.to(self.device) for k, v in weights.items()})

    # steps ---------------------------------------------------------------------------------------
    def _batch(self, batch, train: bool = False):
        """(prediction, target, weight mask, option targets or None, the distillation teacher's logits or None)
        for one batch, on the device; `train`: augmented as ``trainer.augment`` says (and the teacher asked)."""
        dev, acfg = self.device, self.cfg.trainer.augment
        if isinstance(batch, dict):
            x, y = batch["x"], batch["y"].float()
            if train:
                x, y = augment_batch(x, y, acfg, servant=True)
            x = fit_input(x.to(dev, non_blocking=True), self.model.input_shape)
            return segment_predict(self.model, x), y.to(dev), batch["mask"].to(dev), None, None
        x, y, *opts = batch  # a classifier with head: options also has its option targets
        if train:
            x, y = augment_batch(x, y, acfg, servant=self.role == "servant")  # a mirror keeps the tasks
        x = x.to(dev, non_blocking=True)
        soft = None
        if train and self.teacher is not None:  # the teacher's logits on the same (augmented) frames
            with torch.no_grad():
                soft = self.teacher(fit_input(x, self.teacher.input_shape))
        x = fit_input(x, self.model.input_shape)
        return self.model(x), y.to(dev), None, (opts[0].to(dev) if opts else None), soft

    def _loss_sum(self, pred, y, mask, opts=None, soft=None) -> tuple[torch.Tensor, int]:
        """(summed loss, count): cross-entropy for classifiers (with option targets `opts`: each output's
        binary cross-entropy, summed per frame; with the teacher's logits `soft`: trainer.distill's mix),
        l2_loss = 0.5 * sum of squares for servants."""
        if self.role == "classifier":
            if opts is not None:
                return F.binary_cross_entropy_with_logits(pred, opts, reduction="sum"), int(y.numel())
            ce = F.cross_entropy(pred, y.long(), reduction="sum")
            if soft is None:
                return ce, int(y.numel())
            w, temp = float(self.cfg.trainer.distill.weight), float(self.cfg.trainer.distill.temperature)
            kd = F.kl_div(F.log_softmax(pred / temp, dim=1), F.log_softmax(soft / temp, dim=1), log_target=True,
                          reduction="sum") * temp * temp
            return (1.0 - w) * ce + w * kd, int(y.numel())
        err = (pred - y) ** 2
        if mask is not None:
            err = err * mask.to(err.dtype)
            return 0.5 * err.sum(), int(mask.sum().item())
        return 0.5 * err.sum(), int(y.numel())

    def train_epoch(self, epoch: int, lr: float) -> dict[str, float]:
        from tqdm import tqdm

        t = self.cfg.trainer
        for g in self.opt.param_groups:
            g["lr"] = lr
        self.model.train()
        for name in self.frozen:  # a frozen layer's dropout and batch statistics stay as copied
            self.model.mods[name].eval()
        self.sampler.set_epoch(epoch)
        params = [p for p in self.model.parameters() if p.requires_grad]
        tot, n, sq = 0.0, 0, 0.0
        it = tqdm(self.loader, desc=f"epoch {epoch + 1}/{self.epochs}", leave=False, dynamic_ncols=True,
                  disable=not (t.progress and self.info.is_main), file=sys.stderr)
        for i, batch in enumerate(it):
            if t.limit_batches is not None and i >= t.limit_batches:
                break
            pred, y, mask, opts, soft = self._batch(batch, train=True)
            loss, count = self._loss_sum(pred, y, mask, opts, soft)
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
                pred, y, mask, opts, _ = self._batch(batch)
                loss, count = self._loss_sum(pred, y, mask, opts)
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
                                   for k, v in by_direction(per_dir)}
        return out

"""The optimization pieces of a training run: device and seeds, the optimizer, the per-epoch learning
rate, early stopping and the weight average. The schedule's and the stopper's state are plain JSON
dicts, owned by the run's `TrainState` (hmt_core.train.loop) and saved in its resume file."""
from __future__ import annotations

import contextlib
import math
import random

import numpy as np
import torch

from hmt_core.errors import ConfigError
from . import distributed as ddp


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
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class LrSchedule:
    """Per-epoch learning rate: optional linear warm-up, then none | step | exponential | cosine, or
    plateau (multiply by ``gamma`` after ``patience`` epochs without val_loss improvement). Its state
    is plain JSON (resume without pickle); `state`: a dict to work on (a resumed run's), else a fresh one."""

    def __init__(self, scfg, base_lr: float, epochs: int, state: dict | None = None):
        self.c, self.base, self.epochs = scfg, float(base_lr), int(epochs)
        self.state = self.initial_state() if state is None else state

    @staticmethod
    def initial_state() -> dict:
        return {"factor": 1.0, "best": None, "bad": 0}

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
    """Patience on a held-out metric; remembers the best epoch. State is plain JSON; `state`: a dict to
    work on (a resumed run's), else a fresh one."""

    def __init__(self, ecfg, state: dict | None = None):
        self.c = ecfg
        self.state = self.initial_state() if state is None else state

    @staticmethod
    def initial_state() -> dict:
        return {"best": None, "best_epoch": -1, "bad": 0}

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
        """The averaged weights on the CPU, by state-dict name."""
        return {k: v.detach().cpu() for k, v in self.avg.items()}

    def load(self, tensors: dict[str, torch.Tensor], steps: int) -> None:
        """Continue from `state()`'s weights (names it lacks keep their current average) after `steps` steps."""
        for k in self.avg:
            if k in tensors:
                self.avg[k].copy_(tensors[k])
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

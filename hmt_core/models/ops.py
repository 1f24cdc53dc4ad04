"""Built-in layer ops of the model builder, registered through the same `hmt_layer_ops` hook that a
third-party plugin uses (this module is the core's built-in plugin, named ``core``).

Every op is a class with:
  - ``keys``: the YAML keys it accepts, ``{key: (type or tuple of types, default)}``; a default of
    ``REQUIRED`` makes the key mandatory. Unknown keys, missing keys and wrong types are errors.
  - ``infer(inputs) -> TensorInfo``: checks input shapes and returns the output's;
  - ``module()``: the ``torch.nn.Module`` that computes it;
  - ``macs(inputs, out)``: multiply-accumulates for one frame (per-frame ops) or one live step of a
    sample (per-sample ops; past frames' per-frame work cached), and ``macs_from_scratch`` for one
    sample computed from nothing.

Shapes exclude the batch axis. A tensor is either *per frame* (``seq=True``: the model sees a window of
frames, and per-frame ops run on each frame) or *per sample* (after an ``rnn`` folded the window).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from hmt_core.hookspecs import hookimpl

REQUIRED = object()
ACTS = ("relu", "none")


@dataclass(frozen=True)
class TensorInfo:
    shape: tuple[int, ...]
    seq: bool  # True: one per frame of the window; False: one per sample

    def __str__(self):
        return "x".join(str(s) for s in self.shape)


class OpError(ValueError):
    """Raised by an op with a message; the builder adds the file and the layer."""


class Op:
    keys: dict = {}
    n_inputs: int | None = 1  # None = any number >= 1

    def __init__(self, spec: dict, ctx: dict):
        self.ctx = ctx
        self.spec = {}
        for k in spec:
            if k not in self.keys:
                raise OpError(f"unknown key {k!r} (allowed: {', '.join(sorted(self.keys)) or 'none'})")
        for k, (typ, default) in self.keys.items():
            if k in spec:
                v = spec[k]
                if isinstance(typ, tuple) and str in typ and isinstance(v, str):
                    pass
                elif typ is float and isinstance(v, int) and not isinstance(v, bool):
                    v = float(v)
                elif not isinstance(v, typ) or (isinstance(v, bool) and typ is not bool):
                    tname = typ.__name__ if isinstance(typ, type) else "/".join(t.__name__ for t in typ)
                    raise OpError(f"key {k!r} must be {tname}, got {v!r}")
                self.spec[k] = v
            elif default is REQUIRED:
                raise OpError(f"missing required key {k!r}")
            else:
                self.spec[k] = default
        self.validate()

    def validate(self):
        pass

    def __getattr__(self, item):
        spec = self.__dict__.get("spec", {})
        if item in spec:
            return spec[item]
        raise AttributeError(item)

    # to implement
    def infer(self, inputs: list[TensorInfo]) -> TensorInfo:
        raise NotImplementedError

    def module(self) -> nn.Module:
        raise NotImplementedError

    def macs(self, inputs: list[TensorInfo], out: TensorInfo) -> int:
        return 0

    def macs_from_scratch(self, macs: int, history: int, seq: bool) -> int:
        """MACs of this layer for one sample computed from nothing (`macs` is what `macs()` gave):
        a per-frame op runs on each of the window's `history` frames, a per-sample op once."""
        return macs * history if seq else macs

    def _act(self, m: nn.Module) -> nn.Module:
        if self.spec.get("act", "none") == "relu":
            return nn.Sequential(m, nn.ReLU())
        return m

    def _check_act(self):
        if self.spec.get("act") not in ACTS:
            raise OpError(f"key 'act' must be one of {ACTS}, got {self.spec.get('act')!r}")


def _need_image(x: TensorInfo, op: str):
    if len(x.shape) != 3:
        raise OpError(f"{op} needs an image input CxHxW, got {x}")


def _pair(v):
    return (v, v) if isinstance(v, int) else tuple(v)


class Conv2d(Op):
    keys = {"out": (int, REQUIRED), "kernel": ((int, list), REQUIRED), "stride": ((int, list), 1),
            "padding": ((int, list), 0), "act": (str, "relu"), "bias": (bool, True)}

    def validate(self):
        self._check_act()
        if self.out < 1:
            raise OpError(f"key 'out' must be >= 1, got {self.out}")

    def infer(self, inputs):
        x = inputs[0]
        _need_image(x, "conv2d")
        c, h, w = x.shape
        (kh, kw), (sh, sw), (ph, pw) = _pair(self.kernel), _pair(self.stride), _pair(self.padding)
        ho, wo = (h + 2 * ph - kh) // sh + 1, (w + 2 * pw - kw) // sw + 1
        if ho < 1 or wo < 1:
            raise OpError(f"kernel {kh}x{kw} does not fit input {x} (output would be {ho}x{wo})")
        self.in_c = c
        return TensorInfo((self.out, ho, wo), x.seq)

    def module(self):
        return self._act(nn.Conv2d(self.in_c, self.out, _pair(self.kernel), _pair(self.stride),
                                   _pair(self.padding), bias=self.bias))

    def macs(self, inputs, out):
        kh, kw = _pair(self.kernel)
        return out.shape[0] * out.shape[1] * out.shape[2] * self.in_c * kh * kw


class Linear(Op):
    """Fully connected. ``out: tasks`` means one output per registered driving task."""

    keys = {"out": ((int, str), REQUIRED), "act": (str, "relu"), "bias": (bool, True)}

    def validate(self):
        self._check_act()
        if isinstance(self.out, str):
            if self.out != "tasks":
                raise OpError(f"key 'out' must be an integer or 'tasks', got {self.out!r}")
            self.spec["out"] = int(self.ctx["n_tasks"])
            if self.out < 1:
                raise OpError("'out: tasks' but no driving tasks are registered (check HMT_PLUGINS / plugins=)")
        if self.out < 1:
            raise OpError(f"key 'out' must be >= 1, got {self.out}")

    def infer(self, inputs):
        x = inputs[0]
        if len(x.shape) != 1:
            raise OpError(f"linear needs a flat input, got {x} (add a flatten layer before it)")
        self.in_f = x.shape[0]
        return TensorInfo((self.out,), x.seq)

    def module(self):
        return self._act(nn.Linear(self.in_f, self.out, bias=self.bias))

    def macs(self, inputs, out):
        return self.in_f * self.out


RNN_GATES = {"elman": 1, "gru": 3, "lstm": 4}  # the rnn cells, and the weight blocks each one has
RNN_CELLS = tuple(RNN_GATES)


class WindowRNN(nn.Module):
    """Unidirectional RNN over the last `frames` frames; returns the last hidden state, h_0 = 0.
    ``elman`` (the paper's RNN layer): h_t = relu(W x_t + b + W_h h_(t-1) + b_h); ``gru`` and ``lstm``:
    the gated cells of torch.nn.GRU / torch.nn.LSTM (same parameters, same equations).

    Split in two, as the model is: `project` is the input term W x_t + b, which depends on one frame
    only, so the model's frame stage computes it once per frame (and the dispatcher caches it with the
    frame's other features); `recur` folds a window of projected frames. Every window shares its
    frames' projections instead of multiplying each frame's thousands of features by W once per
    window it is in (40 times over for a 40-frame rnn); what is left per window is the
    hidden-to-hidden product. The weights live in the torch module (``self.rnn``), so checkpoints and
    initialization are torch's."""

    def __init__(self, in_f: int, hidden: int, frames: int, cell: str = "elman"):
        super().__init__()
        self.frames, self.cell = frames, cell
        self._eye: torch.Tensor | None = None  # the fused fold's identity input weights (`recur`), made on first use
        if cell == "elman":
            self.rnn = nn.RNN(in_f, hidden, nonlinearity="relu", batch_first=True)
        else:
            self.rnn = {"gru": nn.GRU, "lstm": nn.LSTM}[cell](in_f, hidden, batch_first=True)
            # torch draws every RNN weight from U(+-1/sqrt(hidden)); on a flattened feature map of
            # thousands of inputs that saturates the gates from the first step (SRN 3's 6,840 inputs:
            # no learning at all). The input weights get nn.Linear's fan-in bound instead.
            nn.init.uniform_(self.rnn.weight_ih_l0, -in_f ** -0.5, in_f ** -0.5)

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """Per frame: (N, F) -> (N, gates * hidden), the input term of every gate."""
        return nn.functional.linear(x, self.rnn.weight_ih_l0, self.rnn.bias_ih_l0)

    def recur(self, p: torch.Tensor) -> torch.Tensor:
        """Per window: projected frames (B, T, gates * hidden), T >= frames -> last hidden state (B, hidden).
        The fold runs in torch's own fused recurrence (``torch.gru`` / ``torch.lstm`` / ``torch.rnn_relu``,
        one call for the whole window, not one Python step per frame) with the input term already
        computed: its input weights are the identity and its input bias zero, which leave the
        projected frames unchanged bit for bit."""
        if p.shape[1] < self.frames:
            raise ValueError(f"rnn needs {self.frames} frames of history, got {p.shape[1]}")
        p = p[:, p.shape[1] - self.frames:]
        n = p.shape[-1]
        eye = self._eye
        if eye is None or eye.shape[0] != n or eye.dtype != p.dtype or eye.device != p.device:
            eye = self._eye = torch.eye(n, dtype=p.dtype, device=p.device)
        zero = eye.new_zeros(n)
        params = [eye, self.rnn.weight_hh_l0, zero, self.rnn.bias_hh_l0]
        h0 = p.new_zeros((1, p.shape[0], self.rnn.hidden_size))
        train = self.training and torch.is_grad_enabled()
        if self.cell == "lstm":
            if not torch.is_grad_enabled():  # oneDNN's LSTM: the fastest fold at drive time
                return torch.lstm(p, (h0, h0), params, True, 1, 0.0, train, False, True)[1][0]
            # training: oneDNN's LSTM forward is several times slower than torch's own kernel with autograd
            # (benchmarks/train_step.py); torch's is used while it is switched off
            enabled = torch._C._get_mkldnn_enabled()
            torch._C._set_mkldnn_enabled(False)
            try:
                return torch.lstm(p, (h0, h0), params, True, 1, 0.0, train, False, True)[1][0]
            finally:
                torch._C._set_mkldnn_enabled(enabled)
        fold = torch.gru if self.cell == "gru" else torch.rnn_relu
        return fold(p, h0, params, True, 1, 0.0, train, False, True)[1][0]

    def forward(self, x):  # (B, T, F) raw per-frame features with T >= frames
        x = x[:, -self.frames:]
        return self.recur(self.project(x.flatten(0, 1)).unflatten(0, x.shape[:2]))


class Rnn(Op):
    keys = {"hidden": (int, REQUIRED), "frames": (int, REQUIRED), "cell": (str, "elman")}

    def validate(self):
        if self.frames < 1 or self.hidden < 1:
            raise OpError("keys 'hidden' and 'frames' must be >= 1")
        if self.cell not in RNN_CELLS:
            raise OpError(f"key 'cell' must be one of {RNN_CELLS}, got {self.cell!r}")

    def infer(self, inputs):
        x = inputs[0]
        if not x.seq:
            raise OpError("rnn needs a per-frame input (its input already went through an rnn)")
        if len(x.shape) != 1:
            raise OpError(f"rnn needs a flat per-frame input, got {x} (add a flatten layer before it)")
        self.in_f = x.shape[0]
        return TensorInfo((self.hidden,), False)

    def module(self):
        return WindowRNN(self.in_f, self.hidden, self.frames, self.cell)

    def macs(self, inputs, out):
        """A live step: the newest frame's projection (the window's others are cached) + the recurrence."""
        return RNN_GATES[self.cell] * (self.in_f * self.hidden + self.frames * self.hidden * self.hidden)

    def macs_from_scratch(self, macs, history, seq):
        return RNN_GATES[self.cell] * self.frames * (self.in_f * self.hidden + self.hidden * self.hidden)


class Flatten(Op):
    keys = {}

    def infer(self, inputs):
        x = inputs[0]
        return TensorInfo((math.prod(x.shape),), x.seq)

    def module(self):
        return nn.Flatten(1)


class FloorView(nn.Module):
    """Samples each eye's image at the floor points of a fixed grid (`grid`: (eyes, H, W, 2), grid_sample's
    -1..1 coordinates); points outside an eye's image read 0."""

    def __init__(self, grid: torch.Tensor):
        super().__init__()
        self.register_buffer("grid", grid, persistent=False)  # from the layer's keys: never in a checkpoint
        self.eyes = int(grid.shape[0])

    def forward(self, x):
        n = x.shape[0]
        parts = x.chunk(self.eyes, dim=1)
        return torch.cat([nn.functional.grid_sample(p, self.grid[k:k + 1].expand(n, -1, -1, -1), mode="bilinear",
                                                    padding_mode="zeros", align_corners=False)
                          for k, p in enumerate(parts)], dim=1)


class FloorViewOp(Op):
    """The floor seen from above (inverse perspective mapping): each eye's image resampled onto a grid of
    floor points ``ahead`` m (near, far) in front of the camera and ``side`` m either side, ``out`` [rows,
    columns], far rows first, left columns first. The camera's geometry is the layer's (default: the ZED of
    conf/sim/camera/zed.yaml): ``height`` m above the floor, pitched down ``pitch_deg``, ``hfov_deg`` across,
    its eyes ``baseline`` m apart (channels: the eyes' in order, left first, as the frame). A road's shape then
    looks the same wherever it lies ahead; in the camera's view the same arc shrinks with distance. Fixed:
    no weights; what it needs is recomputed from the keys."""

    keys = {"out": (list, [48, 64]), "ahead": (list, [0.4, 6.4]), "side": (float, 2.4), "height": (float, 0.30),
            "pitch_deg": (float, 12.0), "hfov_deg": (float, 90.0), "baseline": (float, 0.12), "eyes": (int, 2)}

    def validate(self):
        if len(self.out) != 2 or not all(isinstance(v, int) and v >= 1 for v in self.out):
            raise OpError(f"key 'out' must be [rows, columns] >= 1, got {self.out}")
        if len(self.ahead) != 2 or not all(isinstance(v, (int, float)) for v in self.ahead) or \
                not 0 < self.ahead[0] < self.ahead[1]:
            raise OpError(f"key 'ahead' must be [near, far] metres with 0 < near < far, got {self.ahead}")
        if self.side <= 0 or self.height <= 0 or not 0 < self.hfov_deg < 180 or self.baseline < 0:
            raise OpError("keys 'side', 'height' must be > 0, 'hfov_deg' in (0, 180), 'baseline' >= 0")
        if self.eyes < 1 or math.tan(math.radians(self.pitch_deg)) * self.ahead[0] >= self.height:
            raise OpError(f"the nearest floor row ({self.ahead[0]} m) lies above the camera's optical axis: "
                          "raise 'ahead' or the pitch")

    def infer(self, inputs):
        x = inputs[0]
        _need_image(x, "floor_view")
        c, h, w = x.shape
        if c % self.eyes:
            raise OpError(f"{c} channels do not split into {self.eyes} eyes")
        self.in_hw = (h, w)
        return TensorInfo((c, *self.out), x.seq)

    def grid(self) -> torch.Tensor:
        """(eyes, rows, columns, 2): where each floor point falls in each eye's image, -1..1 (the camera
        model of hmt_core.sim.camera: a pinhole, focal length from the horizontal field of view, square pixels)."""
        rows, cols = self.out
        h, w = self.in_hw
        f = (w / 2) / math.tan(math.radians(self.hfov_deg) / 2)
        fwd = torch.linspace(self.ahead[1], self.ahead[0], rows, dtype=torch.float64)[:, None]  # far rows first
        left = torch.linspace(self.side, -self.side, cols, dtype=torch.float64)[None, :]
        cp, sp = math.cos(math.radians(self.pitch_deg)), math.sin(math.radians(self.pitch_deg))
        out = []
        for k in range(self.eyes):  # eye k sits baseline/2 left (k = 0 of 2) or right of the centre
            lat = 0.0 if self.eyes == 1 else self.baseline * (0.5 - k / (self.eyes - 1))
            right, down, depth = -(left - lat), cp * self.height - sp * fwd, cp * fwd + sp * self.height
            u, v = w / 2 + f * right / depth, h / 2 + f * down / depth
            out.append(torch.stack([(2 * u / w - 1).expand(rows, cols), (2 * v / h - 1).expand(rows, cols)], -1))
        return torch.stack(out).float()

    def module(self):
        return FloorView(self.grid())

    def macs(self, inputs, out):
        return 4 * math.prod(out.shape)  # bilinear: 4 taps per output value


class Dropout(Op):
    keys = {"p": (float, 0.5)}

    def validate(self):
        if not 0.0 <= self.p < 1.0:
            raise OpError(f"key 'p' must be in [0, 1), got {self.p}")

    def infer(self, inputs):
        return inputs[0]

    def module(self):
        return nn.Dropout(self.p)


class _Pool(Op):
    keys = {"kernel": ((int, list), REQUIRED), "stride": ((int, list, type(None)), None)}
    cls = nn.MaxPool2d

    def infer(self, inputs):
        x = inputs[0]
        _need_image(x, "pooling")
        c, h, w = x.shape
        (kh, kw) = _pair(self.kernel)
        (sh, sw) = _pair(self.stride if self.stride is not None else self.kernel)
        ho, wo = (h - kh) // sh + 1, (w - kw) // sw + 1
        if ho < 1 or wo < 1:
            raise OpError(f"pool {kh}x{kw} does not fit input {x}")
        return TensorInfo((c, ho, wo), x.seq)

    def module(self):
        s = self.stride if self.stride is not None else self.kernel
        if _pair(self.kernel) == (1, 1) and _pair(s) == (1, 1):  # a 1x1 pooling (the searches' "no pooling")
            return nn.Identity()  # is the identity: the same numbers, no call
        return self.cls(_pair(self.kernel), _pair(s))


class MaxPool(_Pool):
    cls = nn.MaxPool2d


class AvgPool(_Pool):
    cls = nn.AvgPool2d


class BatchNorm(Op):
    keys = {}

    def infer(self, inputs):
        x = inputs[0]
        if len(x.shape) not in (1, 3):
            raise OpError(f"batchnorm needs CxHxW or flat input, got {x}")
        self.in_shape = x.shape
        return x

    def module(self):
        return nn.BatchNorm2d(self.in_shape[0]) if len(self.in_shape) == 3 else nn.BatchNorm1d(self.in_shape[0])


class Relu(Op):
    keys = {}

    def infer(self, inputs):
        return inputs[0]

    def module(self):
        return nn.ReLU()


class Concat(nn.Module):
    def forward(self, *xs):
        return torch.cat(xs, dim=1)


class ConcatOp(Op):
    """Concatenates its inputs (``from: [a, b]``) along channels / features."""

    keys = {}
    n_inputs = None

    def infer(self, inputs):
        if len(inputs) < 2:
            raise OpError("concat needs at least two inputs (from: [a, b])")
        seqs = {x.seq for x in inputs}
        if len(seqs) != 1:
            raise OpError("concat inputs mix per-frame and per-sample tensors: " + ", ".join(map(str, inputs)))
        rest = {x.shape[1:] for x in inputs}
        if len(rest) != 1:
            raise OpError("concat inputs disagree beyond the first axis: " + ", ".join(map(str, inputs)))
        return TensorInfo((sum(x.shape[0] for x in inputs), *inputs[0].shape[1:]), inputs[0].seq)

    def module(self):
        return Concat()


class Normalize(nn.Module):
    def __init__(self, offset: float, scale: float):
        super().__init__()
        self.offset, self.scale = offset, scale

    def forward(self, x):
        return x.float() * self.scale + self.offset


class NormalizeOp(Op):
    """Fixed (not learned) input normalization: x * scale + offset; default maps 0..255 to -1..1, as
    PilotNet's hard-coded normalization layer."""

    keys = {"scale": (float, 1.0 / 127.5), "offset": (float, -1.0)}

    def infer(self, inputs):
        return inputs[0]

    def module(self):
        return Normalize(self.offset, self.scale)


@hookimpl
def hmt_layer_ops():
    return {
        "conv2d": Conv2d, "linear": Linear, "rnn": Rnn, "flatten": Flatten, "dropout": Dropout,
        "maxpool": MaxPool, "avgpool": AvgPool, "batchnorm": BatchNorm, "relu": Relu,
        "concat": ConcatOp, "normalize": NormalizeOp, "floor_view": FloorViewOp,
    }


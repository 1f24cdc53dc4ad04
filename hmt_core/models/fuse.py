"""One call instead of six: the live step's shared stem (issue 26, "a faster live step").

Every model of the hierarchy reads the same frame, and most of them begin the same way: the fixed input
normalization, then a convolution of the same kernel and stride, often a second one and a pooling of the
same shape. At one frame a step, each of those small layers costs mostly its call, not its arithmetic
(docs/performance.md). `FusedStem` runs them for several models at once:

- level 1: the models whose first convolution (right after the normalization) has the same kernel,
  stride, padding, bias and activation become one convolution with their kernels concatenated (each
  model keeps its own number of kernels);
- level 2 and on: while every model of a group continues its chain (each layer reads the one before)
  with a layer of the same geometry and the same channel counts, a convolution becomes one grouped
  convolution (``groups`` = the group's models, each group its model's own kernels) and a pooling one
  pooling over the concatenated channels;
- each model's outputs of those layers are channel slices of the fused ones; the model then runs the
  rest of its layers as usual (`GraphModel.encode(given=...)`).

The arithmetic is the same (the same kernels on the same inputs), but a fused convolution may take
another of oneDNN's kernels than the separate ones, so the numbers can differ in the last bits: the
fused step is checked against `Dispatcher.run_lap` to the tolerance of every other parity test
(tests/test_fuse.py), and ``fuse=false`` keeps the step bit for bit the plain module calls. The fused
weights are copies taken when the stem is built (the dispatcher builds it once, from the loaded models).
"""
from __future__ import annotations

import torch
from torch import nn

from .builder import GraphModel, Layer
from .ops import Normalize


def _conv_of(module: nn.Module) -> tuple[nn.Conv2d, bool] | None:
    """(the conv, whether a ReLU follows) of a conv2d layer's module; None for anything else."""
    if isinstance(module, nn.Conv2d):
        return module, False
    if (isinstance(module, nn.Sequential) and len(module) == 2 and isinstance(module[0], nn.Conv2d)
            and isinstance(module[1], nn.ReLU)):
        return module[0], True
    return None


def _key(model: GraphModel, lay: Layer, level: int):
    """What must be equal for a layer to fuse with another model's at this level (None: it cannot). The
    channel counts need not be: a grouped convolution pads every group to the largest (zero kernels)."""
    mod = model.mods[lay.name]
    conv = _conv_of(mod)
    if conv is not None:
        c, relu = conv
        if c.groups != 1 or c.padding_mode != "zeros":
            return None
        return ("conv", c.kernel_size, c.stride, c.padding, c.dilation, c.bias is not None, relu)
    if isinstance(mod, (nn.MaxPool2d, nn.AvgPool2d)):
        return (type(mod).__name__, str(mod))
    return None


def chain(model: GraphModel) -> tuple[tuple | None, list[Layer]]:
    """(the normalization's key, the layers after it that read each the one before: convolutions and
    poolings) of a model; (None, []) when the model does not start with a normalization of its input."""
    lays = model.frame_layers
    if not lays or not isinstance(model.mods[lays[0].name], Normalize) or lays[0].inputs != ["input"]:
        return None, []
    norm = model.mods[lays[0].name]
    out, prev = [], lays[0].name
    for i, lay in enumerate(lays[1:], start=1):
        if lay.inputs != [prev] or _key(model, lay, i) is None:
            break
        out.append(lay)
        prev = lay.name
    return ("normalize", norm.offset, norm.scale), out


class _Stage:
    """One fused layer of a group of models: a convolution (level 1: one convolution of the frame with
    every model's kernels; later levels: a grouped convolution, one group per model) or a pooling.
    ``widths``: each model's block of output channels; a model's own channels are the first of its block,
    the rest (up to `pad_to`, what the next level's groups need) are zero kernels with a zero bias."""

    def __init__(self, members: list[tuple[GraphModel, Layer]], level: int, in_widths: list[int] | None,
                 pad_to: list[int]):
        first = members[0][0].mods[members[0][1].name]
        conv = _conv_of(first)
        if conv is None:  # a pooling keeps its input's blocks
            self.pool, self.conv, self.widths = first, None, list(in_widths)
            return
        c, self.relu = conv
        convs = [_conv_of(m.mods[lay.name])[0] for m, lay in members]
        self.widths = [max(k.out_channels, w) for k, w in zip(convs, pad_to)]
        groups = 1 if level == 1 else len(convs)
        if groups > 1:  # a grouped convolution: every group as wide as the widest
            self.widths = [max(self.widths)] * groups
        cin = c.in_channels if level == 1 else max(in_widths)
        weight = torch.zeros((sum(self.widths), cin, *c.kernel_size), dtype=c.weight.dtype, device=c.weight.device)
        bias = weight.new_zeros(sum(self.widths)) if c.bias is not None else None
        row = 0
        for k, w in zip(convs, self.widths):
            weight[row:row + k.out_channels, :k.in_channels] = k.weight.detach()
            if bias is not None:
                bias[row:row + k.out_channels] = k.bias.detach()
            row += w
        self.conv = nn.Conv2d(cin * groups, weight.shape[0], c.kernel_size, c.stride, c.padding, c.dilation,
                              groups=groups, bias=bias is not None).to(weight.device)
        with torch.no_grad():
            self.conv.weight.copy_(weight)
            if bias is not None:
                self.conv.bias.copy_(bias)
        self.conv.eval()
        self.pool = None

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if self.conv is None:
            return self.pool.forward(x)
        y = self.conv.forward(x)
        return torch.relu_(y) if self.relu else y


class FusedStem:
    """The fused first layers of `models` (see the module's docstring). ``stem(frames, models, shared)``
    -> {id(model): {layer name: tensor}} for the models given (each of them among those the stem was
    built for), to hand to ``model.encode(frames, given=...)``; groups are built on first use for each
    set of models that encodes a batch together, so the warm and lazy steps fuse too."""

    def __init__(self, models: list[GraphModel]):
        self.models = {id(m): m for m in models}
        self.chains = {id(m): chain(m) for m in models}
        self.norms = {id(m): m.frame_layers[0].name for m in models if self.chains[id(m)][0] is not None}
        self._plans: dict[tuple, list] = {}

    def _plan(self, ids: tuple) -> list:
        """[(norm key, group tree) per group of at least two models] for the models `ids`; a tree node is
        (its models, its stage, its child nodes): at each level the models of a node whose next layers have
        the same key continue together, two or more of them in a child node."""
        groups: dict = {}
        for i in ids:
            norm, lays = self.chains[i]
            if norm is None or not lays:
                continue
            m = self.models[i]
            groups.setdefault((norm, _key(m, lays[0], 1)), []).append(m)
        return [(norm, self._node(sorted(members, key=self._signature), 1)) for (norm, _), members in groups.items()
                if len(members) >= 2]

    def _signature(self, m: GraphModel) -> tuple:
        """A model's chain keys from level 2 on: sorted by it, the models that go on alike at every level
        are next to each other, so that each child of a node reads one contiguous run of channels."""
        return tuple(repr(_key(m, lay, i)) for i, lay in enumerate(self.chains[id(m)][1][1:], start=2))

    def _node(self, members: list[GraphModel], level: int, in_widths: list[int] | None = None) -> tuple:
        """A tree node: (its models, its stage, [(first, end, child node)], its level, their channels)."""
        lays = [self.chains[id(m)][1] for m in members]
        nxt = [_key(m, ls[level], level + 1) if len(ls) > level else None for m, ls in zip(members, lays)]
        runs, i = [], 0
        while i < len(members):  # the runs of two or more models whose next layers fuse
            j = i + 1
            while j < len(members) and nxt[i] is not None and nxt[j] == nxt[i]:
                j += 1
            if nxt[i] is not None and j - i >= 2:
                runs.append((i, j))
            i = j
        real = [int(ls[level - 1].info.shape[0]) for ls in lays]
        pad_to = [0] * len(members)
        for a, b in runs:
            if nxt[a][0] == "conv":  # a grouped convolution next: every group as wide as the widest
                pad_to[a:b] = [max(real[a:b])] * (b - a)
        stage = _Stage([(m, ls[level - 1]) for m, ls in zip(members, lays)], level, in_widths, pad_to)
        children = [(a, b, self._node(members[a:b], level + 1, stage.widths[a:b])) for a, b in runs]
        return members, stage, children, level, real

    def _run(self, node: tuple, x: torch.Tensor, out: dict) -> None:
        members, stage, children, level, real = node
        y = stage(x)
        starts = [0]
        for m, w, r in zip(members, stage.widths, real):
            out[id(m)][self.chains[id(m)][1][level - 1].name] = y.narrow(1, starts[-1], r)
            starts.append(starts[-1] + w)
        for a, b, child in children:
            self._run(child, y.narrow(1, starts[a], starts[b] - starts[a]), out)

    def __call__(self, frames: torch.Tensor, models: list[GraphModel], shared: dict) -> dict[int, dict]:
        ids = tuple(sorted({id(m) for m in models}))
        if ids not in self._plans:
            self._plans[ids] = self._plan(ids)
        out: dict[int, dict] = {}
        for norm, root in self._plans[ids]:
            members = root[0]
            x = shared.get(norm)  # the same memo as GraphModel.encode's (one normalization per batch of frames)
            if x is None:
                x = shared[norm] = members[0].mods[self.norms[id(members[0])]].forward(frames)
            for m in members:
                out[id(m)] = {self.norms[id(m)]: x}
            # channels-last: oneDNN's grouped convolutions and poolings are several times faster on it at one
            # frame (docs/performance.md); the models' own layers read the slices in any memory format
            self._run(root, x.contiguous(memory_format=torch.channels_last), out)
        return out

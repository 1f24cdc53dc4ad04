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
  rest of its layers as usual (`GraphModel.encode(given=...)`);
- the fixed input normalization (x * scale + offset) is folded into the level-1 convolution when it
  pads nothing (its kernels times scale, its bias plus offset times each kernel's sum: the same
  function of the raw frame), so the frame goes in as it came, converted to float once; a model whose
  other layers read the normalized frame gets it computed as before.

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
    """What must be equal for a layer to fuse with another model's at this level (None: it cannot)."""
    mod = model.mods[lay.name]
    conv = _conv_of(mod)
    if conv is not None:
        c, relu = conv
        if c.groups != 1 or c.padding_mode != "zeros":
            return None
        geometry = ("conv", c.kernel_size, c.stride, c.padding, c.dilation, c.bias is not None, relu)
        # level 1 reads the one frame: any number of kernels; later levels become grouped convolutions
        return geometry if level == 1 else (*geometry, c.in_channels, c.out_channels)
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


def _reads(model: GraphModel, name: str, skip: list[Layer]) -> bool:
    """Whether a layer of `model` other than those of `skip` reads `name`'s output, or hands it on."""
    skipped = {lay.name for lay in skip}
    return name in model.handoff or any(name in lay.inputs for lay in model.layers if lay.name not in skipped)


class _Stage:
    """One fused layer of a group: a convolution (grouped from level 2 on) or a pooling. `norm`: the
    (offset, scale) of an input normalization to fold into a level-1 convolution that pads nothing
    (`folds` says whether it did)."""

    def __init__(self, members: list[tuple[GraphModel, Layer]], level: int, norm: tuple[float, float] | None = None):
        first = members[0][0].mods[members[0][1].name]
        conv = _conv_of(first)
        self.folds = False
        if conv is None:
            self.pool, self.conv = first, None
            self.splits = None  # a pooling keeps the channel split of its input
            return
        c, self.relu = conv
        convs = [_conv_of(m.mods[lay.name])[0] for m, lay in members]
        self.splits = [k.out_channels for k in convs]
        weight = torch.cat([k.weight.detach() for k in convs]).clone()
        bias = torch.cat([k.bias.detach() for k in convs]).clone() if c.bias is not None else None
        groups = 1 if level == 1 else len(convs)
        if norm is not None and level == 1 and all(p == 0 for p in c.padding):
            offset, scale = norm  # conv(x * scale + offset) = conv'(x): kernels * scale, bias + offset * sum(kernels)
            shift = offset * weight.sum(dim=(1, 2, 3))
            bias = shift if bias is None else bias + shift
            weight = weight * scale
            self.folds = True
        self.conv = nn.Conv2d(weight.shape[1] * groups, weight.shape[0], c.kernel_size, c.stride, c.padding,
                              c.dilation, groups=groups, bias=bias is not None).to(weight.device)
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
        # the models that read their normalized frame elsewhere than in their first fused layer
        self.reads_norm = {i: _reads(self.models[i], name, self.chains[i][1][:1]) for i, name in self.norms.items()}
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
        return [(norm, self._node(members, 1, norm[1:])) for (norm, _), members in groups.items() if len(members) >= 2]

    def _node(self, members: list[GraphModel], level: int, norm: tuple[float, float] | None = None) -> tuple:
        stage = _Stage([(m, self.chains[id(m)][1][level - 1]) for m in members], level, norm)
        subgroups: dict = {}
        for m in members:
            lays = self.chains[id(m)][1]
            if len(lays) > level:
                subgroups.setdefault(_key(m, lays[level], level + 1), []).append(m)
        children = [self._node(sub, level + 1) for sub in subgroups.values() if len(sub) >= 2]
        return members, stage, children, level

    def _run(self, node: tuple, x: torch.Tensor, splits: list[int], out: dict) -> None:
        members, stage, children, level = node
        y = stage(x)
        splits = stage.splits or splits
        parts = dict(zip([id(m) for m in members], y.split(splits, dim=1)))
        for m in members:
            out[id(m)][self.chains[id(m)][1][level - 1].name] = parts[id(m)]
        for child in children:
            sub = child[0]
            xs = y if len(sub) == len(members) else torch.cat([parts[id(m)] for m in sub], dim=1)
            self._run(child, xs, [parts[id(m)].shape[1] for m in sub], out)

    def __call__(self, frames: torch.Tensor, models: list[GraphModel], shared: dict) -> dict[int, dict]:
        ids = tuple(sorted({id(m) for m in models}))
        if ids not in self._plans:
            self._plans[ids] = self._plan(ids)
        out: dict[int, dict] = {}
        for norm, root in self._plans[ids]:
            members, stage = root[0], root[1]
            x = shared.get(norm)  # the same memo as GraphModel.encode's (one normalization per batch of frames)
            if x is None and (not stage.folds or any(self.reads_norm[id(m)] for m in members)):
                x = shared[norm] = members[0].mods[self.norms[id(members[0])]].forward(frames)
            for m in members:  # None: a normalized frame that no layer of the model reads (folded)
                out[id(m)] = {self.norms[id(m)]: x}
            # channels-last: oneDNN's convolutions and poolings are faster on it at one frame (docs/performance.md),
            # the models' own layers read the slices in any memory format; the raw frame converts cheapest as uint8
            cl = torch.channels_last
            self._run(root, frames.contiguous(memory_format=cl).float() if stage.folds else x.contiguous(memory_format=cl),
                      [], out)
        return out

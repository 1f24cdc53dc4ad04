"""The layer builder: a model's YAML -> a `GraphModel` (a torch.nn.Module), with inferred shapes.

A model config (``conf/model/<name>.yaml``, from hmt or any plugin) looks like::

    name: srn_zone2
    role: servant            # classifier | servant
    input: [6, 94, 168]      # C, H, W of one frame (overridable: model.input=[3,66,200])
    output_scale: 100        # servants: the head's output times this is steering
    smoothing: 0.0           # servants: the steering low-pass the dispatcher applies (trainer.smoothing=auto fits it)
    layers:
      - {op: normalize}
      - {op: conv2d, out: 24, kernel: 5, stride: 2}     # ReLU by default (the paper: ReLU throughout)
      - {op: maxpool, kernel: 4}
      - {op: flatten}
      - {op: rnn, hidden: 64, frames: 20}               # RNN over the 20 past frames (cell: elman | gru | lstm)
      - {op: linear, out: 1}                            # the last layer has no activation by default

The output layer (a linear one) is initialized to zero, so an untrained servant steers straight
ahead and an untrained classifier is uniform. Each layer takes the previous layer's output unless it
names its input(s) with ``from:`` (a layer ``name`` or a list of names; ``input`` is the model's
input). Layers get the default name ``<op><index>`` unless they set ``name:``. The model's output is
the last layer.

Time: a model consumes a window of ``history`` frames (the longest ``rnn.frames``; 1 without rnn).
Layers before an rnn run per frame; an rnn folds the window into one vector per sample. This split
is what `encode` (per frame, cached by the dispatcher) and `decode` (over the window) expose.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from hmt_core.config import search_dirs, to_plain
from hmt_core.config.schema import smoothing_value
from hmt_core.errors import ConfigError
from hmt_core.interfaces import Classifier, Servant
from hmt_core.plugins import HmtPluginManager, get_manager
from hmt_core.tasks import get_tasks
from .ops import Normalize, Op, OpError, TensorInfo, WindowRNN

MODEL_KEYS = {"name", "role", "input", "output_scale", "layers", "task", "description", "base_laps", "epochs",
              "smoothing", "head", "schedule_as"}
ROLES = ("classifier", "servant")
HEADS = ("softmax", "options")  # a classifier's outputs: one task (softmax) | every task available (sigmoid each)


@dataclass
class Layer:
    name: str
    op_name: str
    op: Op
    inputs: list[str]
    info: TensorInfo
    macs: int
    params: int = 0
    spec: dict = field(default_factory=dict)


def layer_ops(select=None) -> dict:
    """``op name -> Op class`` from every plugin's ``hmt_layer_ops`` (the core's built-ins first); an op
    name registered twice is a ConfigError naming both plugins."""
    pm = select if isinstance(select, HmtPluginManager) else get_manager(select)
    ops: dict = {}
    owner: dict = {}
    for plugin, mapping in pm.results("hmt_layer_ops"):
        for name, cls in mapping.items():
            if name in ops:
                raise ConfigError(
                    f"layer op {name!r} is registered twice: by plugin {owner[name]!r} and by plugin {plugin!r}"
                )
            ops[name], owner[name] = cls, plugin
    return ops


def list_models(role: str | None = None) -> list[str]:
    """Every model config name on the search path (hmt's ``conf/model`` and each plugin's), sorted; with
    `role`, only that role's (read from the YAML, nothing built)."""
    names = sorted({p.stem for d in search_dirs("model") for p in d.glob("*.yaml")})
    if role is None:
        return names
    return [n for n in names if OmegaConf.load(find_model_file(n)).get("role") == role]


def find_model_file(name: str) -> Path | None:
    """The YAML file of a model config name on hmt's search path (core conf + plugin conf dirs)."""
    for d in search_dirs("model"):
        p = d / f"{name}.yaml"
        if p.is_file():
            return p
    return None


def load_model_config(name_or_path: str | Path) -> tuple[dict, str]:
    """(config dict, source file) for a model name on the search path or a path to a YAML file."""
    p = Path(name_or_path)
    if not (p.suffix in (".yaml", ".yml") and p.exists()):
        found = find_model_file(str(name_or_path))
        if found is None:
            raise ConfigError(f"no model config named {name_or_path!r} (plugins loaded: {get_manager().names})")
        p = found
    try:
        cfg = OmegaConf.to_container(OmegaConf.load(p), resolve=True)
    except Exception as e:  # noqa: BLE001 - YAML errors of any kind become one line
        raise ConfigError(f"cannot read model config: {e}".splitlines()[0], path=p) from None
    return cfg, str(p)


class GraphModel(nn.Module):
    """A model built from YAML. ``forward(x)`` takes (B, T, C, H, W) (uint8 or float), T >= history.

    Classifiers return logits (B, n_tasks); servants return steering (B,).
    """

    def __init__(self, cfg: dict, source: str = "<config>", n_tasks: int | None = None):
        super().__init__()
        self.source = source
        self.cfg = cfg
        self._err = lambda msg: ConfigError(msg, path=source)
        unknown = set(cfg) - MODEL_KEYS
        if unknown:
            raise self._err(f"unknown model key(s) {sorted(unknown)} (allowed: {sorted(MODEL_KEYS)})")
        for key in ("name", "role", "input", "layers"):
            if key not in cfg:
                raise self._err(f"missing model key {key!r}")
        self.name = str(cfg["name"])
        self.role = cfg["role"]
        if self.role not in ROLES:
            raise self._err(f"model key 'role' must be one of {ROLES}, got {self.role!r}")
        inp = cfg["input"]
        if not (isinstance(inp, (list, tuple)) and len(inp) == 3 and all(isinstance(v, int) and v > 0 for v in inp)):
            raise self._err(f"model key 'input' must be [C, H, W] positive integers, got {inp!r}")
        self.input_shape = tuple(inp)
        self.output_scale = float(cfg.get("output_scale", 100.0 if self.role == "servant" else 1.0))
        # servants: steering_t = (1 - s) * output_t + s * steering_(t-1) (hmt_core.models.dispatcher.low_pass)
        self.smoothing = smoothing_value(cfg.get("smoothing", 0.0), "model key 'smoothing'", source)
        # classifiers: softmax (the paper's MCN: the one task) | options (multi-label: each output a sigmoid,
        # "this task is available here", trained on the recorded option sets; issue 30)
        self.head = str(cfg.get("head", "softmax"))
        if self.head not in HEADS or (self.role != "classifier" and "head" in cfg):
            raise self._err(f"model key 'head' is for classifiers, one of {HEADS}; got {cfg.get('head')!r}"
                            + ("" if self.role == "classifier" else f" on a {self.role}"))
        if n_tasks is None:
            n_tasks = len(get_tasks())
        self.n_tasks = n_tasks
        self._plans: dict[int, list] = {}  # id(a layer list) -> its live plan (`_run_live`), built on first use
        self._build(cfg["layers"])

    # --- construction --------------------------------------------------------------------------
    def _build(self, specs):
        ops = layer_ops()
        if not isinstance(specs, list) or not specs:
            raise self._err("model key 'layers' must be a non-empty list")
        infos = {"input": TensorInfo(self.input_shape, True)}
        self.layers: list[Layer] = []
        self.mods = nn.ModuleDict()
        prev = "input"
        for i, spec in enumerate(specs):
            where = f"layer {i}"
            if not isinstance(spec, dict) or "op" not in spec:
                raise self._err(f"{where}: each layer needs an 'op' key, got {spec!r}")
            spec = dict(spec)
            op_name = spec.pop("op")
            name = str(spec.pop("name", f"{op_name}{i}"))
            where = f"layer {i} ({name})"
            if op_name not in ops:
                raise self._err(f"{where}: unknown op {op_name!r} (known: {', '.join(sorted(ops))})")
            src = spec.pop("from", prev)
            srcs = [src] if isinstance(src, str) else list(src)
            for s in srcs:
                if s not in infos:
                    raise self._err(f"{where}: 'from' names {s!r}, which is not an earlier layer")
            if name in infos:
                raise self._err(f"{where}: layer name {name!r} is used twice")
            last = i == len(specs) - 1
            if last and "act" in ops[op_name].keys and "act" not in spec:
                spec["act"] = "none"  # the output layer is linear unless it says otherwise
            try:
                op = ops[op_name](spec, {"n_tasks": self.n_tasks})
                n_in = ops[op_name].n_inputs
                if n_in is not None and len(srcs) != n_in:
                    raise OpError(f"takes {n_in} input(s), got {len(srcs)} ({srcs})")
                in_infos = [infos[s] for s in srcs]
                info = op.infer(in_infos)
                module = op.module()
                macs = op.macs(in_infos, info)
            except OpError as e:
                raise self._err(f"{where}, op {op_name}: {e}") from None
            self.mods[name] = module
            params = sum(p.numel() for p in module.parameters())
            self.layers.append(Layer(name, op_name, op, srcs, info, macs, params, spec))
            infos[name] = info
            prev = name
        out = self.layers[-1]
        want = (self.n_tasks,) if self.role == "classifier" else (1,)
        if out.info.shape != want:
            raise self._err(
                f"layer {len(specs) - 1} ({out.name}): a {self.role} must output {want[0]} value(s) "
                f"per sample, this one outputs {out.info}"
            )
        self.output = out.name
        head = [m for m in self.mods[out.name].modules() if isinstance(m, nn.Linear)]
        if head:  # the output starts at zero (straight ahead / uniform task probabilities): no
            nn.init.zeros_(head[-1].weight)  # exploding first epoch from x output_scale outputs
            if head[-1].bias is not None:
                nn.init.zeros_(head[-1].bias)
        rnns = [lay for lay in self.layers if lay.op_name == "rnn"]
        self.history = max([lay.op.frames for lay in rnns], default=1)
        # frame stage = layers whose output is per frame; the encoder hands over what a per-sample
        # layer reads of it: for an rnn its input already projected by the rnn's input weights (the
        # per-frame half of the rnn, key "<rnn>:in"; see ops.WindowRNN), for any other op the tensor
        # itself; or the output when the model has no rnn.
        self.frame_layers = [lay for lay in self.layers if lay.info.seq]
        per_sample = [lay for lay in self.layers if not lay.info.seq]
        self.projected = {lay.name: (f"{lay.name}:in", lay.inputs[0]) for lay in per_sample
                          if isinstance(self.mods[lay.name], WindowRNN)}
        handoff = {s for lay in per_sample if lay.name not in self.projected
                   for s in lay.inputs if s == "input" or infos[s].seq}
        handoff |= {key for key, _ in self.projected.values()}
        if out.info.seq:
            handoff.add(out.name)
        self.handoff = sorted(handoff)
        self.sample_layers = per_sample

    # --- compute -------------------------------------------------------------------------------
    def _run(self, layers, values, live: bool = False, shared: dict | None = None):
        if live:
            return self._run_live(layers, values, shared)
        for lay in layers:
            if lay.name in self.projected:  # an rnn of the window stage: it reads its projected frames
                values[lay.name] = self.mods[lay.name].recur(values[self.projected[lay.name][0]])
            else:
                values[lay.name] = self.mods[lay.name](*[values[s] for s in lay.inputs])
        return values

    def _run_live(self, layers, values, shared):
        """`_run` for the live step (eval mode, no autograd): the same torch ops on the same tensors in
        the same order, so the same numbers bit for bit, minus the per-layer module-call overhead: each
        layer runs from a plan built once (`_live_step`: its torch function with its weights bound, the
        ReLU after a conv or linear applied in place on its fresh output, dropout and the identity passing
        their input on), and a layer that reads the model's input and depends on nothing learned
        (`normalize`) is taken from `shared` when another model already computed it on the same frames."""
        plan = self._plans.get(id(layers))
        if plan is None:
            plan = self._plans[id(layers)] = [self._live_step(lay) for lay in layers]
        for name, kind, fn, ins in plan:
            if name in values:  # given by the caller (the dispatcher's fused stem, models/fuse.py)
                continue
            if kind == _CALL:
                values[name] = fn(values[ins[0]]) if len(ins) == 1 else fn(*[values[s] for s in ins])
            elif kind == _PASS:
                values[name] = values[ins[0]]
            else:  # _NORMALIZE: once per batch of frames for every model that reads them (`shared`)
                key = fn
                out = None if shared is None else shared.get(key)
                if out is None:
                    out = self.mods[name].forward(values["input"])
                    if shared is not None:
                        shared[key] = out
                values[name] = out
        return values

    def _live_step(self, lay: Layer) -> tuple:
        """One layer of the live plan: (name, kind, function, input names)."""
        mod = self.mods[lay.name]
        if lay.name in self.projected:  # an rnn of the window stage: it folds its projected frames
            return lay.name, _CALL, mod.recur, [self.projected[lay.name][0]]
        if isinstance(mod, Normalize) and lay.inputs == ["input"]:
            return lay.name, _NORMALIZE, ("normalize", mod.offset, mod.scale), lay.inputs
        if isinstance(mod, (nn.Dropout, nn.Identity)):  # eval mode: its input, unchanged
            return lay.name, _PASS, None, lay.inputs
        return lay.name, _CALL, _live_function(mod), lay.inputs

    def _apply(self, fn, *args, **kwargs):
        self._plans = {}  # the live plan binds weight tensors: built again after a move or a cast
        return super()._apply(fn, *args, **kwargs)

    def __getstate__(self):  # a copy (deepcopy, pickle) builds its own plan, bound to its own weights
        state = dict(self.__dict__)
        state["_plans"] = {}
        return state

    def encode(self, frames: torch.Tensor, shared: dict | None = None, live: bool = False,
               given: dict | None = None) -> dict[str, torch.Tensor]:
        """Per-frame part: (N, C, H, W) -> {handoff name: (N, ...)}. Run once per frame.

        ``live=True`` (the dispatcher's live step, eval mode under torch.inference_mode): the same
        numbers through `_run_live`; `shared`, a dict the caller keeps for one batch of frames, lets
        the models that read that batch compute its input normalization once between them; `given`:
        {layer name: its output on these frames} already computed (the fused stem), not run again."""
        values = self._run(self.frame_layers, {"input": frames, **(given or {})}, live or shared is not None or
                           given is not None, shared)
        for name, (key, src) in self.projected.items():
            values[key] = self.mods[name].project(values[src])
        return {k: values[k] for k in self.handoff}

    def decode(self, feats: dict[str, torch.Tensor], live: bool = False) -> torch.Tensor:
        """Window part: {handoff name: (B, T, ...)} -> output (B, n_tasks) or steering (B,)."""
        if not self.sample_layers:  # no rnn: the output is per frame; use the newest frame
            y = feats[self.output][:, -1]
        else:
            y = self._run(self.sample_layers, dict(feats), live)[self.output]
        if self.role == "servant":
            return y[:, 0] * self.output_scale
        return y

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 4:  # (B, C, H, W): a single frame per sample
            x = x.unsqueeze(1)
        b, t = x.shape[:2]
        feats = self.encode(x.reshape(b * t, *x.shape[2:]))
        return self.decode({k: v.reshape(b, t, *v.shape[1:]) for k, v in feats.items()})

    def decode_windows(self, feats: dict[str, torch.Tensor], history: int | None = None,
                       rows: torch.Tensor | None = None) -> torch.Tensor:
        """Whole-lap path: per-frame features {name: (N, ...)} of N consecutive frames -> one output per
        frame (or per frame index in `rows`), each from its own window of `history` frames, the lap's
        first frame repeated before it."""
        t = history or self.history
        n = next(iter(feats.values())).shape[0]
        rows = torch.arange(n) if rows is None else torch.as_tensor(rows, dtype=torch.long)
        idx = (rows.unsqueeze(1) + torch.arange(t).unsqueeze(0) - (t - 1)).clamp(min=0)  # (R, t)
        return self.decode({k: v[idx] for k, v in feats.items()})

    # --- reporting -----------------------------------------------------------------------------
    @property
    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def step_macs(self) -> int:
        """MACs of one live step: the frame stage once (past frames are cached) + the window part."""
        return sum(lay.macs for lay in self.layers)

    def window_macs(self) -> int:
        """MACs of one sample computed from scratch: the frame stage on every frame of the window."""
        return sum(lay.op.macs_from_scratch(lay.macs, self.history, lay.info.seq) for lay in self.layers)


_CALL, _PASS, _NORMALIZE = range(3)  # the kinds of a live plan's layers (`GraphModel._live_step`)


def _live_function(module: nn.Module):
    """`module`'s eval-mode forward as one function of its input(s), for `GraphModel._run_live`: the
    same torch ops as its forward, called directly with its weights bound (no module-call machinery, no
    attribute lookups per call); a conv or linear followed by a ReLU (the ops' ``act: relu``) applies
    the ReLU in place on its fresh output."""
    relu = (isinstance(module, nn.Sequential) and len(module) == 2 and isinstance(module[1], nn.ReLU)
            and isinstance(module[0], (nn.Conv2d, nn.Linear)))
    core = module[0] if relu else module
    if isinstance(core, nn.Conv2d) and core.padding_mode == "zeros" and not isinstance(core.padding, str):
        w, b, st, pad, dil, g = core.weight, core.bias, core.stride, core.padding, core.dilation, core.groups
        if relu:
            return lambda x: torch.relu_(torch.conv2d(x, w, b, st, pad, dil, g))
        return lambda x: torch.conv2d(x, w, b, st, pad, dil, g)
    if type(core) is nn.Linear:
        w, b = core.weight, core.bias
        if relu:
            return lambda x: torch.relu_(nn.functional.linear(x, w, b))
        return lambda x: nn.functional.linear(x, w, b)
    if type(core) is nn.Flatten:
        start, end = core.start_dim, core.end_dim
        return lambda x: x.flatten(start, end)
    if relu:
        f = core.forward
        return lambda x: torch.relu_(f(x))
    return module.forward


class ClassifierNet(GraphModel, Classifier):
    """A GraphModel with role ``classifier``: (B, 1, C, H, W) -> task logits (B, n_tasks)."""

    def probabilities(self, logits: torch.Tensor) -> torch.Tensor:
        """Logits (B, n_tasks) -> per-task probabilities: a softmax (they sum to 1) or, with
        ``head: options``, a sigmoid per task (each says whether that task is available)."""
        return torch.sigmoid(logits) if self.head == "options" else torch.softmax(logits, dim=1)


class ServantNet(GraphModel, Servant):
    """A GraphModel with role ``servant``: (B, history, C, H, W) -> steering (B,)."""


def build_model(model: str | Path | dict | DictConfig, input_shape=None, n_tasks: int | None = None) -> GraphModel:
    """Build a model from a config name on the search path, a YAML path, or a config mapping."""
    if isinstance(model, (str, Path)):
        cfg, source = load_model_config(model)
    else:
        cfg = to_plain(model)
        found = find_model_file(str(cfg.get("name", ""))) if isinstance(cfg, dict) else None
        source = str(found) if found else f"<config model={cfg.get('name', '?') if isinstance(cfg, dict) else '?'}>"
    if not isinstance(cfg, dict):
        raise ConfigError("a model config must be a mapping", path=source if isinstance(model, dict) else model)
    if input_shape is not None:
        cfg = {**cfg, "input": [int(v) for v in input_shape]}
    cls = ClassifierNet if isinstance(cfg, dict) and cfg.get("role") == "classifier" else ServantNet
    return cls(cfg, source=source, n_tasks=n_tasks)

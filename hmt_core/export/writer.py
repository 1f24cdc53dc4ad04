"""`export_bundle(checkpoints, out)`: a folder of checkpoints -> a deploy bundle, kept only if its
ONNX path steers as the torch path does.

The split is the live step's (`Dispatcher.step`): the MCN and every single-frame servant are one graph
each (uint8 frames (N, C, H, W) -> probabilities / steering); a recurrent servant is two, its per-frame
``encode`` (frames -> the handoff tensors: each rnn's input already projected by its input weights,
what the dispatcher caches) and its ``decode`` over a cached window ((B, history, ...) -> steering).
Batch axes are dynamic; the window length is fixed at the servant's history.

Exporter: torch's legacy TorchScript exporter (``dynamo=False``) at opset `OPSET`, pinned. With torch
2.13 the default dynamo exporter needs onnxscript, which is not installed here; the rnn's loop over a
fixed window traces to a fixed unrolled graph, which is what the live step runs.

Parity (`PARITY_TOL`), on two inputs: a simulator lap (the expert driving the bundled five-zone track,
rendered as the car's camera would see it: what the networks are trained on) and a seeded uint8 frame
sequence in runs around random images (it forces task switches whatever the weights, so the handover
and the cache bookkeeping of a switch are exercised even for untrained models). On each: every
network's ONNX outputs against torch's (the MCN's task at every frame, each servant's steering at every
frame from its own window), and the whole hierarchy through `BundlePilot.step` against
`Dispatcher.step` and `Dispatcher.run_lap`. A failure writes nothing and is one line naming the model,
the input and its worst frame.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import time
import warnings
from contextlib import contextmanager, redirect_stderr
from pathlib import Path

import numpy as np
import torch
from torch import nn

from hmt_core import __version__
from hmt_core.config.schema import task_filter_value
from hmt_core.data.preprocess import NET_HW
from hmt_core.decision import OPTIONS_FILE
from hmt_core.errors import ConfigError
from hmt_core.models.builder import GraphModel
from hmt_core.models.ops import RNN_GATES, WindowRNN
from hmt_core.models.checkpoint import HANDOVER_FILE, TASK_FILTER_FILE, load_fit, load_models, trained_label_lead
from hmt_core.models.dispatcher import Dispatcher, SingleServant
from hmt_core.sim.setup import SimSetup
from hmt_core.tasks import DrivingTask, TaskRegistry, get_tasks

from .runtime import BUNDLE_FILE, FORMAT, SCHEMA_VERSION, BundlePilot, bundle_task_filter, sha256, task_rows

OPSET = 17
EXPORTER = "torch.onnx.export(dynamo=False), the TorchScript exporter"
PARITY_TOL = 1e-3  # steering on [-100, 100]
REPORT_FILE = "export_report.json"


class _Probs(nn.Module):
    def __init__(self, m):
        super().__init__()
        self.m = m

    def forward(self, frames):
        return self.m.probabilities(self.m(frames.unsqueeze(1)))


class _FrameServant(nn.Module):
    def __init__(self, m):
        super().__init__()
        self.m = m

    def forward(self, frames):
        return self.m.decode({k: v[:, None] for k, v in self.m.encode(frames).items()})


class _Encode(nn.Module):
    def __init__(self, m):
        super().__init__()
        self.m = m

    def forward(self, frames):
        f = self.m.encode(frames)
        return tuple(f[k] for k in self.m.handoff)


class _Decode(nn.Module):
    def __init__(self, m):
        super().__init__()
        self.m = m

    def forward(self, *windows):
        return self.m.decode(dict(zip(self.m.handoff, windows)))


class _NativeRecur(nn.Module):
    """A `WindowRNN`'s window fold as torch's own RNN module, which the exporter writes as one ONNX
    RNN / GRU / LSTM node instead of the unrolled loop of `recur` (thousands of nodes for a 40-frame
    GRU, each with its own call overhead in onnxruntime). The decode graph's input is already
    projected (``<rnn>:in``), so the module's input weights are the identity and its input bias zero:
    the same equations with the same hidden weights (x * 1 + 0 terms are exact in float); parity checks
    the result against `recur` as for every graph."""

    def __init__(self, w: WindowRNN):
        super().__init__()
        hidden, self.frames = w.rnn.hidden_size, w.frames
        width = RNN_GATES[w.cell] * hidden
        if w.cell == "elman":
            self.rnn = nn.RNN(width, hidden, nonlinearity="relu", batch_first=True)
        else:
            self.rnn = {"gru": nn.GRU, "lstm": nn.LSTM}[w.cell](width, hidden, batch_first=True)
        with torch.no_grad():
            self.rnn.weight_ih_l0.copy_(torch.eye(width))
            self.rnn.bias_ih_l0.zero_()
            self.rnn.weight_hh_l0.copy_(w.rnn.weight_hh_l0)
            self.rnn.bias_hh_l0.copy_(w.rnn.bias_hh_l0)
        self.rnn.requires_grad_(False)  # traced as constants of the graph (the module is not registered)

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        out, _ = self.rnn(p[:, p.shape[1] - self.frames:])
        return out[:, -1]


@contextmanager
def _native_rnns(m: GraphModel):
    """While exporting: every rnn of `m` folds its window with `_NativeRecur` (see there)."""
    rnns = [x for x in m.modules() if isinstance(x, WindowRNN)]
    for w in rnns:  # an instance attribute, not a submodule: it shadows the class's method
        object.__setattr__(w, "recur", _NativeRecur(w).eval())
    try:
        yield
    finally:
        for w in rnns:
            object.__delattr__(w, "recur")  # the class's own method again


def _onnx_export(module: nn.Module, args: tuple, path: Path, inputs: list[str], outputs: list[str], batch: str):
    with warnings.catch_warnings(), redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        torch.onnx.export(module.eval(), args, str(path), dynamo=False, opset_version=OPSET, do_constant_folding=True,
                          input_names=inputs, output_names=outputs,
                          dynamic_axes={n: {0: batch} for n in [*inputs, *outputs]})


def parity_frames(n: int, shape, seed: int = 0, segment: int = 12) -> np.ndarray:
    """A seeded uint8 frame sequence (n, C, H, W): runs of `segment` frames around one random image
    each (small noise frame to frame), so that the MCN switches task between runs."""
    rng = np.random.default_rng(seed)
    k = n // segment + 1
    levels = rng.integers(0, 256, (k, shape[0], 1, 1), dtype=np.int16)  # each run its own colours
    bases = levels + rng.integers(-40, 41, (k, *shape), dtype=np.int16)
    noise = rng.integers(-6, 7, (n, *shape), dtype=np.int16)
    return np.clip(bases[np.arange(n) // segment] + noise, 0, 255).astype(np.uint8)


def sim_lap_frames(n: int, track: str = "five_zone", direction: str = "ccw", seed: int = 0,
                   tasks=None) -> np.ndarray:
    """`n` frames of the expert driving `track` on the simulator (network inputs, uint8)."""
    return SimSetup.create(track, seed=seed, tasks=tasks).run(direction).expert_frames(n)[0]


def _git_commit() -> str | None:
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                           text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return (r.stdout.strip() or None) if r.returncode == 0 else None


def _export_servant(m: GraphModel, tmp: Path, example: torch.Tensor) -> dict:
    spec = {"history": int(m.history), "smoothing": float(m.smoothing)}
    if m.history == 1:
        spec["model"] = f"{m.name}.onnx"
        _onnx_export(_FrameServant(m), (example,), tmp / spec["model"], ["frames"], ["steering"], "n")
        return spec
    names = [f"h{j}" for j in range(len(m.handoff))]
    with torch.no_grad():
        feats = m.encode(example)
    spec["encode"], spec["decode"] = f"{m.name}.encode.onnx", f"{m.name}.decode.onnx"
    spec["handoff"] = [{"key": k, "name": n, "shape": list(feats[k].shape[1:])} for k, n in zip(m.handoff, names)]
    _onnx_export(_Encode(m), (example,), tmp / spec["encode"], ["frames"], names, "n")
    windows = tuple(feats[k][:1, None].expand(1, m.history, *feats[k].shape[1:]).contiguous() for k in m.handoff)
    with _native_rnns(m):
        _onnx_export(_Decode(m), windows, tmp / spec["decode"], names, ["steering"], "b")
    return spec


def _servant_parity(m: GraphModel, pilot_servant, frames: np.ndarray) -> np.ndarray:
    """|ONNX - torch| raw steering at every frame, each from its own window (the first frame repeated)."""
    with torch.no_grad():
        x = torch.as_tensor(frames)
        feats = m.encode(x)
        ref = m.decode_windows(feats).clamp(-100.0, 100.0).numpy()
    enc = pilot_servant.encoder.run(None, {"frames": frames})
    if pilot_servant.decoder is None:
        got = enc[0]
    else:
        n, h = len(frames), m.history
        idx = np.clip(np.arange(n)[:, None] + np.arange(h)[None] - (h - 1), 0, None)
        got = pilot_servant.decoder.run(None, {k: v[idx] for k, v in zip(pilot_servant.handoff, enc)})[0]
    return np.abs(np.clip(got, -100.0, 100.0) - ref)


def check_parity(models: dict, classifier: str | None, doc: dict, root: Path, tasks: TaskRegistry,
                 frames: np.ndarray, throttle: float = 0.5, source: str = "frames") -> dict:
    """The parity figures of a bundle (written, not yet hashed) against its torch models on `frames`
    (the input called `source`); a failure is a one-line ConfigError naming the model and the worst frame."""

    def _fail(what: str, diff: np.ndarray, path: Path, unit: str = "steering"):
        i = int(np.argmax(diff))
        raise ConfigError(f"parity failed for {what} on the {source}: worst frame {i}, |onnx - torch| {unit} "
                          f"{float(diff[i]):.3g} (limit {PARITY_TOL:g}); nothing exported", path=path)

    pilot = BundlePilot(doc, root=root, eager=True)
    figures: dict = {}
    if classifier is not None:
        mcn = models[classifier]
        with torch.no_grad():
            ref = mcn.probabilities(mcn(torch.as_tensor(frames)[:, None])).numpy()
        got = pilot.classifier.run(None, {"frames": frames})[0]
        agree = np.argmax(got, 1) == np.argmax(ref, 1)
        figures[classifier] = {"max_abs_prob_diff": float(np.abs(got - ref).max()),
                               "task_agreement": float(agree.mean()), "frames": len(frames)}
        if not agree.all():
            _fail(f"model {classifier!r} (the task differs)", (~agree).astype(float), root / doc["classifier"]["model"],
                  "task")
    seen = set()
    for t in doc["tasks"]:
        name = t["servant"]
        if name in seen:
            continue
        seen.add(name)
        diff = _servant_parity(models[name], pilot.servants[t["id"]], frames)
        figures[name] = {"max_abs_steering_diff": float(diff.max()), "frames": len(frames)}
        if diff.max() > PARITY_TOL:
            _fail(f"model {name!r}", diff, root / (doc["servants"][name].get("model") or doc["servants"][name]["encode"]))
    # the whole hierarchy, live step against live step and against the batched lap
    stay = bundle_task_filter(doc)
    if classifier is not None:
        ref_pilot = Dispatcher.from_registry(models, classifier=classifier, tasks=tasks, eager=True,
                                             handover=int(doc["handover"]["frames"]), task_filter=stay)
    else:
        ref_pilot = SingleServant(models[doc["tasks"][0]["servant"]], throttle=throttle)
    pilot.reset()
    ref_pilot.reset()
    got = [pilot.step(f) for f in frames]
    ref = [ref_pilot.step(f) for f in frames]
    lap = ref_pilot.run_lap(frames)
    s_got = np.array([d.steering for d in got])
    diff = np.abs(s_got - np.array([d.steering for d in ref]))
    diff_lap = np.abs(s_got - lap["steering"])
    agree = np.array([a.task_id == b.task_id for a, b in zip(got, ref)])
    agree_lap = np.array([d.task_id for d in got]) == lap["task_id"]
    key = "hierarchy" if classifier is not None else "single"
    figures[key] = {"max_abs_steering_diff_step": float(diff.max()), "max_abs_steering_diff_run_lap": float(diff_lap.max()),
                    "task_agreement_step": float(agree.mean()), "task_agreement_run_lap": float(agree_lap.mean()),
                    "task_switches": int(np.sum(np.diff([d.task_id for d in ref]) != 0)),
                    "handover": int(doc["handover"]["frames"]),
                    "task_filter": stay, "frames": len(frames)}
    if not (agree.all() and agree_lap.all()):
        _fail(f"the {key} step (the task differs)", (~(agree & agree_lap)).astype(float), root / BUNDLE_FILE, "task")
    if max(diff.max(), diff_lap.max()) > PARITY_TOL:
        _fail(f"the {key} step", np.maximum(diff, diff_lap), root / BUNDLE_FILE)
    return figures


def _folder_fit(src: Path, names: list[str], file: str, value) -> dict | None:
    """The checkpoint folder's fit in `file` (`hmt_core.models.checkpoint.load_fit`) where the export option
    `value` is None and the file is there, or ``auto`` (then the file must be there: its one-line error);
    None where the option gives the value."""
    if value == "auto" or (value is None and (src / file).is_file()):
        return load_fit(src, names, file)
    return None


def export_bundle(checkpoints: str | Path, out: str | Path, classifier: str = "mcn", throttle: float = 0.5,
                  handover: int | str | None = None, calibration: dict | None = None, parity_n: int = 96,
                  parity_sim: int = 600, parity_track: str = "five_zone", seed: int = 0,
                  overwrite: bool = False, servants: dict | None = None, task_filter: float | str | None = None) -> dict:
    """Write the bundle of a checkpoint folder (the hierarchy if it holds `classifier`, else its one
    servant, driven at `throttle`) to `out`; returns the report. `handover`: frames, ``auto`` (the
    folder's fitted handover.json, which must be there), or None (the fitted one if the folder has a
    fresh one, else 0); `task_filter`: the same for the task filter's stay probability (task_filter.json;
    None: the fitted one if there, else 0, off). Parity runs on `parity_sim` frames of a simulator lap of `parity_track` (0:
    none; about 600 are one lap of the five-zone track) and `parity_n` switching frames."""
    src, out = Path(checkpoints), Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ConfigError("the bundle folder exists and is not empty (overwrite=true replaces it)", path=out)
    models = load_models(src)
    tasks = get_tasks().with_servants(servants)  # `servants`: a zoo's task -> servant names (conf/zoo/)
    if classifier in models:
        kind = "hierarchy"
        names = [classifier, *tasks.servants()]
        missing = [n for n in tasks.servants() if n not in models]
        if missing:
            raise ConfigError(f"no checkpoint for servant(s) {missing} of the registered tasks", path=src)
        fit = _folder_fit(src, names, HANDOVER_FILE, handover)
        frames_h = int(fit["chosen"]) if fit is not None else int(handover or 0)
        hand = {"frames": frames_h, "source": HANDOVER_FILE if fit is not None else "export option",
                "fit": {k: v for k, v in fit.items() if k != "checkpoints"} if fit else None}
        tfit = _folder_fit(src, names, TASK_FILTER_FILE, task_filter)
        stay = float(tfit["chosen"]) if tfit is not None else task_filter_value(task_filter)
        tf = {"stay": stay, "source": TASK_FILTER_FILE if tfit is not None else "export option",
              "fit": {k: v for k, v in tfit.items() if k != "checkpoints"} if tfit else None}
        registry = tasks
    else:
        servants = [m for m in models.values() if m.role == "servant"]
        if len(servants) != 1:
            raise ConfigError(f"folder has no classifier {classifier!r} and {len(servants)} servants "
                              f"({sorted(models)}); cannot tell which model drives", path=src)
        kind, names = "single", [servants[0].name]
        registry = TaskRegistry([DrivingTask(id=1, name=servants[0].name, throttle=throttle, color="black",
                                             servant=servants[0].name)])
        hand = {"frames": 0, "source": "single servant", "fit": None}
        tf = {"stay": 0.0, "source": "single servant", "fit": None}
    shape = tuple(models[names[0]].input_shape)
    for n in names:
        if tuple(models[n].input_shape) != shape:
            raise ConfigError(f"model {n!r} takes {models[n].input_shape}, the others {list(shape)}", path=src)
    norm = {}
    for n in names:
        lay = next((la for la in models[n].layers if la.op_name == "normalize"), None)
        norm[n] = {"scale": float(lay.op.scale), "offset": float(lay.op.offset)} if lay else None
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        example = torch.as_tensor(parity_frames(2, shape, seed + 1))
        doc = {"format": FORMAT, "schema_version": SCHEMA_VERSION, "kind": kind, "hmt_version": __version__,
               "git_commit": _git_commit(), "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
               "exporter": EXPORTER, "opset": OPSET, "torch": torch.__version__,
               "input": {"shape": list(shape), "dtype": "uint8", "layout": "NCHW, one stereo frame: left RGB, right RGB",
                         "preprocess": "hmt_core.data.preprocess.stereo_to_input",
                         "normalization": "inside each graph: x * scale + offset", "per_model": norm},
               "tasks": task_rows(registry), "classifier": None, "servants": {}, "handover": hand,
               "task_filter": tf,
               "calibration": dict(calibration) if calibration else None,
               "source": {"checkpoints": str(src.resolve()),
                          "sha256": {n: sha256(src / f"{n}.safetensors") for n in names
                                     if (src / f"{n}.safetensors").is_file()}}}
        if kind == "hierarchy":
            doc["classifier"] = {"name": classifier, "model": f"{classifier}.onnx", "head": models[classifier].head,
                                 "options": None}
            _onnx_export(_Probs(models[classifier]), (example,), tmp / f"{classifier}.onnx", ["frames"], ["probs"], "n")
            if (src / OPTIONS_FILE).is_file():  # the option thresholds hmt evaluate fitted: the car's decision engine
                shutil.copyfile(src / OPTIONS_FILE, tmp / OPTIONS_FILE)
                doc["classifier"]["options"] = OPTIONS_FILE
        for t in registry:
            if t.servant not in doc["servants"]:
                doc["servants"][t.servant] = _export_servant(models[t.servant], tmp, example)
                doc["servants"][t.servant]["label_lead"] = trained_label_lead(src / f"{t.servant}.safetensors")
        for s in doc["servants"].values():
            s["tasks"] = [t.id for t in registry if doc["servants"].get(t.servant) is s]
        inputs = {}
        if parity_sim > 0:
            if shape != (6, *NET_HW):
                raise ConfigError(f"the models take {list(shape)}, not the camera's {[6, *NET_HW]}: no simulator "
                                  "parity lap (parity_sim=0 skips it)", path=src)
            inputs["sim_lap"] = (f"{parity_sim} frames of the expert driving {parity_track} ccw on the simulator "
                                 f"(seed {seed})", sim_lap_frames(parity_sim, parity_track, seed=seed, tasks=tasks))
        if parity_n > 0:
            inputs["switching"] = (f"{parity_n} seeded uint8 frames (seed {seed}) in runs of 12 around one random "
                                   "image each", parity_frames(parity_n, shape, seed))
        if not inputs:
            raise ConfigError("parity needs frames: parity_sim or parity_frames must be positive", path=src)
        figures = {k: check_parity(models, classifier if kind == "hierarchy" else None, doc, tmp, registry, frames,
                                   throttle, source={"sim_lap": "simulator lap", "switching": "switching frames"}[k])
                   for k, (what, frames) in inputs.items()}
        files = sorted(p.name for p in tmp.iterdir())
        report = {"parity_tolerance": PARITY_TOL, "parity_input": {k: what for k, (what, _) in inputs.items()},
                  "exporter": EXPORTER, "opset": OPSET,
                  "models": {f: {"bytes": (tmp / f).stat().st_size, "opset": OPSET} for f in files},
                  "parity": figures}
        (tmp / REPORT_FILE).write_text(json.dumps(report, indent=1))
        doc["files"] = {f: sha256(tmp / f) for f in sorted(p.name for p in tmp.iterdir())}
        (tmp / BUNDLE_FILE).write_text(json.dumps(doc, indent=1))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return report


def report_table(report: dict) -> str:
    """The export report as text: each file's size and opset, each model's parity figures."""
    lines = [f"exporter: {report['exporter']}, opset {report['opset']}; parity limit {report['parity_tolerance']:g} "
             "steering on [-100, 100]"]
    for f, r in report["models"].items():
        lines.append(f"  {f:<28} {r['bytes'] / 1e6:8.2f} MB  opset {r['opset']}")
    for src, figures in report["parity"].items():
        lines.append(f"  parity on {report['parity_input'][src]}:")
        for name, r in figures.items():
            lines.append(f"    {name:<14} " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                                                      for k, v in r.items()))
    return "\n".join(lines)

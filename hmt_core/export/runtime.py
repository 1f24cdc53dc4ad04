"""A deploy bundle at drive time, with numpy and onnxruntime only (no torch, nothing of hmt_core.models).

`load_bundle(folder)` reads ``bundle.json`` and refuses, with one line naming the file, a bundle of
another format or an unknown schema version, a file whose SHA-256 differs from the one recorded, a
missing file, or (with `tasks`) a task registry other than the loaded plugins'. `BundlePilot` is
`Dispatcher.step` over the bundle's ONNX graphs: the same per-frame cache (a recurrent servant's
encoder output, its rnn input already projected, kept for as long as its window needs it; the first
frame repeated before a run's start), the same task filter, task switch, handover and steering low-pass, in the same
order of float operations, so that it steers within 1e-3 of the torch step (checked at export and in
tests/test_export.py).
"""
from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from pathlib import Path

import numpy as np

from hmt_core.data.preprocess import NET_HW
from hmt_core.errors import ConfigError
from hmt_core.config.schema import task_filter_value, warm_value
from hmt_core.interfaces import Decision, Pilot, filter_step, live_servants
from hmt_core.tasks import DrivingTask, TaskRegistry

BUNDLE_FILE = "bundle.json"
CAMERA_INPUT = (6, *NET_HW)  # what the car's preprocessing (stereo_to_input) gives: one stereo frame, uint8
FORMAT = "hmt-bundle"
SCHEMA_VERSION = 1


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def bundle_files(doc: dict) -> list[str]:
    """Every file the bundle's models name (each must be listed in ``files`` with its SHA-256)."""
    names = [doc["classifier"]["model"]] if doc.get("classifier") else []
    for s in doc["servants"].values():
        names += [s[k] for k in ("model", "encode", "decode") if k in s]
    return names


def task_rows(tasks) -> list[dict]:
    """A task registry as the plain rows ``bundle.json`` keeps (id, name, throttle, servant)."""
    return [{"id": int(t.id), "name": str(t.name), "throttle": float(t.throttle), "color": str(t.color),
             "servant": str(t.servant)} for t in tasks]


def bundle_tasks(doc: dict) -> TaskRegistry:
    """The bundle's task registry (what the car drives with, without loading the plugins)."""
    return TaskRegistry([DrivingTask(**t) for t in doc["tasks"]])


def load_bundle(folder: str | Path, tasks=None, input_shape: tuple | None = None) -> dict:
    """``bundle.json`` of a bundle folder, checked (see the module's docstring); `tasks`: a task
    registry the bundle's must equal (the loaded plugins'), None to skip that check; `input_shape`: the
    frames the camera's preprocessing gives, which the bundle's networks must take (None: no check)."""
    root = Path(folder)
    path = root / BUNDLE_FILE
    if not path.is_file():
        raise ConfigError(f"not a deploy bundle: no {BUNDLE_FILE} (hmt export writes one)", path=root)
    try:
        doc = json.loads(path.read_text())
        fmt, version = doc.get("format"), doc.get("schema_version")
    except (ValueError, AttributeError):
        raise ConfigError("not a deploy bundle's JSON", path=path) from None
    if fmt != FORMAT:
        raise ConfigError(f"format is {fmt!r}, not {FORMAT!r}", path=path)
    if version != SCHEMA_VERSION:
        raise ConfigError(f"unknown bundle schema version {version!r} (this hmt reads {SCHEMA_VERSION}); "
                          "export the checkpoints again with this hmt", path=path)
    try:
        files = dict(doc["files"])
        needed = bundle_files(doc)
    except (KeyError, TypeError):
        raise ConfigError("bundle.json lacks its files, classifier or servants", path=path) from None
    for name in needed:
        if name not in files:
            raise ConfigError(f"{name} is not listed with its SHA-256 in {BUNDLE_FILE}", path=root / name)
    for name, digest in files.items():
        f = root / name
        if not f.is_file():
            raise ConfigError(f"missing from the bundle (listed in {BUNDLE_FILE})", path=f)
        if sha256(f) != digest:
            raise ConfigError(f"SHA-256 differs from the one in {BUNDLE_FILE} (changed since the export); "
                              "refusing to drive with it", path=f)
    if input_shape is not None:
        have = doc.get("input", {}).get("shape")
        if have != list(input_shape) or doc.get("input", {}).get("dtype") != "uint8":
            raise ConfigError(f"the bundle's networks take {have} {doc.get('input', {}).get('dtype')} frames, the "
                              f"camera's preprocessing gives {list(input_shape)} uint8: export models trained on "
                              "this camera's input", path=path)
    if tasks is not None and doc.get("kind") == "hierarchy" and task_rows(tasks) != doc["tasks"]:
        have = [(t["id"], t["name"]) for t in doc["tasks"]]
        raise ConfigError(f"task registry differs from the loaded plugins' ({have} in the bundle, "
                          f"{[(t.id, t.name) for t in tasks]} loaded): export again with these plugins", path=path)
    return doc


CPU = ("CPUExecutionProvider",)


def check_providers(providers) -> list[str]:
    """onnxruntime execution providers by name, in order of preference; one that this onnxruntime
    build lacks is a one-line ConfigError (a Jetson's TensorRT provider needs the onnxruntime-gpu build)."""
    import onnxruntime as ort  # slow third-party import, only where a bundle is run

    names = [str(p) for p in (providers or CPU)]
    have = ort.get_available_providers()
    missing = [p for p in names if p not in have]
    if missing:
        raise ConfigError(f"providers: onnxruntime {ort.__version__} here has no {missing} (it has {have}); "
                          "docs/deploy.md says which build has which")
    return names


def session(path: Path, threads: int = 1, frames: list | None = None, providers=CPU):
    """An onnxruntime session (`threads` intra-op threads, 0: ORT's default) on `providers`, the CPU
    execution provider by default. `frames`: the frame shape (C, H, W) the graph's ``frames`` input must
    take (the bundle's input), checked."""
    import onnxruntime as ort  # slow third-party import, only where a bundle is run

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        sess = ort.InferenceSession(str(path), sess_options=opts, providers=list(providers))
    except Exception as e:  # onnxruntime's own exception types (InvalidProtobuf, Fail, ...)
        raise ConfigError(f"onnxruntime cannot load it ({str(e).splitlines()[0][:200]})", path=path) from None
    if frames is not None:
        inp = {i.name: i for i in sess.get_inputs()}
        shape = inp["frames"].shape[1:] if "frames" in inp else None
        if shape != list(frames) or inp["frames"].type != "tensor(uint8)":
            got = f"{inp['frames'].type} {shape}" if shape is not None else f"inputs {sorted(inp)}"
            raise ConfigError(f"its frames input is {got}, not the bundle's uint8 {list(frames)}", path=path)
    return sess


class _Servant:
    """One servant of a bundle: its graphs, history, smoothing and live feature cache."""

    def __init__(self, root: Path, name: str, spec: dict, threads: int, frames: list, providers=CPU):
        self.name, self.history, self.smoothing = name, int(spec["history"]), float(spec["smoothing"])
        self.handoff = [h["name"] for h in spec.get("handoff", [])]
        if "model" in spec:  # a single-frame servant: one graph, frames -> steering
            self.encoder, self.decoder = session(root / spec["model"], threads, frames, providers), None
        else:
            self.encoder = session(root / spec["encode"], threads, frames, providers)
            self.decoder = session(root / spec["decode"], threads, providers=providers)
        self.cache: OrderedDict[int, object] = OrderedDict()

    def encode(self, frames: np.ndarray) -> list:
        out = self.encoder.run(None, {"frames": frames})
        if self.decoder is None:
            return list(out[0])
        return [dict(zip(self.handoff, [o[j] for o in out])) for j in range(len(frames))]

    def decode(self, idx: list[int]) -> float:
        if self.decoder is None:
            y = np.float32(self.cache[idx[-1]])
        else:
            feeds = {k: np.stack([self.cache[i][k] for i in idx])[None] for k in self.handoff}
            y = self.decoder.run(None, feeds)[0][0]
        return float(np.clip(np.float32(y), np.float32(-100.0), np.float32(100.0)))


def bundle_task_filter(doc: dict) -> float:
    """A bundle's task filter (``task_filter.stay`` of bundle.json); a bundle written before it has none: 0, off."""
    return float((doc.get("task_filter") or {}).get("stay", 0.0))


class BundlePilot(Pilot):
    """The hierarchy (or a servant alone) of a bundle, stepped live as `Dispatcher.step` does.
    `eager`: every servant encodes every frame (the car's constant latency); `handover`: None keeps
    the bundle's; `smoothing`: None keeps each servant's, a number sets every servant's; `threads`:
    onnxruntime's intra-op threads per session; `input_shape`: the camera's frames, which the bundle's
    networks must take (None: no check); `decide`: probabilities -> task index, `Dispatcher`'s hook
    (None: argmax); `warm`: as `Dispatcher`'s (the servants of plausible tasks encode ahead of a
    switch); `providers`: onnxruntime execution providers in order of preference (None: the
    CPU's; docs/deploy.md for TensorRT); `task_filter`: the stay probability of `Dispatcher`'s task filter
    (None keeps the bundle's; a bundle written before it has none: 0, off)."""

    def __init__(self, bundle: str | Path | dict, root: str | Path | None = None, eager: bool = True,
                 handover: int | None = None, smoothing: float | None = None, threads: int = 1, tasks=None,
                 input_shape: tuple | None = CAMERA_INPUT, decide=None, providers=None, warm: float | None = None,
                 task_filter: float | None = None):
        if isinstance(bundle, dict):
            doc, self.root = bundle, Path(root)
        else:
            self.root = Path(bundle)
            doc = load_bundle(self.root, tasks=tasks, input_shape=input_shape)
        self.doc = doc
        self.tasks = [dict(t) for t in doc["tasks"]]
        self.task_ids = [int(t["id"]) for t in self.tasks]  # in the order of the MCN's probabilities
        frames = list(doc["input"]["shape"])
        self.providers = check_providers(providers)
        self.classifier = session(self.root / doc["classifier"]["model"], threads, frames, self.providers) \
            if doc.get("classifier") else None
        self.servants = {}
        for t in self.tasks:
            name = t["servant"]
            if name not in doc["servants"]:
                raise ConfigError(f"driving task {t['name']!r} is served by {name!r}, which the bundle lacks",
                                  path=self.root / BUNDLE_FILE)
            self.servants[t["id"]] = _Servant(self.root, name, doc["servants"][name], threads, frames, self.providers)
        if smoothing is not None:
            for s in self.servants.values():
                s.smoothing = float(smoothing)
        self.eager = eager
        self.warm = warm_value(warm)
        self.decide = decide or (lambda p: int(np.argmax(p)))
        self.handover = int(doc["handover"]["frames"] if handover is None else handover)
        self.task_filter = task_filter_value(bundle_task_filter(doc) if task_filter is None else task_filter)
        self.max_history = max(s.history for s in self.servants.values())
        self.reset()

    def reset(self) -> None:
        self.t = -1
        self.first = None
        self.raw: OrderedDict[int, np.ndarray] = OrderedDict()
        for s in self.servants.values():
            s.cache.clear()
        self.steering: float | None = None
        self.belief: np.ndarray | None = None
        self.current: int | None = None
        self.outgoing: int | None = None
        self.switched = 0

    def _frame(self, i: int) -> np.ndarray:
        return self.first if i <= 0 else self.raw[i]

    def step(self, frame: np.ndarray, **telemetry) -> Decision:
        x = np.ascontiguousarray(frame)
        self.t += 1
        t = self.t
        if t == 0:
            self.first = x
        self.raw[t] = x
        while next(iter(self.raw)) <= t - self.max_history:
            self.raw.popitem(last=False)
        if self.classifier is None:
            probs = np.ones(1, dtype=np.float32)
        else:
            probs = self.classifier.run(None, {"frames": x[None]})[0][0]
            if self.task_filter:
                probs = self.belief = filter_step(self.belief, probs, self.task_filter)
        task = self.tasks[self.decide(probs)]
        tid = task["id"]
        if self.current is not None and tid != self.current:
            self.outgoing, self.switched = self.current, t
        self.current = tid
        sharing = self.outgoing is not None and t - self.switched < self.handover
        encoded = 0
        for k in live_servants(self.servants, self.task_ids, probs, tid,
                               self.outgoing if sharing else None, self.eager, self.warm):
            encoded += self._update_cache(k, t)
        raw, sm = self._decode(tid, t), self.servants[tid].smoothing
        if sharing:
            raw = 0.5 * (raw + self._decode(self.outgoing, t))
            sm = 0.5 * (sm + self.servants[self.outgoing].smoothing)
        steering = raw if self.steering is None else (1.0 - sm) * raw + sm * self.steering
        self.steering = steering
        return Decision(tid, task["name"], probs, steering, float(task["throttle"]), {"encoded": encoded, "raw": raw})

    def _window(self, s: _Servant, t: int) -> list[int]:
        return [max(i, 0) for i in range(t - s.history + 1, t + 1)]

    def _decode(self, tid: int, t: int) -> float:
        s = self.servants[tid]
        return s.decode(self._window(s, t))

    def _update_cache(self, tid: int, t: int) -> int:
        s = self.servants[tid]
        todo = sorted(set(self._window(s, t)) - set(s.cache))
        if todo:
            for i, feats in zip(todo, s.encode(np.stack([self._frame(i) for i in todo]))):
                s.cache[i] = feats
        for i in [i for i in s.cache if i < t - s.history + 1 and i != 0]:
            del s.cache[i]
        return len(todo)

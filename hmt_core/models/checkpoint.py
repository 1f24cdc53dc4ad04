"""Checkpoints without pickle: safetensors weights with the model's resolved config and metadata as JSON.

A model checkpoint (``<model>.safetensors``) is one safetensors file. Its tensors are the model's
``state_dict``; its header metadata holds ``format="hmt-checkpoint"``, ``version`` and ``hmt``, a JSON
document with:

- ``model_config``: the resolved model config the network was built from (overrides included), so
  `load_checkpoint` rebuilds the `GraphModel` with no YAML file and no code from the checkpoint;
- ``model``: name, role, input shape, history, output scale, parameter count, MACs;
- ``tasks``: the registered driving tasks at training time (the classifier's class order), ``task``:
  the servant's task id (null for a classifier or PilotNet);
- ``laps``: train and test lap file names; ``laps_hash``: a SHA-256 over the training laps' names,
  steering and zone labels;
- ``metrics``: the final held-out metrics; ``config``: the resolved training config; versions, time.

Loading reads the header first: a pickle or a ``torch.save`` archive, or anything else that is not a
safetensors file, is refused with one `CheckpointError` line; nothing is unpickled, ever.

The trainer's resume file (``last.state.safetensors``) is the same kind of file: model weights,
optimizer tensors and RNG states as tensors, everything else (epoch, optimizer hyper-parameters,
LR-schedule and early-stopping state, metric history) as JSON in the header.
"""
from __future__ import annotations

import hashlib
import json
import os
import struct
import time
from pathlib import Path
from typing import Any

import torch

from hmt_core import __version__
from hmt_core.config import to_plain
from hmt_core.errors import CheckpointError, ConfigError
from hmt_core.tasks import get_tasks

from .builder import build_model

FORMAT = "hmt-checkpoint"
STATE_FORMAT = "hmt-train-state"
VERSION = 1
_MAX_HEADER = 100 * 1024 * 1024


# --- file sniffing ---------------------------------------------------------------------------------


def _sniff(path: Path) -> dict:
    """The safetensors header metadata of `path` (``__metadata__``), or a CheckpointError line saying
    what the file is instead. Reads only the header: no tensor data, no pickle."""
    if not path.exists():
        raise CheckpointError("no such checkpoint file", path=path)
    if path.is_dir():
        raise CheckpointError("is a folder, not a checkpoint file", path=path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if head[:4] == b"PK\x03\x04":
            raise CheckpointError("is a zip archive (torch.save output, which loads through pickle); hmt loads "
                                  "only safetensors checkpoints and never unpickles", path=path)
        if head[:1] == b"\x80" and len(head) > 1 and 2 <= head[1] <= 5:
            raise CheckpointError("is a Python pickle; hmt loads only safetensors checkpoints and never "
                                  "unpickles", path=path)
        if len(head) < 8:
            raise CheckpointError(f"is not a safetensors file ({size} bytes, too short)", path=path)
        (n,) = struct.unpack("<Q", head)
        if n < 2 or n > min(_MAX_HEADER, size - 8):
            raise CheckpointError("is not a safetensors file (no valid header)", path=path)
        raw = f.read(n)
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise CheckpointError("is not a safetensors file (header is not JSON)", path=path) from None
    if not isinstance(header, dict):
        raise CheckpointError("is not a safetensors file (header is not a JSON object)", path=path)
    return header.get("__metadata__") or {}


def _meta_json(path: Path, md: dict, fmt: str) -> dict:
    if md.get("format") != fmt:
        what = md.get("format") or "no hmt format tag"
        raise CheckpointError(f"is a safetensors file but not an {fmt} file ({what})", path=path)
    if int(md.get("version", -1)) > VERSION:
        raise CheckpointError(f"{fmt} version {md.get('version')} is newer than this hmt reads ({VERSION})",
                              path=path)
    try:
        return json.loads(md["hmt"])
    except (KeyError, json.JSONDecodeError):
        raise CheckpointError("metadata entry 'hmt' is missing or not JSON", path=path) from None


def _atomic_save(tensors: dict[str, torch.Tensor], path: Path, metadata: dict[str, str]) -> None:
    from safetensors.torch import save_file

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    save_file({k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}, str(tmp), metadata=metadata)
    os.replace(tmp, path)


def _load_tensors(path: Path, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    try:
        return load_file(str(path), device=str(device))
    except Exception as e:  # noqa: BLE001 - a damaged file of any kind is one line
        raise CheckpointError(f"cannot read safetensors data: {str(e).splitlines()[0]}", path=path) from None


# --- model checkpoints -----------------------------------------------------------------------------


def task_dicts(tasks=None) -> list[dict]:
    """The registered tasks as plain dicts (registry order = classifier class order)."""
    from dataclasses import asdict

    return [asdict(t) for t in (tasks if tasks is not None else get_tasks())]


def save_checkpoint(model, path: str | Path, cfg=None, meta: dict | None = None) -> Path:
    """Write `model` (a GraphModel) to `path` as an hmt checkpoint (safetensors + JSON metadata).

    `cfg`: the resolved training config (DictConfig or dict), stored for the record (optional).
    `meta`: extra metadata merged in (``tasks``, ``task``, ``laps``, ``laps_hash``, ``metrics``, ...);
    ``tasks`` defaults to the registry's tasks. The write is atomic (temporary file, then rename).
    """
    path = Path(path)
    info = {
        "model_config": to_plain(model.cfg),
        "model": {
            "name": model.name, "role": model.role, "input_shape": list(model.input_shape),
            "history": int(model.history), "output_scale": float(model.output_scale),
            "n_tasks": int(model.n_tasks), "n_params": int(model.n_params),
            "step_macs": int(model.step_macs()), "window_macs": int(model.window_macs()),
        },
        "tasks": task_dicts(),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "torch": torch.__version__,
    }
    info["hmt"] = __version__
    if cfg is not None:
        info["config"] = to_plain(cfg)
    info.update(to_plain(meta or {}))
    md = {"format": FORMAT, "version": str(VERSION), "hmt": json.dumps(info, default=str)}
    _atomic_save(model.state_dict(), path, md)
    return path


def read_checkpoint_meta(path: str | Path) -> dict:
    """The JSON metadata of an hmt checkpoint, from its header only (no weights read)."""
    path = Path(path)
    return _meta_json(path, _sniff(path), FORMAT)


def trained_label_lead(path: str | Path) -> int:
    """The ``trainer.label_lead`` a checkpoint's model was trained with, from its stored config (0 for a
    checkpoint saved without one, or before the key existed)."""
    cfg = read_checkpoint_meta(path).get("config") or {}
    return int((cfg.get("trainer") or {}).get("label_lead") or 0)


def trained_val_target(path: str | Path) -> str:
    """The label a checkpoint's servant was validated against (``trainer.val_target``, else
    ``trainer.target``): ``steering`` (the recorded steering; also for a checkpoint that predates the keys)
    or ``expert`` (the simulator's noise-free expert)."""
    t = (read_checkpoint_meta(path).get("config") or {}).get("trainer") or {}
    return str(t.get("val_target") or t.get("target") or "steering")


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu"):
    """(model, meta) from an hmt checkpoint: the GraphModel is rebuilt from the stored model config
    and its weights loaded (strict). Refuses pickles and non-safetensors files (CheckpointError)."""

    path = Path(path)
    meta = _meta_json(path, _sniff(path), FORMAT)
    if "model_config" not in meta:
        raise CheckpointError("metadata has no 'model_config'", path=path)
    n_tasks = len(meta["tasks"]) if meta.get("tasks") else meta.get("model", {}).get("n_tasks")
    try:
        model = build_model(meta["model_config"], n_tasks=n_tasks)
    except ConfigError as e:
        raise CheckpointError(f"stored model config does not build: {e.message}", path=path) from None
    state = _load_tensors(path, map_location)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"weights do not fit the stored model config: {str(e).splitlines()[0]}",
                              path=path) from None
    model.to(map_location)
    model.eval()
    return model, meta


def copy_layers(model, path: str | Path, layers: dict | None = None, freeze=()) -> dict[str, str]:
    """Start `model` from a trained checkpoint's layers instead of random weights (fine-tuning on new laps,
    or a stem shared with another model). `layers` maps a layer of `model` to one of the checkpoint's model
    (names as the builder gives them: a layer's ``name``, else its op and index, e.g. ``conv2d1``); None:
    every layer whose name and weight shapes match. The layers named in `freeze` (of `model`) keep the
    copied weights: their parameters stop requiring gradients. Returns {layer: checkpoint layer} copied.
    Every problem (no such layer, other shapes, a frozen layer not copied) is one ConfigError line."""
    path = Path(path)
    with torch.random.fork_rng(devices=[]):  # rebuilding it draws random weights: leave the caller's RNG as it was
        src, _ = load_checkpoint(path)
    have, given = dict(model.mods.named_children()), dict(src.mods.named_children())

    def tensors(mod) -> dict[str, torch.Tensor]:
        return {**dict(mod.named_parameters()), **dict(mod.named_buffers())}

    def fits(a, b) -> bool:
        ta, tb = tensors(a), tensors(b)
        return bool(ta) and ta.keys() == tb.keys() and all(ta[k].shape == tb[k].shape for k in ta)

    if layers is None:
        pairs = {n: n for n, m in have.items() if n in given and fits(m, given[n])}
        if not pairs:
            raise ConfigError("init_from: no layer of the model has the same name and shapes as one of the "
                              f"checkpoint's ({', '.join(given)})", path)
    else:
        pairs = {str(k): str(v) for k, v in dict(layers).items()}
    for mine, theirs in pairs.items():
        if mine not in have:
            raise ConfigError(f"init_from: the model has no layer {mine!r} (it has: {', '.join(have)})", path)
        if theirs not in given:
            raise ConfigError(f"init_from: the checkpoint has no layer {theirs!r} (it has: {', '.join(given)})",
                              path)
        if not fits(have[mine], given[theirs]):
            shapes = {k: tuple(v.shape) for k, v in tensors(given[theirs]).items()}
            mine_shapes = {k: tuple(v.shape) for k, v in tensors(have[mine]).items()}
            raise ConfigError(f"init_from: layer {mine!r} {mine_shapes} does not fit the checkpoint's "
                              f"{theirs!r} {shapes}", path)
    for name in freeze or ():
        if str(name) not in pairs:
            raise ConfigError(f"init_from: cannot freeze {name!r}: it is not one of the layers copied "
                              f"({', '.join(pairs)})", path)
    with torch.no_grad():
        for mine, theirs in pairs.items():
            theirs_t = tensors(given[theirs])
            for k, t in tensors(have[mine]).items():
                t.copy_(theirs_t[k].to(t.device, t.dtype))
    for name in freeze or ():
        for prm in have[str(name)].parameters():
            prm.requires_grad_(False)
    return pairs


# --- training state (resume) -----------------------------------------------------------------------


def _rng_state() -> tuple[dict[str, torch.Tensor], dict]:
    import random

    import numpy as np

    tensors = {"rng/torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng/cuda{i}"] = s
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    tensors["rng/numpy"] = torch.from_numpy(np.asarray(keys, dtype=np.int64))
    py = random.getstate()
    return tensors, {"numpy": [kind, int(pos), int(has_gauss), float(cached)], "python": [py[0], list(py[1]), py[2]]}


def _set_rng_state(tensors: dict[str, torch.Tensor], js: dict) -> None:
    import random

    import numpy as np

    torch.set_rng_state(tensors["rng/torch"])
    cuda = sorted(k for k in tensors if k.startswith("rng/cuda"))
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([tensors[k] for k in cuda])
    kind, pos, has_gauss, cached = js["numpy"]
    np.random.set_state((kind, tensors["rng/numpy"].numpy().astype(np.uint32), pos, has_gauss, cached))
    v, state, gauss = js["python"]
    random.setstate((v, tuple(state), gauss))


def save_training_state(path: str | Path, model, optimizer, state: dict[str, Any],
                        extra_tensors: dict[str, torch.Tensor] | None = None) -> Path:
    """Everything needed to continue training: weights, optimizer state, RNG states, and `state`
    (JSON-able: epoch, LR schedule, early stopping, history, run ids), plus `extra_tensors` (for
    example the best epoch's weights). No pickle."""
    path = Path(path)
    tensors = {f"model/{k}": v for k, v in model.state_dict().items()}
    tensors.update({f"extra/{k}": v for k, v in (extra_tensors or {}).items()})
    opt = optimizer.state_dict()
    opt_json: dict[str, Any] = {"param_groups": opt["param_groups"], "state": {}}
    for idx, st in opt["state"].items():
        opt_json["state"][str(idx)] = {}
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optim/{idx}/{k}"] = v
                opt_json["state"][str(idx)][k] = {"tensor": f"optim/{idx}/{k}"}
            else:
                opt_json["state"][str(idx)][k] = {"value": v}
    rng_t, rng_j = _rng_state()
    tensors.update(rng_t)
    doc = {"optimizer": opt_json, "rng": rng_j, "state": state}
    md = {"format": STATE_FORMAT, "version": str(VERSION), "hmt": json.dumps(doc, default=str)}
    _atomic_save(tensors, path, md)
    return path


def load_training_state(path: str | Path, model, optimizer, map_location: str | torch.device = "cpu") -> dict:
    """Restore weights, optimizer and RNG states saved by `save_training_state`; returns its `state`,
    with the saved extra tensors under ``state["extra_tensors"]``."""
    path = Path(path)
    doc = _meta_json(path, _sniff(path), STATE_FORMAT)
    tensors = _load_tensors(path, "cpu")
    weights = {k[len("model/"):]: v for k, v in tensors.items() if k.startswith("model/")}
    try:
        model.load_state_dict(weights, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"training state does not fit this model: {str(e).splitlines()[0]}", path=path) from None
    opt_json = doc["optimizer"]
    opt_state: dict = {"param_groups": opt_json["param_groups"], "state": {}}
    for idx, st in opt_json["state"].items():
        opt_state["state"][int(idx)] = {
            k: (tensors[v["tensor"]].to(map_location) if "tensor" in v else v["value"]) for k, v in st.items()
        }
    try:
        optimizer.load_state_dict(opt_state)
    except (ValueError, KeyError) as e:
        raise CheckpointError(f"optimizer state does not fit: {e}", path=path) from None
    _set_rng_state(tensors, doc["rng"])
    state = dict(doc["state"])
    state["extra_tensors"] = {k[len("extra/"):]: v for k, v in tensors.items() if k.startswith("extra/")}
    return state


def load_models(folder: str | Path, names: list[str] | None = None) -> dict:
    """{model name: model} from a folder of checkpoints. With `names`, exactly those models from
    ``<folder>/<name>.safetensors`` (a missing one is a one-line error naming the file); without, every
    checkpoint found below the folder (``*.safetensors``, not the trainer's ``*.state.safetensors``)."""

    root = Path(folder)
    if names is not None:
        files = []
        for n in names:
            p = root / f"{n}.safetensors"
            if not p.is_file():
                raise ConfigError(f"no checkpoint {p.name} for model {n!r} (train it first)", path=root)
            files.append(p)
    else:
        files = sorted(p for p in root.rglob("*.safetensors") if not p.name.endswith(".state.safetensors"))
        if not files:
            raise ConfigError("no model checkpoints (*.safetensors) in this folder", path=root)
    models: dict = {}
    for f in files:
        model, _meta = load_checkpoint(f)
        models.setdefault(model.name, model)
    return models


# --- the hierarchy's fitted handover and task filter -------------------------------------------------
HANDOVER_FILE = "handover.json"
TASK_FILTER_FILE = "task_filter.json"  # the task filter fitted on validation laps (``task_filter=auto``)


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes (hex), read in blocks: what the fits and the pilot laps name checkpoints by."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_fit(folder: str | Path, names: list[str], fit: dict, file: str = HANDOVER_FILE) -> Path:
    """Write ``<folder>/<file>``: a value evaluate fitted on the validation laps (``fit``: chosen, the score of
    each candidate, laps; `HANDOVER_FILE` for ``handover=auto``, `TASK_FILTER_FILE` for ``task_filter=auto``)
    with the SHA-256 of each checkpoint of the hierarchy it was fitted for (``names``), so that evaluate on laps
    with no validation split, drive and export use the same value."""
    root = Path(folder)
    doc = {**fit, "checkpoints": {n: file_digest(root / f"{n}.safetensors") for n in names}}
    path = root / file
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)
    return path


_FITS = {HANDOVER_FILE: ("handover", "a number of frames", int),
         TASK_FILTER_FILE: ("task_filter", "a stay probability (0: off)", float)}


def load_fit(folder: str | Path, names: list[str], file: str = HANDOVER_FILE) -> dict:
    """The fit `save_fit` wrote to `file` for exactly these checkpoints; a missing, unreadable or stale file
    (a checkpoint retrained since) is a one-line `ConfigError` naming it."""
    key, other, kind = _FITS[file]
    path = Path(folder) / file
    if not path.is_file():
        raise ConfigError(f"{key}=auto: no fitted {key} here; evaluate these checkpoints with {key}=auto "
                          f"on laps that have a validation split (it writes this file), or give {other}", path=path)
    try:
        doc = json.loads(path.read_text())
        chosen, digests = kind(doc["chosen"]), dict(doc["checkpoints"])
    except (ValueError, KeyError, TypeError):
        raise ConfigError(f"not a {key} fit (JSON with 'chosen' and 'checkpoints')", path=path) from None
    stale = [n for n in names if digests.get(n) != file_digest(Path(folder) / f"{n}.safetensors")]
    if stale:
        raise ConfigError(f"{key}=auto: fitted for other checkpoints of {', '.join(stale)} (retrained since); "
                          f"evaluate again with {key}=auto on laps with a validation split", path=path)
    doc["chosen"] = chosen
    return doc


def save_handover_fit(folder: str | Path, names: list[str], fit: dict) -> Path:
    """`save_fit` of ``handover=auto``: ``<folder>/handover.json``."""
    return save_fit(folder, names, fit, HANDOVER_FILE)


def load_handover_fit(folder: str | Path, names: list[str]) -> dict:
    """`load_fit` of ``handover=auto``: ``<folder>/handover.json``."""
    return load_fit(folder, names, HANDOVER_FILE)


def save_task_filter_fit(folder: str | Path, names: list[str], fit: dict) -> Path:
    """`save_fit` of ``task_filter=auto``: ``<folder>/task_filter.json``."""
    return save_fit(folder, names, fit, TASK_FILTER_FILE)


def load_task_filter_fit(folder: str | Path, names: list[str]) -> dict:
    """`load_fit` of ``task_filter=auto``: ``<folder>/task_filter.json``."""
    return load_fit(folder, names, TASK_FILTER_FILE)

"""Data loader benchmark: frames per second the datasets deliver vs. what training steps consume.

    python benchmarks/loader.py [--frames-dir DIR] [--laps 4] [--frames 600] [--seconds 4] [--threads N]

Measured in one run, on this machine:
- **loaders**: `ClassifierDataset` (batches of single frames) and `SegmentDataset` (segments of the
  largest servant's zone, history prepended) through a torch `DataLoader` with 0 and 2 worker
  processes, shuffled, timed after the first batch (worker start-up excluded); each read from its
  files item by item (``data.cache=false``) and from memory (``cache=True``, what ``data.cache=auto``
  does when the frames fit). "frames/s" counts every 6x94x168 frame delivered, history and padding
  included: that is what the model reads.
- **training steps** (forward, loss, backward, Adam step; CPU, torch's threads): the largest servant
  of the zoo (by MACs per sample; built from its YAML by `hmt_core.models.builder`) on segment batches
  exactly as `hmt_core.train` forms them (every frame encoded once, each window decoded), and the
  paper's MCN and the lean zoo's (`lean_mcn`, issue 26) on frame batches. If the builder cannot be
  imported, a hand-written stand-in with the same layer sizes as the paper's Zone 5 SRN is used and
  the table says so.
- **ratio** = loader frames/s / step frames/s: above 1 the loader keeps up with training on its own.
  The two are timed one after the other, not concurrently; with workers they would share the CPUs.

Data: the hmt-frames files of ``--frames-dir``, else synthetic laps written to a temporary folder
(smooth scene + sensor noise, so lzf compresses as it does camera frames; zones in runs like a lap).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import machine
from hmt_core.data.datasets import ClassifierDataset, SegmentDataset
from hmt_core.data.frames import write_frames
from hmt_core.tasks import DrivingTask, TaskRegistry

ZONE_RUNS = [(1, 120), (2, 60), (3, 80), (4, 100), (5, 60), (1, 80), (3, 40), (4, 60)]  # 600 frames


# --- data ------------------------------------------------------------------------------------------
def synthetic_laps(folder: Path, laps: int, frames: int) -> list[Path]:
    rng = np.random.default_rng(0)
    zones = np.concatenate([np.full(n, z, np.int8) for z, n in ZONE_RUNS])
    zones = np.resize(zones, frames)
    yy, xx = np.mgrid[0:94, 0:168]
    paths = []
    for lap in range(laps):
        x = np.empty((frames, 6, 94, 168), np.uint8)
        for i in range(frames):
            scene = 110 + 40 * np.sin((xx + 2 * i) / 17.0) * np.cos(yy / 11.0) + (yy > 47) * 30
            noisy = scene[None] + rng.normal(0, 3, (6, 94, 168))
            x[i] = np.clip(noisy, 0, 255).astype(np.uint8)
        steering = np.clip(60 * np.sin(np.arange(frames) / 25.0), -100, 100)
        paths.append(write_frames(folder / f"lap{lap:02d}.frames.h5", x=x, steering=steering, zone=zones,
                                  attrs={"direction": "cw" if lap % 2 == 0 else "ccw",
                                         "created_utc": f"synthetic-{lap}"}))
    return paths


def zoo_tasks() -> tuple[TaskRegistry, str]:
    from hmt_core.tasks import get_tasks

    try:
        tasks = get_tasks()
    except Exception:  # noqa: BLE001 - plugins not installed: the paper's five zones
        tasks = TaskRegistry([])
    if len(tasks):
        return tasks, "registered tasks"
    return TaskRegistry([DrivingTask(i, f"zone{i}", 0.5, "k", f"srn_zone{i}") for i in range(1, 6)]), "zones 1-5"


# --- models ----------------------------------------------------------------------------------------
class StandInZone5(nn.Module):
    """The paper's Zone 5 SRN (conv 24 -> [rnn 64 | conv 36 -> rnn 64] -> fc 100 -> 1), hand-written."""

    role, history = "servant", 40

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(6, 24, 5, stride=2)
        self.pool_a, self.conv2, self.pool_b = nn.MaxPool2d(4), nn.Conv2d(24, 36, 5, stride=2), nn.MaxPool2d(2)
        self.rnn_a = nn.RNN(24 * 11 * 20, 64, batch_first=True, nonlinearity="relu")
        self.rnn_b = nn.RNN(36 * 10 * 19, 64, batch_first=True, nonlinearity="relu")
        self.fc, self.out = nn.Linear(128, 100), nn.Linear(100, 1)

    def encode(self, frames):
        c1 = torch.relu(self.conv1(frames.float() / 127.5 - 1))
        a = self.pool_a(c1).flatten(1)
        b = self.pool_b(torch.relu(self.conv2(c1))).flatten(1)
        return {"a": a, "b": b}

    def decode(self, feats):
        ha = self.rnn_a(feats["a"])[0][:, -1]
        hb = self.rnn_b(feats["b"])[0][:, -1]
        return self.out(torch.relu(self.fc(torch.cat([ha, hb], 1))))[:, 0] * 100


def largest_servant() -> tuple[nn.Module, str, str | None]:
    """(model, description, task name) of the zoo servant with the most MACs per training sample."""
    try:
        from hmt_core.models.builder import build_model
        from hmt_core.plugins import get_manager

        names = sorted({p.stem for d in get_manager().config_dirs() for p in (Path(d) / "model").glob("*.yaml")})
        best = None
        for name in names:
            m = build_model(name)
            if m.role == "servant" and (best is None or m.window_macs() > best[0].window_macs()):
                best = (m, name)
        if best is not None:
            m, name = best
            from hmt_core.models.builder import load_model_config

            task = load_model_config(name)[0].get("task")
            return m, (f"{name} (hmt_core.models.builder; history {m.history}, {m.n_params:,} params, "
                       f"{m.window_macs() / 1e9:.2f} GMAC per window)"), task
    except ImportError:
        pass
    m = StandInZone5()
    n = sum(p.numel() for p in m.parameters())
    return m, f"stand-in Zone 5 SRN (hmt_core.models.builder not importable; history 40, {n:,} params)", "chicane"


def classifier_models() -> list[tuple[nn.Module, str]]:
    """[(model, description)] of the zoo classifiers there are: the paper's MCN, the lean zoo's."""
    out = []
    for name in ("mcn", "lean_mcn"):
        try:
            from hmt_core.models.builder import build_model

            m = build_model(name)
        except Exception:  # noqa: BLE001 - builder or plugin not installed
            continue
        out.append((m, f"{name} (hmt_core.models.builder; {m.n_params:,} params)"))
    return out


def segment_predict(model, x):
    """Same as hmt_core.train.job.segment_predict: frames encoded once, windows decoded."""
    b, t = x.shape[:2]
    h = model.history
    n = t - h + 1
    feats = model.encode(x.reshape(b * t, *x.shape[2:]))
    idx = torch.arange(n)[:, None] + torch.arange(h)[None, :]
    win = {k: v.reshape(b, t, *v.shape[1:])[:, idx].reshape(b * n, h, *v.shape[1:]) for k, v in feats.items()}
    return model.decode(win).reshape(b, n)


def time_steps(step, seconds: float) -> float:
    """Seconds per call of `step` (after two warm-up calls)."""
    step()
    step()
    n, t0 = 0, time.perf_counter()
    while n < 3 or time.perf_counter() - t0 < seconds:
        step()
        n += 1
    return (time.perf_counter() - t0) / n


def servant_step(model, batch: dict):
    opt = torch.optim.Adam(model.parameters(), 1e-4)
    x, y, mask = batch["x"], batch["y"], batch["mask"]

    def step():
        opt.zero_grad()
        pred = segment_predict(model, x)
        loss = 0.5 * (((pred - y) ** 2) * mask).sum()
        loss.backward()
        opt.step()

    return step


def classifier_step(model, x, y):
    opt = torch.optim.Adam(model.parameters(), 1e-4)

    def step():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(model(x), y)
        loss.backward()
        opt.step()

    return step


# --- loaders ---------------------------------------------------------------------------------------
def loader_rate(ds, batch_size: int, workers: int, seconds: float, frames_per_item: int) -> tuple[float, float]:
    """(items/s, frames/s) through a shuffled DataLoader, timed after its first batch."""
    loader = DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=workers, persistent_workers=workers > 0,
                        generator=torch.Generator().manual_seed(0))
    items, t0 = 0, None
    while True:
        for batch in loader:
            if t0 is None:
                t0 = time.perf_counter()
                continue
            items += len(batch["x"]) if isinstance(batch, dict) else len(batch[0])
            if time.perf_counter() - t0 >= seconds:
                dt = time.perf_counter() - t0
                return items / dt, items * frames_per_item / dt


def _read(cache: bool) -> str:
    return "from memory" if cache else "from the files"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames-dir", default=None, help="a folder of hmt-frames files (default: synthetic laps)")
    ap.add_argument("--laps", type=int, default=4)
    ap.add_argument("--frames", type=int, default=600, help="frames per synthetic lap")
    ap.add_argument("--seconds", type=float, default=4.0, help="time per measurement")
    ap.add_argument("--batch-size", type=int, default=32, help="frames (MCN) or windows (servant) per step")
    ap.add_argument("--segment-len", type=int, default=16)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    tmp = None
    if args.frames_dir:
        paths = sorted(p for p in Path(args.frames_dir).glob("*.h5") if not p.name.startswith("."))
        data = f"{len(paths)} hmt-frames files from {args.frames_dir}"
    else:
        tmp = tempfile.TemporaryDirectory()
        paths = synthetic_laps(Path(tmp.name), args.laps, args.frames)
        data = f"{args.laps} synthetic laps x {args.frames} frames (lzf, noisy scene)"
    tasks, tasks_what = zoo_tasks()
    servant, servant_what, task_name = largest_servant()
    task_id = 5
    for t in tasks:
        if t.name == task_name or str(t.id) == str(task_name):
            task_id = t.id
    history, seg = int(servant.history), args.segment_len
    seg_items = max(1, args.batch_size // seg)  # as hmt_core.train: batch_size windows = that many segments
    cls_ds = ClassifierDataset(paths, tasks)
    seg_ds = SegmentDataset(paths, task_id, history, seg)
    seg_frames = history - 1 + seg

    rows = {"cls": [], "seg": []}
    for cache in (False, True):
        ds = ClassifierDataset(paths, tasks, cache=cache)
        for workers in (0, 2):
            ips, fps = loader_rate(ds, args.batch_size, workers, args.seconds, 1)
            rows["cls"].append([f"ClassifierDataset, batch {args.batch_size}, {_read(cache)}", workers,
                                f"{ips:.0f} frames", fps])
    for cache in (False, True):
        ds = SegmentDataset(paths, task_id, history, seg, cache=cache)
        for workers in (0, 2):
            ips, fps = loader_rate(ds, seg_items, workers, args.seconds, seg_frames)
            rows["seg"].append([f"SegmentDataset zone {task_id}, history {history}, segment {seg}, batch {seg_items}, "
                                f"{_read(cache)}", workers, f"{ips * seg:.0f} windows", fps])

    batch = next(iter(DataLoader(seg_ds, batch_size=seg_items, shuffle=True)))
    servant.train()
    dt = time_steps(servant_step(servant, batch), args.seconds)
    step_rows = [[f"train step: {servant_what}", "-", f"{seg_items * seg / dt:.1f} windows",
                  f"{seg_items * seg_frames / dt:.0f}"]]
    step_fps = {"seg": seg_items * seg_frames / dt}
    x, y = next(iter(DataLoader(cls_ds, batch_size=args.batch_size, shuffle=True)))
    for mcn, mcn_what in classifier_models():  # the last (the fastest: the lean MCN) sets the classifier ratios
        mcn.train()
        dt = time_steps(classifier_step(mcn, x, y), args.seconds)
        step_rows.append([f"train step: {mcn_what}, batch {args.batch_size}", "-",
                          f"{args.batch_size / dt:.0f} frames", f"{args.batch_size / dt:.0f}"])
        step_fps["cls"] = args.batch_size / dt

    print(f"# loader benchmark\n\n{machine()}; {data}; tasks: {tasks_what}\n")
    print("| what | workers | items/s | frames/s | ratio to the step |")
    print("|---|---:|---:|---:|---:|")
    for kind, rs in rows.items():
        ref = step_fps.get(kind, step_fps["seg"])
        for r in rs:
            print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]:.0f} | {r[3] / ref:.1f}x |")
    for r in step_rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | 1.0x |")
    print("\nframes/s counts every 6x94x168 frame read (segment history and padding included). Ratios: a "
          "loader row over the step that consumes its batches (ClassifierDataset over the last MCN step "
          "listed, SegmentDataset over the largest servant's step); below 1 the step waits for its data. "
          "Loaders and steps timed one after the other.")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())

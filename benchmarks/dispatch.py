"""Dispatcher benchmark: live step latency of the hierarchical model against PilotNet alone.

    python benchmarks/dispatch.py [--frames 200] [--threads 1]

The baseline (1.0x) is PilotNet alone (`SingleServant.step`), measured in the same run on the same
frames. `Dispatcher.step` caches each frame's per-frame features (lazy: the chosen servant only,
catching up on its window at a task switch; eager: every servant encodes every frame, the car's
default, no catch-up). "recompute" runs the chosen servant's full forward on its whole window at
every step (what a naive implementation of the recurrent SRNs does). `run_lap` is the batched path
over the same frames (throughput only). The MCN's choice is forced through a fixed schedule that
switches task every 25 frames into every servant in turn. Untrained zoo models (same cost), one torch
thread by default. Ratios are each path's p50 and p99 over PilotNet's p50.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def schedule(n: int, k: int) -> list[int]:
    """Task indices for n frames: 25 frames of each of the k tasks in turn."""
    seq, i = [], 0
    while len(seq) < n:
        seq += [i % k] * 25
        i += 1
    return seq[:n]


class Forced:
    def __init__(self, seq):
        self.seq, self.i = seq, 0

    def __call__(self, probs):
        v = self.seq[self.i % len(self.seq)]
        self.i += 1
        return v


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    from benchmarks.common import machine
    from hmt_core.models.builder import build_model
    from hmt_core.models.dispatcher import Dispatcher, SingleServant
    from hmt_core.tasks import get_tasks

    tasks = get_tasks()
    models = {n: build_model(n).eval() for n in ["mcn", "pilotnet", *[t.servant for t in tasks]]}
    frames = np.random.default_rng(0).integers(0, 256, (a.frames, 6, 94, 168), dtype=np.uint8)
    seq = schedule(a.frames, len(tasks))
    rows = []  # (name, frames/s, p50 ms, p99 ms)

    def timed(name, fn):
        lat = []
        t0 = time.perf_counter()
        for f in frames:
            s = time.perf_counter()
            fn(f)
            lat.append(time.perf_counter() - s)
        total = time.perf_counter() - t0
        rows.append((name, a.frames / total, 1e3 * np.percentile(lat, 50), 1e3 * np.percentile(lat, 99)))

    timed("PilotNet alone, `SingleServant.step` (baseline)", SingleServant(models["pilotnet"]).step)
    eager = Dispatcher.from_registry(models, decide=Forced(seq), eager=True)
    timed("`Dispatcher.step`, eager (the car's default)", eager.step)
    lazy = Dispatcher.from_registry(models, decide=Forced(seq))
    timed("`Dispatcher.step`, lazy", lazy.step)

    d = Dispatcher.from_registry(models, decide=Forced(seq))
    hist: list = []

    @torch.inference_mode()
    def naive(f):
        x = torch.as_tensor(f)
        hist.append(x)
        del hist[:-d.max_history]
        probs = d.classifier.probabilities(d.classifier(x[None, None]))[0].numpy()
        s = d.servants[tasks[d.decide(probs)].id]
        win = hist[-s.history:]
        win = [win[0]] * (s.history - len(win)) + win
        return s(torch.stack(win)[None])

    timed("recompute the chosen servant's whole window every step", naive)
    batched = Dispatcher.from_registry(models, decide=Forced(seq))
    t0 = time.perf_counter()
    batched.run_lap(frames)
    rows.append(("`Dispatcher.run_lap` (batched, whole lap; throughput only)", a.frames / (time.perf_counter() - t0),
                 float("nan"), float("nan")))
    base = rows[0][2]
    print(f"dispatcher, {a.frames} frames, forced task switch every 25 frames into every servant, "
          f"{a.threads} torch thread(s), untrained zoo models; {machine()}, {time.strftime('%Y-%m-%d')}\n")
    print("| path | frames/s | p50 ms | p99 ms | p50 / PilotNet p50 | p99 / PilotNet p50 | p99 / own p50 |\n"
          "|---|---:|---:|---:|---:|---:|---:|")
    for name, fps, p50, p99 in rows:
        print(f"| {name} | {fps:.1f} | {p50:.2f} | {p99:.2f} | {p50 / base:.2f}x | {p99 / base:.2f}x | "
              f"{p99 / p50:.2f}x |".replace("nanx", "-").replace("nan", "-"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

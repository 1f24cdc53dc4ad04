"""Dispatcher benchmark: live step latency of the hierarchical model, against recomputing every window.

    python benchmarks/dispatch.py [--frames 200] [--threads 1]

The baseline (1.0x) runs the chosen servant's full forward on its whole window of past frames at every
step (what a naive implementation of the recurrent SRNs does). `Dispatcher.step` caches each frame's
per-frame features (lazy: the chosen servant only; eager: every servant, no catch-up at task switches).
`run_lap` is the batched path over the same frames. The MCN's choice is forced through a fixed
schedule of task switches so all five servants take turns. Untrained zoo models (same cost).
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
    from hmt_core.models.dispatcher import Dispatcher
    from hmt_core.tasks import get_tasks

    tasks = get_tasks()
    models = {n: build_model(n).eval() for n in ["mcn", *[t.servant for t in tasks]]}
    frames = np.random.default_rng(0).integers(0, 256, (a.frames, 6, 94, 168), dtype=np.uint8)
    seq = schedule(a.frames, len(tasks))
    rows = []

    def timed(name, fn):
        lat = []
        t0 = time.perf_counter()
        for f in frames:
            s = time.perf_counter()
            fn(f)
            lat.append(time.perf_counter() - s)
        total = time.perf_counter() - t0
        rows.append((name, a.frames / total, 1e3 * np.percentile(lat, 50), 1e3 * np.percentile(lat, 99)))

    # baseline: full window forward of the chosen servant each step
    d = Dispatcher.from_registry(models, decide=Forced(seq))
    hist: list = []

    @torch.no_grad()
    def naive(f):
        x = torch.as_tensor(f)
        hist.append(x)
        del hist[:-d.max_history]
        probs = torch.softmax(d.classifier(x[None, None]), 1)[0].numpy()
        task = tasks[d.decide(probs)]
        s = d.servants[task.id]
        win = hist[-s.history:]
        win = [win[0]] * (s.history - len(win)) + win
        return s(torch.stack(win)[None])

    timed("recompute the whole window every step (baseline)", naive)
    lazy = Dispatcher.from_registry(models, decide=Forced(seq))
    timed("Dispatcher.step, lazy cache", lazy.step)
    eager = Dispatcher.from_registry(models, decide=Forced(seq), eager=True)
    timed("Dispatcher.step, eager cache", eager.step)
    batched = Dispatcher.from_registry(models, decide=Forced(seq))
    t0 = time.perf_counter()
    batched.run_lap(frames)
    rows.append(("Dispatcher.run_lap (batched, whole lap)", a.frames / (time.perf_counter() - t0), float("nan"),
                 float("nan")))
    base = rows[0][1]
    print(f"dispatcher, {a.frames} frames, task switch every 25 frames, {a.threads} torch thread(s); "
          f"{machine()}, {time.strftime('%Y-%m-%d')}\n")
    print("| path | frames/s | ratio | p50 ms | p99 ms |\n|---|---:|---:|---:|---:|")
    for name, fps, p50, p99 in rows:
        print(f"| {name} | {fps:.1f} | {fps / base:.1f}x | {p50:.1f} | {p99:.1f} |".replace("nan", "-"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

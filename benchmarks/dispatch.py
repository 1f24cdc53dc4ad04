"""Dispatcher benchmark: live step latency of the hierarchical model against PilotNet alone.

    python benchmarks/dispatch.py [--frames 200] [--threads 1] [--zoo paper,lean] [--repeats 5]

The baseline (1.0x) is PilotNet alone (`SingleServant.step`), measured in the same run on the same
frames, once before each zoo's rows. For each zoo (conf/zoo/: `paper`, the paper's networks; `lean`, the
lean hierarchy of issue 26): `Dispatcher.step` eager (every servant encodes every frame, no catch-up),
eager with the fused stem (`fuse=True`: the first layers the models share run in one call; eager + fuse
is the car's default, conf/drive.yaml), and lazy (the chosen servant only, catching up on its window at
a task switch); "recompute" runs the chosen servant's full forward on its whole window at every step
(a naive recurrent SRN); `run_lap` is the batched path over the same frames (throughput only). The
MCN's choice is forced through a fixed schedule that switches task every 25 frames into every servant
in turn. Untrained models (the same cost as trained ones), one torch thread by default. Ratios are each
path's p50 and p99 over PilotNet's p50; the last column is a path's p99 over its own p50.

The live paths of a zoo are interleaved in blocks of 25 frames (`--block`): PilotNet's first 25 frames,
then each path's, then PilotNet's next 25, and so on, each path stepping through the same frames in order
with its own state. A shared machine's speed drifts within a run (another tenant, the host's clock), and
run one after the other each path would meet a different part of that drift; interleaved, all of them
meet all of it, and within a block each path's weights stay in the caches as on a car that runs one pilot.

The whole interleaved pass runs `--repeats` times (5), each time with fresh dispatchers on the same frames and
the same forced schedule, so each frame costs the same work in every repeat. A frame's latency is its best of
the repeats: another tenant's interference is random and only adds, while the step's own cost (a task
switch's catch-up included, which falls on the same frames every time) is in every repeat (a first call's
one-time warm-up is not). p50 and p99 are
over those per-frame bests; the last column is the p99 over every repeat's every frame (what a noisy machine
gave), over the same p50.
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


def zoo_models(zoo: str, tasks) -> dict:
    """{name in the registry's terms: model} of a zoo: the classifier under "mcn", each servant under
    its task's name in the plugin's registry (so that `Dispatcher.from_registry` composes either zoo)."""
    from hmt_core.models.builder import build_model
    from hmt_core.train.compose import compose

    z = compose("evaluate", [f"zoo={zoo}"])
    lean = tasks.with_servants(z.servants)
    models = {"mcn": build_model(str(z.classifier)).eval()}
    for t, u in zip(tasks, lean):
        models[t.servant] = build_model(u.servant).eval()
    return models


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--zoo", default="paper,lean", help="comma-separated zoos (conf/zoo/)")
    ap.add_argument("--block", type=int, default=25, help="frames per turn when the live paths are interleaved")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved passes; a frame's latency is its best of them")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        ap.error("--repeats: must be >= 1")
    torch.set_num_threads(a.threads)
    from benchmarks.common import machine
    from hmt_core.models.builder import build_model
    from hmt_core.models.dispatcher import Dispatcher, SingleServant
    from hmt_core.tasks import get_tasks

    tasks = get_tasks()
    pilotnet = build_model("pilotnet").eval()
    frames = np.random.default_rng(0).integers(0, 256, (a.frames, 6, 94, 168), dtype=np.uint8)
    seq = schedule(a.frames, len(tasks))

    def interleaved(rows, make_paths):
        """Each (name, step) of `make_paths()` over all frames in order, the paths taking turns block by
        block; `a.repeats` passes, each on fresh paths. Rows: (name, frames/s, p50, p99 of the per-frame
        bests, p99 of every pass's frames), ms."""
        passes = []
        for _ in range(a.repeats):
            paths = make_paths()
            lat = {name: np.zeros(a.frames) for name, _ in paths}
            for start in range(0, a.frames, a.block):
                for name, fn in paths:
                    for i in range(start, min(start + a.block, a.frames)):
                        s = time.perf_counter()
                        fn(frames[i])
                        lat[name][i] = time.perf_counter() - s
            passes.append(lat)
        for name in passes[0]:
            every = np.stack([p[name] for p in passes])  # (repeats, frames)
            best = every.min(axis=0)
            rows.append((name, every.size / every.sum(), 1e3 * np.percentile(best, 50), 1e3 * np.percentile(best, 99),
                         1e3 * np.percentile(every, 99)))

    print(f"dispatcher, {a.frames} frames, forced task switch every 25 frames into every servant, "
          f"{a.threads} torch thread(s), untrained models, each frame's best of {a.repeats} interleaved passes; "
          f"{machine()}, {time.strftime('%Y-%m-%d')}\n")
    print("| zoo | path | MACs / step | weights | frames/s | p50 ms | p99 ms | p50 / PilotNet p50 | "
          "p99 / PilotNet p50 | p99 / own p50 | p99 of every pass / own p50 |\n"
          "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for zoo in [z.strip() for z in a.zoo.split(",") if z.strip()]:
        models = zoo_models(zoo, tasks)
        macs = sum(m.step_macs() for m in models.values())
        weights = sum(m.n_params for m in models.values())
        rows: list = []  # (name, frames/s, p50 ms, p99 ms, p99 of every pass ms)

        def make_paths(models=models):
            """The live paths, fresh: each dispatcher with its own state and its forced schedule from frame 0."""
            eager = Dispatcher.from_registry(models, decide=Forced(seq), eager=True)
            fused = Dispatcher.from_registry(models, decide=Forced(seq), eager=True, fuse=True)
            lazy = Dispatcher.from_registry(models, decide=Forced(seq))
            d = Dispatcher.from_registry(models, decide=Forced(seq))
            hist: list = []

            @torch.inference_mode()
            def naive(f, d=d, hist=hist):
                x = torch.as_tensor(f)
                hist.append(x)
                del hist[:-d.max_history]
                probs = d.classifier.probabilities(d.classifier(x[None, None]))[0].numpy()
                s = d.servants[tasks[d.decide(probs)].id]
                win = hist[-s.history:]
                win = [win[0]] * (s.history - len(win)) + win
                return s(torch.stack(win)[None])

            return [("PilotNet alone, `SingleServant.step` (baseline)", SingleServant(pilotnet).step),
                    ("`Dispatcher.step`, eager", eager.step),
                    ("`Dispatcher.step`, eager + fused stem (the car's default)", fused.step),
                    ("`Dispatcher.step`, lazy", lazy.step),
                    ("recompute the chosen servant's whole window every step", naive)]

        interleaved(rows, make_paths)
        batched = Dispatcher.from_registry(models, decide=Forced(seq))
        t0 = time.perf_counter()
        batched.run_lap(frames)
        rows.append(("`Dispatcher.run_lap` (batched, whole lap; throughput only)", a.frames / (time.perf_counter() - t0),
                     float("nan"), float("nan"), float("nan")))
        base = rows[0][2]
        for i, (name, fps, p50, p99, p99_all) in enumerate(rows):
            cost = (f"{pilotnet.step_macs() / 1e6:.1f}M | {pilotnet.n_params:,}" if i == 0
                    else f"{macs / 1e6:.1f}M | {weights:,}")
            print(f"| {zoo} | {name} | {cost} | {fps:.1f} | {p50:.2f} | {p99:.2f} | {p50 / base:.2f}x | "
                  f"{p99 / base:.2f}x | {p99 / p50:.2f}x | {p99_all / p50:.2f}x |".replace("nanx", "-").replace("nan", "-"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Deploy-bundle benchmark: the bundle's live step (numpy + onnxruntime) against the torch step of the
same checkpoints, in the same run.

    python benchmarks/bundle.py [--frames 200] [--threads 1] [--zoo paper,lean] [--checkpoints runs/demo/checkpoints]

Untrained checkpoints of each zoo (conf/zoo/: the paper's networks, the lean hierarchy) and of PilotNet (the cost of trained ones) are exported with `hmt export`'s writer to a
temporary bundle; both paths then step the same frames of a simulator lap (the expert driving the
bundled track), the MCN's choice forced through the same schedule (a task switch every 25 frames into
every servant in turn, `benchmarks/dispatch.py`'s). Each row is one pilot: torch (`Dispatcher.step`
or `SingleServant.step`, under `torch.inference_mode`) and its bundle (`BundlePilot.step`), stepped
alternately frame by frame; the ratio is the bundle's p50 over torch's p50, and the last column the
bundle's p50 over PilotNet's bundle p50 (the baseline on the car). The torch eager step is the car's
default for a checkpoint folder (eager, the fused stem). `--threads` sets torch's threads and onnxruntime's
intra-op threads per network alike.

`--checkpoints <folder>` (trained: the MCN's own choices, not a forced schedule) also measures
``warm`` (`Dispatcher`: the servants of the tasks the MCN finds plausible encode ahead of a switch)
against eager and lazy, on the same lap, with the MCN deciding; untrained weights would make every
task equally plausible, so that comparison needs trained ones.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import machine  # noqa: E402
from benchmarks.dispatch import Forced, schedule  # noqa: E402
from hmt_core.export.runtime import BundlePilot  # noqa: E402
from hmt_core.export.writer import export_bundle, sim_lap_frames  # noqa: E402
from hmt_core.models.builder import build_model  # noqa: E402
from hmt_core.models.checkpoint import load_models, save_checkpoint  # noqa: E402
from hmt_core.config.app import compose  # noqa: E402
from hmt_core.models.dispatcher import Dispatcher, SingleServant  # noqa: E402
from hmt_core.tasks import get_tasks  # noqa: E402


def latencies(steps, frames) -> list[np.ndarray]:
    """Each step function's latency (ms) at every frame, the functions interleaved frame by frame (so
    that a load on the machine falls on all of them alike)."""
    out = [[] for _ in steps]
    for f in frames:
        for lat, step in zip(out, steps):
            t = time.perf_counter()
            step(f)
            lat.append(time.perf_counter() - t)
    return [1e3 * np.asarray(lat) for lat in out]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--checkpoints", default=None, help="a trained checkpoint folder (mcn + servants): adds "
                    "the warm rows, the MCN deciding")
    ap.add_argument("--warm", type=float, default=0.05)
    ap.add_argument("--zoo", default="paper,lean", help="comma-separated zoos (conf/zoo/)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    tasks = get_tasks()
    frames = sim_lap_frames(a.frames)
    seq = schedule(a.frames, len(tasks))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        zoos = {z: compose("export", [f"zoo={z}", "checkpoints=-", "out=-"]) for z in a.zoo.split(",") if z}
        folders = [(z, str(c.classifier), c.servants, [str(c.classifier), *tasks.with_servants(c.servants).servants()])
                   for z, c in zoos.items()] + [("pilotnet", "mcn", {}, ["pilotnet"])]
        for folder, classifier, servants, models in folders:
            (root / folder).mkdir()
            for n in models:
                torch.manual_seed(0)
                save_checkpoint(build_model(n).eval(), root / folder / f"{n}.safetensors")
            export_bundle(root / folder, root / f"{folder}.bundle", classifier=classifier, servants=servants,
                          parity_n=24, parity_sim=24)
        pn = load_models(root / "pilotnet")["pilotnet"]
        pilots = [("PilotNet alone", SingleServant(pn), BundlePilot(root / "pilotnet.bundle", threads=a.threads))]
        for folder, classifier, servants, _ in folders[:-1]:
            zoo = load_models(root / folder)  # what `hmt drive pilot=<checkpoints>` runs
            reg = tasks.with_servants(servants)
            pilots += [
                (f"{folder} hierarchy, eager (the car's default)",
                 Dispatcher.from_registry(zoo, classifier=classifier, tasks=reg, decide=Forced(seq), eager=True, fuse=True),
                 BundlePilot(root / f"{folder}.bundle", eager=True, threads=a.threads, decide=Forced(seq))),
                (f"{folder} hierarchy, lazy",
                 Dispatcher.from_registry(zoo, classifier=classifier, tasks=reg, decide=Forced(seq), eager=False),
                 BundlePilot(root / f"{folder}.bundle", eager=False, threads=a.threads, decide=Forced(seq))),
            ]
        for name, ref, bundle in pilots:
            lat_t, lat_b = latencies([ref.step, bundle.step], frames)
            rows.append((name, lat_t, lat_b))
        trained = []
        if a.checkpoints:
            ck = Path(a.checkpoints)
            export_bundle(ck, root / "trained.bundle", parity_n=24, parity_sim=24)
            zoo = load_models(ck)
            for name, kw in (("eager", {"eager": True}), ("lazy", {"eager": False}),
                             (f"warm={a.warm:g}", {"eager": False, "warm": a.warm})):
                ref = Dispatcher.from_registry(zoo, **kw)
                bundle = BundlePilot(root / "trained.bundle", threads=a.threads, **kw)
                encoded: list[int] = []

                def counted(f, step=bundle.step, encoded=encoded):
                    encoded.append(step(f).extra["encoded"])

                lat_t, lat_b = latencies([ref.step, counted], frames)
                trained.append((name, lat_t, lat_b, float(np.mean(encoded))))
    print(f"deploy bundle against torch, {a.frames} frames of a simulator lap, forced task switch every 25 frames "
          f"into every servant, {a.threads} thread(s) for torch and for onnxruntime per network, untrained zoo "
          f"checkpoints; {machine()}, onnxruntime {_ort_version()}, {time.strftime('%Y-%m-%d')}\n")
    print("| pilot | torch p50 ms | torch p99 ms | bundle p50 ms | bundle p99 ms | bundle p50 / torch p50 | "
          "bundle p50 / PilotNet bundle p50 |\n|---|---:|---:|---:|---:|---:|---:|")
    base = np.percentile(rows[0][2], 50)
    for name, lt, lb in rows:
        print(f"| {name} | {np.percentile(lt, 50):.2f} | {np.percentile(lt, 99):.2f} | {np.percentile(lb, 50):.2f} | "
              f"{np.percentile(lb, 99):.2f} | {np.percentile(lb, 50) / np.percentile(lt, 50):.2f}x | "
              f"{np.percentile(lb, 50) / base:.2f}x |")
    if trained:
        print(f"\ntrained checkpoints ({a.checkpoints}), the MCN deciding, the same {a.frames} frames:\n")
        print("| live step | frames encoded per step | torch p50 ms | torch p99 ms | bundle p50 ms | bundle p99 ms | "
              "bundle p99 / own p50 |\n|---|---:|---:|---:|---:|---:|---:|")
        for name, lt, lb, enc in trained:
            print(f"| {name} | {enc:.2f} | {np.percentile(lt, 50):.2f} | {np.percentile(lt, 99):.2f} | "
                  f"{np.percentile(lb, 50):.2f} | {np.percentile(lb, 99):.2f} | "
                  f"{np.percentile(lb, 99) / np.percentile(lb, 50):.2f}x |")
    return 0


def _ort_version() -> str:
    import onnxruntime

    return onnxruntime.__version__


if __name__ == "__main__":
    raise SystemExit(main())

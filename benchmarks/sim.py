"""Simulator benchmark: stereo frames rendered per second, and closed-loop frames per second with a network.

    python benchmarks/sim.py [--frames 300] [--checkpoints runs/demo/checkpoints] [--threads N] [--repeat 3]

Rows (markdown table, with the machine and the date):
- **render**: `StereoRenderer.render` (left + right 672x376) along a lap, plain and with domain
  randomization; one "frame" is one stereo pair;
- **record**: the drive loop in recording mode (render + expert + lap log written through
  `LapRecorder`, lzf-compressed HDF5), frames per second of wall time;
- **closed loop**: the drive loop in autonomous mode: render, network input (6x94x168), the pilot, the
  simulator step. Pilots: the hierarchical model (the zoo's MCN + five SRNs behind `Dispatcher`) and
  PilotNet alone (`SingleServant`). Without ``--checkpoints`` the networks are untrained (same
  architecture and cost), so the car would leave the track within seconds and the scene would stop
  being representative: the network then runs on every frame but the expert's command drives
  (``"net in loop, expert drives"``). With ``--checkpoints`` the trained models drive.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import machine


def bench_render(setup, frames: int, randomize: bool) -> float:
    from hmt_core.sim.camera import StereoRenderer
    from hmt_core.sim.vehicle import CarState

    t = setup.track
    r = StereoRenderer(setup.camera, t, seed=0, randomize=randomize)
    poses = [CarState(*(float(v) for v in t.pose_at(s)), 1.5) for s in np.linspace(0, t.length, frames, endpoint=False)]
    r.render(poses[0])
    t0 = time.perf_counter()
    for i, st in enumerate(poses):
        r.render(st, key=i)
    return frames / (time.perf_counter() - t0)


def bench_record(frame_rate: float = 15.0) -> tuple[float, int]:
    from hmt_core.drive.record import record_laps

    with tempfile.TemporaryDirectory() as d:
        rep: dict = {}
        record_laps(d, 1, directions=("ccw",), frame_rate=frame_rate, progress=False, report=rep)
        return rep["frames_per_s"], rep["frames"]


class NetInLoop:
    """Runs a network pilot on every frame (its cost is what is measured) while the expert's command drives."""

    def __init__(self, net, expert):
        self.net, self.expert = net, expert

    def reset(self):
        self.net.reset()
        self.expert.reset()

    def step(self, frame, **telemetry):
        self.net.step(frame, **telemetry)
        return self.expert.step(frame, **telemetry)


def bench_closed_loop(setup, pilot, frames: int) -> tuple[float, dict]:
    from hmt_core.drive import CommandMap, SimActuator, SimCamera, build_vehicle

    run = setup.run("ccw")
    loop = build_vehicle(SimCamera(run.world, run.renderer), SimActuator(run.world), mode="autonomous", pilot=pilot,
                         commands=CommandMap.of(setup.vehicle))
    loop.run(max_loops=10)  # warm-up (first torch calls)
    loop.profiler.times.clear()
    loop.record["stop"] = False
    t0 = time.perf_counter()
    loop.run(max_loops=frames)
    fps = frames / (time.perf_counter() - t0)
    return fps, loop.profiler.stats()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--checkpoints", default=None, help="folder of trained checkpoints (mcn + servants [+ pilotnet])")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--repeat", type=int, default=3, help="closed-loop runs per pilot; the fastest is reported")
    args = ap.parse_args(argv)
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from hmt_core.models.builder import build_model
    from hmt_core.models.dispatcher import Dispatcher, SingleServant
    from hmt_core.sim.expert import ExpertPilot
    from hmt_core.sim.setup import SimSetup
    from hmt_core.tasks import get_tasks

    setup = SimSetup.create()
    rows = [("render, plain", f"{bench_render(setup, args.frames, False):.0f}", "stereo pairs/s"),
            ("render, domain randomization", f"{bench_render(setup, args.frames, True):.0f}", "stereo pairs/s")]
    fps, n = bench_record()
    rows.append((f"record (render + expert + lap log), {n} frames", f"{fps:.0f}", "frames/s"))
    expert = ExpertPilot(track=setup.track, vehicle=setup.vehicle)
    rows.append(("closed loop, expert (no network)", f"{bench_closed_loop(setup, expert, args.frames)[0]:.0f}", "frames/s"))
    if args.checkpoints:
        from hmt_core.drive.pilots import load_models

        models = load_models(args.checkpoints)
        pilots = {"hierarchical (trained)": Dispatcher.from_registry(models)}
        if "pilotnet" in models:
            pilots["PilotNet (trained)"] = SingleServant(models["pilotnet"])
    else:
        tasks = get_tasks()
        models = {name: build_model(name) for name in {"mcn", *(t.servant for t in tasks)}}
        pilots = {"hierarchical (MCN + 5 SRNs, untrained; net in loop, expert drives)":
                  NetInLoop(Dispatcher.from_registry(models, tasks=tasks), expert),
                  "PilotNet (untrained; net in loop, expert drives)":
                  NetInLoop(SingleServant(build_model("pilotnet")), expert)}
    for name, p in pilots.items():
        fps, st = max((bench_closed_loop(setup, p, args.frames) for _ in range(args.repeat)), key=lambda r: r[0])
        pname = next(k for k in st if k.startswith("pilot:"))
        rows.append((f"closed loop, {name}", f"{fps:.0f}",
                     f"frames/s (pilot p50 {st[pname]['p50']:.1f} ms, p99 {st[pname]['p99']:.1f} ms)"))
    print(f"Simulator benchmark, {time.strftime('%Y-%m-%d %H:%M')} on {machine()}\n")
    print("| what | rate | unit |\n|---|---:|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

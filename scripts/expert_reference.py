"""Trained servants against the simulator's noise-free expert, offline, on fresh laps no training saw.

The recorded laps keep the expert's steering as the transmitter gave it: with its noise and its hands' lag
(`hmt_core.sim.expert`). Closed loop, `hmt evaluate` scores against the noise-free command at the car's pose.
This script drives fresh laps the way `hmt sim record` does (same expert, same disturbances; a simulator
seed of your choice, so that they are validation laps for every model trained on seed 0) and keeps, for
every frame, the network input, the recorded steering and the noise-free command. It then reports:

- how far the recorded steering lags the noise-free command (in frames: `phase_by_zone`'s fit), which is
  the lag `trainer.label_lead` stands for;
- per servant on its zone's frames, and for PilotNet on all frames: the MSE against the noise-free command,
  how far ahead of it the servant steers, what is left without that phase, and the low-pass
  (`fit_smoothing`) that fits the noise-free command best, against the one in the checkpoint.

docs/results.md, "why closed loop is worse than offline".

    python scripts/expert_reference.py runs/quality-lead/checkpoints            # seed 5, 2 laps each way
    python scripts/expert_reference.py runs/quality-lead/checkpoints 7 3        # seed 7, 3 laps each way
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from hmt_core.drive.parts import CommandMap
from hmt_core.drive.record import alternate_routes
from hmt_core.drive.simulator import SimActuator, SimCamera
from hmt_core.drive.vehicle import build_vehicle
from hmt_core.evaluate.closed_loop import ShadowExpert, phase_by_zone
from hmt_core.models.checkpoint import load_models
from hmt_core.models.dispatcher import fit_smoothing, low_pass, servant_outputs
from hmt_core.sim.expert import Expert, ExpertPilot
from hmt_core.sim.setup import SimSetup
from hmt_core.tasks import get_tasks


class _Keep:
    """Drive-loop part: the frames of laps 0..laps-1 with the recorded and the noise-free steering."""

    name = "keep"

    def __init__(self, laps: int):
        self.laps, self.x, self.recorded, self.expert, self.zone, self.lap = laps, [], [], [], [], []

    def run(self, rec: dict) -> None:
        t = rec["telemetry"]
        if 0 <= t["lap"] < self.laps and rec.get("cam/frame") is not None:
            self.x.append(rec["cam/frame"].copy())
            self.recorded.append(float(rec["user/steering"]))
            self.expert.append(float(rec["expert/steering"]))
            self.zone.append(int(t["zone"]))
            self.lap.append(int(t["lap"]))


def fresh_laps(seed: int, laps: int, track: str = "five_zone") -> dict[str, dict[str, np.ndarray]]:
    """{direction: {x, recorded, expert, zone, lap}} for `laps` laps each way, driven as recording does."""
    setup = SimSetup.create(track, "xmaxx", "zed", seed=seed)
    out = {}
    for i, direction in enumerate(("cw", "ccw")):
        run = setup.run(direction, slip=True, routes=alternate_routes(setup.track, i), follow_plan=True)
        world, keep = run.world, _Keep(laps)
        clean = Expert(run.track, setup.vehicle, setup.tasks, noise=False, drift=False)
        loop = build_vehicle(SimCamera(world, run.renderer, frame_rate=float(setup.camera.frame_rate)),
                             SimActuator(world, stop_when=lambda w: w.lap >= laps), mode="recording",
                             user=ExpertPilot(run.expert), extra=[ShadowExpert(clean, world), keep],
                             commands=CommandMap.of(setup.vehicle))
        loop.run()
        out[direction] = {"x": np.stack(keep.x), "recorded": np.array(keep.recorded), "expert": np.array(keep.expert),
                          "zone": np.array(keep.zone), "lap": np.array(keep.lap)}
    return out


def _runs(rows: np.ndarray) -> list[np.ndarray]:
    return np.split(np.arange(len(rows)), np.flatnonzero(np.diff(rows) > 1) + 1)


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip().splitlines()[-2].strip())
        return 2
    ckpts = Path(argv[0])
    seed = int(argv[1]) if len(argv) > 1 else 5
    laps = int(argv[2]) if len(argv) > 2 else 2
    tasks = get_tasks()
    names = [*tasks.servants(), "pilotnet"]
    models = load_models(ckpts, names)
    data = fresh_laps(seed, laps)
    print(f"{ckpts}: {laps} fresh laps each way, simulator seed {seed}")
    for d, v in data.items():
        p = phase_by_zone(v["lap"], np.zeros(len(v["lap"]), int), v["recorded"], v["expert"])["0"]
        print(f"  {d}: the recorded steering against the noise-free command: MSE {p['mse']:.2f}, "
              f"{-p['lead_frames']:.2f} frames late")
    print("  servant (frames): MSE vs the noise-free command, ahead of it by (frames) -> MSE without that phase; "
          "low-pass: checkpoint's, best against the noise-free command")
    for name in names:
        model = models[name]
        task = next((t.id for t in tasks if t.servant == name), None)
        preds, targets, steer, base, laps_of = [], [], [], [], []
        for v in data.values():
            rows = np.flatnonzero(v["zone"] == task) if task is not None else np.arange(len(v["zone"]))
            raw = servant_outputs(model, v["x"], rows)
            pilotnet = servant_outputs(models["pilotnet"], v["x"], rows)
            for r in _runs(rows):
                preds.append(raw[r])
                targets.append(v["expert"][rows[r]])
                steer.append(low_pass(raw[r], model.smoothing))
                base.append(low_pass(pilotnet[r], models["pilotnet"].smoothing))
                laps_of.append(np.full(len(r), len(laps_of)))  # each run its own "lap": no phase across runs
        s, e, lap = np.concatenate(steer), np.concatenate(targets), np.concatenate(laps_of)
        p = phase_by_zone(lap, np.zeros(len(s), int), s, e)["0"]
        best, _ = fit_smoothing(preds, targets)
        also = "" if task is None else f"; PilotNet on these frames {np.mean((np.concatenate(base) - e) ** 2):.2f}"
        print(f"  {name} ({len(s)}): {p['mse']:.2f}, {p['lead_frames']:+.2f} -> {p['mse_without_lead']:.2f}; "
              f"low-pass {model.smoothing:g}, best {best:g}{also}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

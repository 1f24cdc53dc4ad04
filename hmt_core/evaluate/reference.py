"""Offline against the noise-free expert, on fresh simulator laps: ``expert_reference.laps=N`` of `hmt evaluate`.

The paper's offline figure compares each servant with the steering recorded on held-out laps. On the
simulator that steering is the expert's as the transmitter gave it, with its noise and its hands' lag
(`hmt_core.sim.expert`), and against the noise-free command it scores an MSE of about 8.5 by itself
(docs/results.md, "why closed loop is worse than offline"): most of every offline figure is the recording's
own noise, which hides how well a servant steers. Closed loop is scored against the noise-free command;
this is the same reference offline.

`fresh_laps` drives laps the way `hmt sim record` does (the same expert and disturbances, a simulator seed
no recorded data used, so no model trained on them), keeping every frame's network input, the steering the
expert gave and the noise-free command at the pose. `reference_report` then gives:

- ``recorded``: per direction, the recorded steering against the noise-free command (its MSE, and how many
  frames late it is: the lag `trainer.label_lead` stands for);
- ``servants``: per servant on its own zone's frames (and PilotNet on every frame), with each model's own
  low-pass: the MSE against the noise-free command, how far ahead of it the servant steers
  (`phase_by_zone`) and what is left without that phase, the low-pass that would fit the command best
  (`fit_smoothing`), and PilotNet's MSE on the same frames.

Nothing here is written to the data folder, and nothing is chosen from it: a report figure, like the
closed loop. Choosing on it is choosing on these laps, so use another `expert_reference.seed` for that.
"""
from __future__ import annotations

import numpy as np

from hmt_core.drive.parts import CommandMap
from hmt_core.drive.record import alternate_routes
from hmt_core.drive.simulator import SimActuator, SimCamera
from hmt_core.drive.vehicle import build_vehicle
from hmt_core.models.dispatcher import fit_smoothing, low_pass, run_starts, servant_outputs
from hmt_core.sim.expert import Expert, ExpertPilot
from hmt_core.sim.setup import SimSetup
from hmt_core.tasks import DIRECTIONS

from .closed_loop import phase_by_zone


class _Keep:
    """Drive-loop part: each frame of laps 0..laps-1 with the steering given and the noise-free command."""

    name = "keep"

    def __init__(self, laps: int):
        self.laps = laps
        self.x, self.recorded, self.expert, self.zone, self.lap = [], [], [], [], []

    def run(self, rec: dict) -> None:
        t = rec["telemetry"]
        if 0 <= t["lap"] < self.laps and rec.get("cam/frame") is not None:
            self.x.append(rec["cam/frame"].copy())
            self.recorded.append(float(rec["user/steering"]))
            self.expert.append(float(rec["expert/steering"]))
            self.zone.append(int(t["zone_ahead"]))  # the frame's label, as a recording gives it
            self.lap.append(int(t["lap"]))


def fresh_laps(track="five_zone", seed: int = 101, laps: int = 2, directions=DIRECTIONS, vehicle="xmaxx",
               camera="zed", tasks=None) -> dict[str, dict[str, np.ndarray]]:
    """{direction: {x (N, 6, H, W) uint8, recorded, expert, zone, lap}}: `laps` laps each way on `track`,
    driven by the recording expert, with the noise-free expert's command at every frame's pose."""
    setup = SimSetup.create(track, vehicle, camera, seed=seed, tasks=tasks)
    out = {}
    for i, direction in enumerate(directions):
        run = setup.run(direction, slip=True, routes=alternate_routes(setup.track, i), follow_plan=True)
        world, keep = run.world, _Keep(int(laps))
        clean = Expert(run.track, setup.vehicle, setup.tasks, noise=False, drift=False)
        limit = (int(laps) + 1) * setup.expected_lap_seconds() * 4 + 10
        act = SimActuator(world, stop_when=lambda w, limit=limit: w.lap >= int(laps) or w.time > limit)
        loop = build_vehicle(SimCamera(world, run.renderer, frame_rate=float(setup.camera.frame_rate), reference=clean),
                             act, mode="recording", user=ExpertPilot(run.expert), extra=[keep],
                             commands=CommandMap.of(setup.vehicle))
        loop.run()
        out[direction] = {"x": np.stack(keep.x), "recorded": np.array(keep.recorded), "expert": np.array(keep.expert),
                          "zone": np.array(keep.zone, dtype=np.int64), "lap": np.array(keep.lap, dtype=np.int64)}
    return out


def _score(model, laps: dict, rows_of, baseline=None) -> dict | None:
    preds, targets, steer, base, run_id = [], [], [], [], []
    for v in laps.values():
        rows = rows_of(v)
        if not len(rows):
            continue
        starts = run_starts(rows)  # each run of consecutive frames restarts the low-pass (as the dispatcher does)
        raw = servant_outputs(model, v["x"], rows)
        preds += np.split(raw, np.flatnonzero(starts)[1:])
        targets += np.split(v["expert"][rows], np.flatnonzero(starts)[1:])
        steer.append(low_pass(raw, model.smoothing, starts))
        if baseline is not None:
            base.append(low_pass(servant_outputs(baseline, v["x"], rows), baseline.smoothing, starts))
        run_id.append(np.cumsum(starts) + (run_id[-1][-1] if run_id else 0))  # the phase fit's "laps": the runs
    if not preds:
        return None
    s, e = np.concatenate(steer), np.concatenate(targets)
    p = phase_by_zone(np.concatenate(run_id), np.zeros(len(s), np.int64), s, e)["0"]
    best, table = fit_smoothing(preds, targets)
    out = {"frames": int(len(s)), "mse": p["mse"], "lead_frames": p["lead_frames"],
           "mse_without_lead": p["mse_without_lead"], "smoothing": float(model.smoothing),
           "best_smoothing": best, "best_smoothing_mse": table[best]}
    if base:
        out["pilotnet_mse"] = float(np.mean((np.concatenate(base) - e) ** 2))
    return out


def whole_lap_text(d: str, r: dict) -> str:
    """One direction of ``whole_lap``: "cw hierarchical 3.35 vs PilotNet 1.84"."""
    return f"{d} hierarchical {r['hierarchical_mse']:.2f}" + (
        f" vs PilotNet {r['pilotnet_mse']:.2f}" if "pilotnet_mse" in r else "")


def reference_report(models: dict, tasks, laps: dict, baseline: str | None = "pilotnet", dispatcher=None) -> dict:
    """The figures of the module docstring for `models` ({name: model}, a servant per task of `tasks`,
    `baseline` optional) on `fresh_laps`' output; with the hierarchy's `dispatcher` also ``whole_lap``: per
    direction, the hierarchy's steering over every frame (`Dispatcher.run_lap`: the MCN's routing, the
    handover, the low-pass) and the baseline's, against the noise-free command."""
    base = models.get(baseline) if baseline else None
    res: dict = {"directions": {d: {"frames": int(len(v["zone"]))} for d, v in laps.items()}, "recorded": {}, "servants": {}}
    if dispatcher is not None:
        res["whole_lap"] = {}
        for d, v in laps.items():
            row = {"hierarchical_mse": float(np.mean((dispatcher.run_lap(v["x"])["steering"] - v["expert"]) ** 2))}
            if base is not None:
                b = low_pass(servant_outputs(base, v["x"], np.arange(len(v["zone"]))), base.smoothing)
                row["pilotnet_mse"] = float(np.mean((b - v["expert"]) ** 2))
            res["whole_lap"][d] = row
    for d, v in laps.items():
        p = phase_by_zone(v["lap"], np.zeros(len(v["lap"]), np.int64), v["recorded"], v["expert"])["0"]
        res["recorded"][d] = {"mse": p["mse"], "late_frames": -p["lead_frames"]}
    for t in tasks:
        r = _score(models[t.servant], laps, lambda v, k=t.id: np.flatnonzero(v["zone"] == k), base)
        if r is not None:
            res["servants"][t.servant] = {"task": t.name, **r}
    if base is not None:
        res["servants"][baseline] = {"task": "every frame", **_score(base, laps, lambda v: np.arange(len(v["zone"])))}
    return res


def reference_lines(res: dict) -> list[str]:
    """The report's lines for `reference_report`'s result."""
    rec = "; ".join(f"{d} MSE {r['mse']:.2f}, {r['late_frames']:.2f} frames late" for d, r in res["recorded"].items())
    lines = [f"The steering the expert gave (what a recording keeps) against its noise-free command: {rec}.", ""]
    if res.get("whole_lap"):
        lines += ["Whole lap against the noise-free command (the MCN routing, the handover, the low-pass): "
                  + "; ".join(whole_lap_text(d, r) for d, r in res["whole_lap"].items()) + ".", ""]
    lines += ["| servant | frames | MSE vs the noise-free command | PilotNet on the same frames | ahead of it (frames) "
              "| MSE without that phase | low-pass (checkpoint) | low-pass that fits the command best (its MSE) |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in res["servants"].items():
        pn = f"{r['pilotnet_mse']:.2f}" if "pilotnet_mse" in r else "-"
        lines.append(f"| {name} ({r['task']}) | {r['frames']} | {r['mse']:.2f} | {pn} | {r['lead_frames']:+.2f} | "
                     f"{r['mse_without_lead']:.2f} | {r['smoothing']:g} | {r['best_smoothing']:g} "
                     f"({r['best_smoothing_mse']:.2f}) |")
    return lines

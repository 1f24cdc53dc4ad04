"""The held-out-track benchmark: `hmt evaluate checkpoints=<folder> tracks=[a.yaml,b.yaml,five_zone]`.

Drives the hierarchy (MCN + one SRN per task) and the baseline (PilotNet) closed loop on each track
(bundled names or YAML paths, e.g. `hmt sim generate`'s), `closed_loop.laps` laps in each of
`closed_loop.directions`, with the very loop and figures of `run_closed_loop`, and reports per track,
pilot and direction: clean laps (completed without moving a cone or leaving the lane), cones moved, the
MCN's task accuracy against the track's zone labels (the recorded label: the zone 0.5 m ahead), and the
steering's MSE against the noise-free expert at the same pose. No offline scoring and no recorded laps:
only the tracks. Every track is loaded and checked (validator, drivability) before anything drives.
The table lands in ``<out>/tracks.md`` and ``tracks.json``; each run's own report (plot, JSON, the
hierarchy's video of its first lap when ``closed_loop.video``) in ``<out>/<track>/<pilot>/``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from omegaconf import DictConfig, ListConfig

from hmt_core.config.schema import handover_value
from hmt_core.errors import ConfigError
from hmt_core.models.checkpoint import load_handover_fit, load_models
from hmt_core.models.dispatcher import Dispatcher, SingleServant, set_smoothing
from hmt_core.sim.generate import resolve_tracks
from hmt_core.sim.setup import SimSetup
from hmt_core.sim.track import find_track_file
from hmt_core.tasks import DIRECTIONS, get_tasks

from .closed_loop import _json_ready, run_closed_loop

COLUMNS = ("track", "pilot", "direction", "laps_clean", "laps", "cones_moved", "task_accuracy", "steering_mse")


def track_list(value, data_dir=".") -> list[str]:
    """``tracks=`` as a list of names/paths: a list of bundled names, track files and generated sets
    (``{generated: n, seed: s}``, written under ``<data_dir>/tracks`` once: `resolve_tracks`), or a
    comma-separated string; one line when it is none of these."""
    if isinstance(value, str) and "," in value:
        value = [v.strip() for v in value.split(",") if v.strip()]
    items = resolve_tracks(value, data_dir, "tracks") if isinstance(value, (ListConfig, list, tuple, str)) else []
    if not items:
        raise ConfigError(f"tracks: must be a list of bundled track names or track files, got {value!r}")
    return items


def load_tracks(specs: list[str], vehicle: str = "xmaxx", camera: str = "zed", tasks=None) -> list[tuple[str, Path]]:
    """[(unique label, file)] for each track, every one loaded and checked first (one line naming the
    file when one is bad)."""
    out, seen = [], {}
    for spec in specs:
        path = find_track_file(spec)
        setup = SimSetup.create(path, vehicle, camera, tasks=tasks)  # validator + drivability
        name = setup.track.name
        seen[name] = seen.get(name, 0) + 1
        out.append((name if seen[name] == 1 else f"{name}_{seen[name]}", path))
    return out


def _pilots(cfg: DictConfig, tasks) -> dict:
    ckpts = Path(str(cfg.checkpoints))
    hierarchy = [cfg.classifier, *tasks.servants()]
    names = hierarchy + ([cfg.baseline] if cfg.baseline else [])
    models = load_models(ckpts, names)
    set_smoothing(models, cfg.get("smoothing"))
    dispatcher = Dispatcher.from_registry(models, classifier=cfg.classifier, tasks=tasks)
    w = handover_value(cfg.get("handover"), allow_auto=True)
    dispatcher.handover = load_handover_fit(ckpts, hierarchy)["chosen"] if w == "auto" else w
    pilots = {"hierarchical": dispatcher}
    if cfg.baseline and cfg.closed_loop.baseline:
        pilots["pilotnet"] = SingleServant(models[cfg.baseline], throttle=float(cfg.baseline_throttle))
    return pilots


def _finite(v):
    return None if v is None or not math.isfinite(float(v)) else float(v)


def benchmark_tracks(cfg: DictConfig, out: Path, tasks=None) -> dict:
    """Drive the checkpoints of an evaluate config on ``cfg.tracks``; returns {rows, tracks, runs, json,
    table} (also ``<out>/tracks.json`` and ``<out>/tracks.md``)."""
    tasks = tasks if tasks is not None else get_tasks().with_servants(cfg.get("servants"))
    c = cfg.closed_loop
    laps = int(c.laps)
    if laps < 1:
        raise ConfigError(f"closed_loop.laps: must be >= 1, got {laps}")
    directions = tuple(str(d) for d in c.directions)
    if not directions or any(d not in DIRECTIONS for d in directions):
        raise ConfigError(f"closed_loop.directions: must be a list of cw / ccw, got {list(c.directions)}")
    tracks = load_tracks(track_list(cfg.tracks, cfg.paths.data_dir), tasks=tasks)
    pilots = _pilots(cfg, tasks)
    out.mkdir(parents=True, exist_ok=True)
    rows, runs = [], {}
    for label, path in tracks:
        for pname, pilot in pilots.items():
            res = run_closed_loop(pilot, track=path, laps=laps, directions=directions, out_dir=out / label / pname,
                                  seed=int(c.seed), video=bool(c.video) and pname == "hierarchical", tasks=tasks,
                                  name=pname, randomize=bool(c.get("randomize", False)))
            runs.setdefault(label, {})[pname] = res["json"]
            for d in directions:
                r = res["directions"][d]
                rows.append({"track": label, "pilot": pname, "direction": d,
                             "laps_clean": int(sum(lp["clean"] for lp in r["laps"] if lp["lap"] < laps)),
                             "laps": laps, "laps_completed": int(r["laps_completed"]),
                             "cones_moved": int(r["cones_moved"]),
                             "off_track_events": int(r["off_track_events"]),
                             "task_accuracy": _finite(r["task_accuracy"]) if pname == "hierarchical" else None,
                             "steering_mse": _finite(r["steering_mse"]), "stopped": r["stopped"]})
    res = {"checkpoints": str(cfg.checkpoints), "laps": laps, "directions": list(directions), "seed": int(c.seed),
           "randomize": bool(c.get("randomize", False)),
           "tracks": {label: str(path) for label, path in tracks}, "rows": rows, "runs": runs}
    res["table"] = format_tracks(res)
    res["json"] = str(out / "tracks.json")
    Path(res["json"]).write_text(json.dumps(_json_ready(res), indent=1))
    (out / "tracks.md").write_text(f"# Held-out-track benchmark\n\nCheckpoints `{cfg.checkpoints}`, {laps} lap(s) "
                                   f"per direction, seed {int(c.seed)}{', domain randomization on' if res['randomize'] else ''}.\n\n{markdown_table(res)}\n")
    return res


def _fmt(v, spec: str, scale: float = 1.0) -> str:
    return "-" if v is None else format(v * scale, spec)


def markdown_table(res: dict) -> str:
    head = "| track | pilot | direction | laps clean | cones moved | MCN accuracy | steering MSE vs expert |"
    lines = [head, "|---|---|---|---:|---:|---:|---:|"]
    for r in res["rows"]:
        lines.append(f"| {r['track']} | {r['pilot']} | {r['direction']} | {r['laps_clean']}/{r['laps']} | "
                     f"{r['cones_moved']} | {_fmt(r['task_accuracy'], '.1f', 100)}"
                     f"{'%' if r['task_accuracy'] is not None else ''} | {_fmt(r['steering_mse'], '.1f')} |")
    return "\n".join(lines)


def format_tracks(res: dict) -> str:
    """The benchmark as the plain table `hmt evaluate tracks=[...]` prints: one row per track, pilot and
    direction."""
    w = max([5, *(len(r["track"]) for r in res["rows"])])
    lines = [f"{'track':<{w}}  {'pilot':<12}  dir  laps clean  cones  MCN acc  steering MSE vs expert"]
    for r in res["rows"]:
        acc = "-" if r["task_accuracy"] is None else f"{100 * r['task_accuracy']:.1f}%"
        lines.append(f"{r['track']:<{w}}  {r['pilot']:<12}  {r['direction']:<3}  {r['laps_clean']:>4}/{r['laps']:<5}  "
                     f"{r['cones_moved']:>5}  {acc:>7}  {_fmt(r['steering_mse'], '.1f'):>8}"
                     + (f"  ({r['stopped']})" if r["stopped"] != "laps done" else ""))
    return "\n".join(lines)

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
``closed_loop.zone_routed=true`` adds pilot ``zone_routed``: the hierarchy's servants (handover, filter,
low-pass) routed by each frame's true zone, at that task's throttle, as a perfect MCN would route them. Where
it drives a track clean that the hierarchy does not, the MCN lost it; where it fails too, the servants did.
"""
from __future__ import annotations

import json
import math
import os
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

from hmt_core.config.schema import handover_value, task_filter_value
from hmt_core.errors import ConfigError
from hmt_core.models.checkpoint import load_handover_fit, load_models, load_task_filter_fit
from hmt_core.models.dispatcher import Dispatcher, SingleServant, set_smoothing
from hmt_core.sim.generate import resolve_tracks
from hmt_core.sim.setup import SimSetup
from hmt_core.sim.track import find_track_file
from hmt_core.tasks import DIRECTIONS, get_tasks

from .closed_loop import ZoneRouted, _json_ready, run_closed_loop

ROUTED = ("hierarchical", "zone_routed")  # the pilots that name a task (PilotNet names none)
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
    f = task_filter_value(cfg.get("task_filter"), allow_auto=True)
    dispatcher.task_filter = load_task_filter_fit(ckpts, hierarchy)["chosen"] if f == "auto" else f
    pilots = {"hierarchical": dispatcher}
    if cfg.closed_loop.get("zone_routed"):  # a perfect MCN: the same servants on the true zone, its task's throttle
        pilots["zone_routed"] = ZoneRouted(dispatcher)
    if cfg.baseline and cfg.closed_loop.baseline:
        pilots["pilotnet"] = SingleServant(models[cfg.baseline], throttle=float(cfg.baseline_throttle))
    return pilots


def _finite(v):
    return None if v is None or not math.isfinite(float(v)) else float(v)


def _drive_track(cfg: DictConfig, tasks, pilots: dict, label: str, path, out: Path) -> dict:
    """{pilot: run_closed_loop's result} of one track."""
    c = cfg.closed_loop
    return {pname: run_closed_loop(pilot, track=path, laps=int(c.laps), directions=tuple(str(d) for d in c.directions),
                                   out_dir=out / label / pname, seed=int(c.seed),
                                   video=bool(c.video) and pname == "hierarchical", tasks=tasks, name=pname,
                                   randomize=bool(c.get("randomize", False)))
            for pname, pilot in pilots.items()}


_WORKER: dict = {}  # a worker process's config, tasks and pilots (loaded once per process)


def _worker_init(cfg_yaml: str, threads: int) -> None:
    torch.set_num_threads(threads)
    cfg = OmegaConf.create(cfg_yaml)
    tasks = get_tasks().with_servants(cfg.get("servants"))
    _WORKER.update(cfg=cfg, tasks=tasks, pilots=_pilots(cfg, tasks))


def _worker_track(label: str, path: str, out: str) -> dict:
    w = _WORKER
    return {p: r["json"] for p, r in _drive_track(w["cfg"], w["tasks"], w["pilots"], label, path, Path(out)).items()}


def benchmark_tracks(cfg: DictConfig, out: Path, tasks=None) -> dict:
    """Drive the checkpoints of an evaluate config on ``cfg.tracks``; returns {rows, tracks, runs, json,
    table, overall} (also ``<out>/tracks.json`` and ``<out>/tracks.md``). ``closed_loop.workers`` > 1 drives
    that many tracks at once, each in its own process (the same runs: every run is seeded on its own)."""
    tasks = tasks if tasks is not None else get_tasks().with_servants(cfg.get("servants"))
    c = cfg.closed_loop
    laps = int(c.laps)
    if laps < 1:
        raise ConfigError(f"closed_loop.laps: must be >= 1, got {laps}")
    directions = tuple(str(d) for d in c.directions)
    if not directions or any(d not in DIRECTIONS for d in directions):
        raise ConfigError(f"closed_loop.directions: must be a list of cw / ccw, got {list(c.directions)}")
    workers = c.get("workers", 1)
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ConfigError(f"closed_loop.workers: must be a number of processes >= 1, got {workers!r}")
    tracks = load_tracks(track_list(cfg.tracks, cfg.paths.data_dir), tasks=tasks)
    out.mkdir(parents=True, exist_ok=True)
    runs: dict[str, dict[str, str]] = {}
    if workers == 1 or len(tracks) == 1:
        pilots = _pilots(cfg, tasks)
        for label, path in tracks:
            runs[label] = {p: r["json"] for p, r in _drive_track(cfg, tasks, pilots, label, path, out).items()}
    else:  # spawned processes, one torch thread each of the cores there are
        threads = max(1, (os.cpu_count() or 1) // workers)
        with ProcessPoolExecutor(max_workers=min(workers, len(tracks)), mp_context=get_context("spawn"),
                                 initializer=_worker_init, initargs=(OmegaConf.to_yaml(cfg, resolve=True), threads)) as ex:
            futures = [(label, ex.submit(_worker_track, label, str(path), str(out))) for label, path in tracks]
            runs = {label: f.result() for label, f in futures}
    rows = []
    for label, _path in tracks:
        for pname, run_json in runs[label].items():
            run = json.loads(Path(run_json).read_text())
            for d in directions:
                r = run["directions"][d]
                rows.append({"track": label, "pilot": pname, "direction": d,
                             "laps_clean": int(sum(lp["clean"] for lp in r["laps"] if lp["lap"] < laps)),
                             "laps": laps, "laps_completed": int(r["laps_completed"]),
                             "cones_moved": int(r["cones_moved"]),
                             "off_track_events": int(r["off_track_events"]), "frames": int(r["frames"]),
                             "task_accuracy": _finite(r["task_accuracy"]) if pname in ROUTED else None,
                             "steering_mse": _finite(r["steering_mse"]), "stopped": r["stopped"]})
    res = {"checkpoints": str(cfg.checkpoints), "laps": laps, "directions": list(directions), "seed": int(c.seed),
           "randomize": bool(c.get("randomize", False)),
           "tracks": {label: str(path) for label, path in tracks}, "rows": rows, "runs": runs}
    res["overall"] = overall(res)
    res["table"] = format_tracks(res) + "\n\n" + "\n".join(overall_lines(res))
    res["json"] = str(out / "tracks.json")
    Path(res["json"]).write_text(json.dumps(_json_ready(res), indent=1))
    (out / "tracks.md").write_text(f"# Held-out-track benchmark\n\nCheckpoints `{cfg.checkpoints}`, {laps} lap(s) "
                                   f"per direction, seed {int(c.seed)}{', domain randomization on' if res['randomize'] else ''}.\n\n{markdown_table(res)}\n\n"
                                   + "\n".join(f"- {line}" for line in overall_lines(res)) + "\n")
    return res


def overall(res: dict) -> dict:
    """Over every track, per pilot: ``tracks_clean`` (tracks with every lap clean in every direction) of
    ``tracks``, and per direction the MCN accuracy and the steering MSE over all the frames driven (each
    track weighted by its frames), ``frames``, and the laps clean of the laps driven."""
    out: dict = {}
    for pname in dict.fromkeys(r["pilot"] for r in res["rows"]):
        mine = [r for r in res["rows"] if r["pilot"] == pname]
        clean = {}
        for r in mine:
            clean[r["track"]] = clean.get(r["track"], True) and r["laps_clean"] == r["laps"]
        per = {}
        for d in res["directions"]:
            rd = [r for r in mine if r["direction"] == d]
            n = sum(r["frames"] for r in rd)
            acc = [r for r in rd if r["task_accuracy"] is not None]
            mse = [r for r in rd if r["steering_mse"] is not None]
            per[d] = {"frames": n, "laps_clean": sum(r["laps_clean"] for r in rd), "laps": sum(r["laps"] for r in rd),
                      "task_accuracy": (sum(r["task_accuracy"] * r["frames"] for r in acc) / sum(r["frames"] for r in acc)
                                        if acc else None),
                      "steering_mse": (sum(r["steering_mse"] * r["frames"] for r in mse) / sum(r["frames"] for r in mse)
                                       if mse else None)}
        out[pname] = {"tracks": len(clean), "tracks_clean": sum(clean.values()), "directions": per}
    return out


def overall_lines(res: dict) -> list[str]:
    """`overall` as lines: one per pilot."""
    lines = []
    for pname, o in res["overall"].items():
        per = "; ".join(f"{d}: laps clean {v['laps_clean']}/{v['laps']}"
                        + (f", MCN accuracy {100 * v['task_accuracy']:.1f}%" if v["task_accuracy"] is not None else "")
                        + f", steering MSE vs expert {_fmt(v['steering_mse'], '.2f')}" for d, v in o["directions"].items())
        lines.append(f"over all {o['tracks']} tracks, {pname}: every lap clean on {o['tracks_clean']} of {o['tracks']}; "
                     + per)
    return lines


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

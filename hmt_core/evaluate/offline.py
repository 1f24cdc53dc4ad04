"""Offline scores on held-out laps: each lap's steering and routing (`score_lap`), a direction's figures
(`aggregate`), and the figures pooled over both directions (`pooled_mse`, `both_directions`).

Scoring runs the networks; everything after it is numpy on the scored laps and writes nothing (the
report draws the plots, `hmt_core.evaluate.report`).
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hmt_core.data.frames import FramesFile
from hmt_core.models.dispatcher import Dispatcher, SingleServant
from hmt_core.tasks import DIRECTIONS, TaskRegistry
from hmt_core.train.plots import confusion_matrix

# frames from the nearest zone boundary: the report's rows are [0, 5), [5, 10), [10, 20) and [20, ...)
BOUNDARY_BINS = (0, 5, 10, 20)
NEAR_BOUNDARY = 10  # the summary line's split: within 10 frames of a boundary (2/3 s at 15 fps) or not
MCN_BOUNDARY_BINS = (0, 1, 2, 5, 10)  # the MCN's misses by distance to a boundary, finer where a switch is timed
MCN_NEAR = 2  # the summary line's split for the MCN: its misses within 2 frames of a boundary


@dataclass
class LapScore:
    """One held-out lap, scored: the ground truth and every model's steering over the whole lap, and
    the MCN's class against the ground-truth zone on the frames whose zone is a registered task."""

    lap: str  # the lap file's name
    direction: str
    gt: np.ndarray  # ground-truth steering, one per frame
    zones: np.ndarray  # ground-truth zone id, one per frame
    hierarchical: np.ndarray  # the dispatcher (MCN + SRNs), frame by frame as on the car
    zone_routed: np.ndarray  # each task's SRN on its own zone's frames: what a perfect MCN would give
    pilotnet: np.ndarray | None  # the baseline over the whole lap (None without one)
    srn: dict[int, np.ndarray]  # task id -> its SRN on the frames of its zone (each run filtered from its start)
    labels: np.ndarray  # the MCN class of each frame with a registered zone ...
    predicted: np.ndarray  # ... and the dispatcher's decision there
    expert: np.ndarray | None = None  # the simulator's noise-free steering at each frame (None: not on every frame)

    @property
    def frames(self) -> int:
        return len(self.gt)

    def own(self, task_id: int) -> np.ndarray:
        """The frames of one task's zone."""
        return np.flatnonzero(self.zones == task_id)

    def row(self, tasks: TaskRegistry) -> dict[str, Any]:
        """The lap's line of ``per_lap`` in the metrics."""
        out: dict[str, Any] = {"lap": self.lap, "frames": self.frames,
                               "mcn_accuracy": float(np.mean(self.labels == self.predicted)) if self.labels.size else None,
                               "srn_mse": {t.servant: _mse(self.srn[t.id], self.gt[self.own(t.id)])
                                           for t in tasks if t.id in self.srn},
                               "hierarchical_mse": _mse(self.hierarchical, self.gt),
                               "zone_routed_mse": _mse(self.zone_routed, self.gt)}
        if self.pilotnet is not None:
            out["pilotnet_mse"] = _mse(self.pilotnet, self.gt)
        return out


def _mse(pred: np.ndarray, gt: np.ndarray) -> float:
    return float(np.mean((pred - gt) ** 2))


def zone_routed(dispatcher: Dispatcher, x, zones: np.ndarray, steering: np.ndarray) -> tuple[np.ndarray, dict]:
    """A lap's steering routed by the ground-truth zone: each task's servant on its own zone's frames (its low-pass
    restarting at each run), `steering` (the hierarchy's) on the frames of no task. Returns (that steering, {task
    id: its servant's steering on its zone's frames})."""
    routed, srn = np.array(steering, dtype=np.float32, copy=True), {}
    for t in dispatcher.tasks:
        own = np.flatnonzero(zones == t.id)
        if len(own):
            srn[t.id] = routed[own] = dispatcher.servant_lap(t.id, x, rows=own)
    return routed, srn


def score_lap(dispatcher: Dispatcher, baseline: SingleServant | None, lap: Path) -> LapScore:
    """Run the hierarchy (and the baseline) over one hmt-frames lap."""
    tasks = dispatcher.tasks
    with FramesFile(lap) as f:
        direction = f.direction
        x, gt = f.x[:], np.asarray(f.steering[:], dtype=np.float32)
        zones = np.asarray(f.zone[:], dtype=np.int64)
        expert = np.asarray(f.expert_steering, dtype=np.float32)
    if not len(expert) or np.isnan(expert).any():  # a car's recording, or frames edited before version 3
        expert = None
    run = dispatcher.run_lap(x)
    decided = dispatcher.decisions(run["probs"])  # the class chosen at each frame (after the task filter)
    labels = tasks.labels(zones)
    known = labels >= 0
    hier = run["steering"]
    pn = baseline.run_lap(x)["steering"] if baseline is not None else None
    routed, srn = zone_routed(dispatcher, x, zones, hier)
    return LapScore(lap=Path(lap).name, direction=direction, gt=gt, zones=zones, hierarchical=hier,
                    zone_routed=routed, pilotnet=pn, srn=srn, labels=labels[known], predicted=decided[known],
                    expert=expert)


def score_laps(dispatcher: Dispatcher, baseline: SingleServant | None, laps: Iterable[Path]) -> dict[str, list[LapScore]]:
    """`score_lap` for every lap, grouped by direction (`DIRECTIONS` order; laps in the order given)."""
    scores = [score_lap(dispatcher, baseline, p) for p in laps]
    by = {d: [s for s in scores if s.direction == d] for d in DIRECTIONS}
    return {d: v for d, v in by.items() if v}


@dataclass
class DirectionScore:
    """A direction's figures over its held-out laps (`aggregate`); `as_dict` is its entry of the metrics."""

    laps: list[str]
    frames: int
    confusion: np.ndarray  # rows: true class, columns: the dispatcher's
    mcn_accuracy: float
    srn_mse: dict[str, float]  # servant -> MSE on the frames of its zone
    srn_frames: dict[str, int]
    hierarchical_mse: float
    zone_routed_mse: float
    by_boundary: list[dict]
    mcn_by_boundary: list[dict]
    per_lap: list[dict]
    pilotnet_mse: float | None = None  # the PilotNet figures: None without a baseline
    pilotnet_zone_mse: dict[str, float] | None = None
    lap_difference: dict | None = None
    vs_expert: dict | None = None  # the same figures against the noise-free expert (`against_expert`), where known

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"laps": self.laps, "mcn_accuracy": self.mcn_accuracy, "confusion": self.confusion.tolist(),
                               "srn_mse": self.srn_mse, "srn_frames": self.srn_frames, "per_lap": self.per_lap}
        if self.pilotnet_zone_mse is not None:
            out["pilotnet_zone_mse"] = self.pilotnet_zone_mse
        out.update(hierarchical_mse=self.hierarchical_mse, zone_routed_mse=self.zone_routed_mse)
        if self.pilotnet_mse is not None:
            out.update(pilotnet_mse=self.pilotnet_mse, lap_difference=self.lap_difference)
        out.update(frames=self.frames, by_boundary=self.by_boundary, mcn_by_boundary=self.mcn_by_boundary)
        if self.vs_expert is not None:
            out["vs_expert"] = self.vs_expert
        return out


def against_expert(laps: list[LapScore], tasks: TaskRegistry) -> dict | None:
    """The whole-lap and per-zone MSE against the simulator's noise-free expert instead of the recorded
    steering (which carries the driver's noise and lag; docs/training.md): ``hierarchical_mse``,
    ``zone_routed_mse``, ``srn_mse`` and, with a baseline, ``pilotnet_mse`` and ``pilotnet_zone_mse``. None
    unless every lap carries it (simulated laps from hmt-frames version 3 on)."""
    if not laps or any(s.expert is None for s in laps):
        return None
    e = np.concatenate([s.expert for s in laps])
    out: dict[str, Any] = {"hierarchical_mse": _mse(np.concatenate([s.hierarchical for s in laps]), e),
                           "zone_routed_mse": _mse(np.concatenate([s.zone_routed for s in laps]), e), "srn_mse": {}}
    has_pn = all(s.pilotnet is not None for s in laps)
    if has_pn:
        out["pilotnet_mse"] = _mse(np.concatenate([s.pilotnet for s in laps]), e)
        out["pilotnet_zone_mse"] = {}
    for t in tasks:
        mine = [s for s in laps if t.id in s.srn]
        if not mine:
            continue
        et = np.concatenate([s.expert[s.own(t.id)] for s in mine])
        out["srn_mse"][t.servant] = _mse(np.concatenate([s.srn[t.id] for s in mine]), et)
        if has_pn:
            out["pilotnet_zone_mse"][t.servant] = _mse(np.concatenate([s.pilotnet[s.own(t.id)] for s in mine]), et)
    return out


def aggregate(laps: list[LapScore], tasks: TaskRegistry) -> DirectionScore:
    """One direction's figures from its scored laps: each over the frames of all of them together."""
    cm = confusion_matrix(np.concatenate([s.labels for s in laps]), np.concatenate([s.predicted for s in laps]),
                          len(tasks))
    srn_mse, srn_frames, pn_zone = {}, {}, {}
    for t in tasks:
        mine = [s for s in laps if t.id in s.srn]
        if not mine:
            continue
        yt = np.concatenate([s.gt[s.own(t.id)] for s in mine])
        srn_mse[t.servant] = float(np.mean((yt - np.concatenate([s.srn[t.id] for s in mine])) ** 2))
        srn_frames[t.servant] = len(yt)
        if all(s.pilotnet is not None for s in mine):  # PilotNet's whole-lap steering on the same frames
            pn_zone[t.servant] = _mse(np.concatenate([s.pilotnet[s.own(t.id)] for s in mine]), yt)
    gt = np.concatenate([s.gt for s in laps])
    series = {"hierarchical": np.concatenate([s.hierarchical for s in laps])}
    if all(s.pilotnet is not None for s in laps):
        series["pilotnet"] = np.concatenate([s.pilotnet for s in laps])
    series["zone_routed"] = np.concatenate([s.zone_routed for s in laps])
    per_lap = [s.row(tasks) for s in laps]
    has_pn = "pilotnet" in series
    known = [tasks.labels(s.zones) >= 0 for s in laps]
    mcn_bands = mcn_by_boundary(np.concatenate([boundary_distance(s.zones)[k] for s, k in zip(laps, known)]),
                                np.concatenate([s.labels for s in laps]), np.concatenate([s.predicted for s in laps]),
                                np.concatenate([tasks.labels(across_boundary(s.zones))[k] for s, k in zip(laps, known)]))
    return DirectionScore(
        laps=[s.lap for s in laps], frames=len(gt), confusion=cm, mcn_accuracy=float(np.trace(cm) / max(1, cm.sum())),
        srn_mse=srn_mse, srn_frames=srn_frames, hierarchical_mse=_mse(series["hierarchical"], gt),
        zone_routed_mse=_mse(series["zone_routed"], gt),
        by_boundary=mse_by_boundary(np.concatenate([boundary_distance(s.zones) for s in laps]), gt, series),
        mcn_by_boundary=mcn_bands, per_lap=per_lap, pilotnet_mse=_mse(series["pilotnet"], gt) if has_pn else None,
        pilotnet_zone_mse=pn_zone if has_pn else None, lap_difference=lap_difference(per_lap) if has_pn else None,
        vs_expert=against_expert(laps, tasks))


def offline_metrics(scores: Mapping[str, list[LapScore]], tasks: TaskRegistry) -> dict[str, Any]:
    """The metrics of scored laps (`score_laps`): ``directions`` (each `aggregate`'s `as_dict`) and,
    with both directions, ``both_directions``."""
    res: dict[str, Any] = {"directions": {d: aggregate(laps, tasks).as_dict() for d, laps in scores.items()}}
    if len(res["directions"]) > 1:
        res["both_directions"] = both_directions(res["directions"])
    return res


def _nearest_change(zones: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(the first frame of the run after the nearest zone change, the frames to that change) for each frame of
    a lap: the two frames either side of a change are at 0, ties go to the earlier change; None for one zone."""
    z = np.asarray(zones)
    first = np.flatnonzero(np.diff(z) != 0) + 1  # the first frame of each new run
    if not len(first):
        return None
    i = np.arange(len(z))[:, None]
    dist = np.where(i >= first[None], i - first[None], first[None] - 1 - i)
    k = np.argmin(dist, axis=1)
    return first[k], dist[np.arange(len(z)), k].astype(np.int64)


def boundary_distance(zones: np.ndarray) -> np.ndarray:
    """Frames from each frame of a lap to the nearest zone change: the two frames either side of a
    change are at 0, the next ones out at 1; a lap of one zone is ``len(zones)`` frames from any."""
    near = _nearest_change(zones)
    return np.full(len(zones), len(zones), dtype=np.int64) if near is None else near[1]


def across_boundary(zones: np.ndarray) -> np.ndarray:
    """For each frame of a lap, the zone on the other side of its nearest zone change (the frame's own zone
    for a lap of one zone); ties, as in `boundary_distance`, go to the earlier change."""
    z = np.asarray(zones)
    near = _nearest_change(z)
    if near is None:
        return z.copy()
    nxt = near[0]
    return np.where(np.arange(len(z)) >= nxt, z[nxt - 1], z[nxt])


def mcn_by_boundary(dist: np.ndarray, labels: np.ndarray, predicted: np.ndarray, across: np.ndarray) -> list[dict]:
    """The MCN's decisions by distance to the nearest zone boundary, over the frames with a task's zone: each
    `MCN_BOUNDARY_BINS` band's frames, misses and accuracy, its share of all the misses, and how many of its
    misses name the task across that boundary (`across`: its class at each frame; near the boundary such a miss
    is a switch made early or late)."""
    wrong = predicted != labels
    edges = [*MCN_BOUNDARY_BINS, None]
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (dist >= lo) & (dist < hi) if hi is not None else dist >= lo
        n, miss = int(sel.sum()), int(wrong[sel].sum())
        rows.append({"from": lo, "to": hi, "frames": n, "misses": miss,
                     "accuracy": 1.0 - miss / n if n else None, "share": miss / max(1, int(wrong.sum())),
                     "across": int((wrong & sel & (predicted == across)).sum())})
    return rows


def mse_by_boundary(dist: np.ndarray, gt: np.ndarray, series: dict[str, np.ndarray]) -> list[dict]:
    """Each series' MSE over the frames of each `BOUNDARY_BINS` band of distance to a zone boundary,
    and each band's share of the whole-lap MSE (its squared errors over all frames: the shares add up
    to the whole-lap MSE, so the bands say where a gap between two series comes from)."""
    edges = [*BOUNDARY_BINS, None]
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (dist >= lo) & (dist < hi) if hi is not None else dist >= lo
        row: dict[str, Any] = {"from": lo, "to": hi, "frames": int(sel.sum())}
        for name, pred in series.items():
            err = (pred[sel] - gt[sel]) ** 2
            row[f"{name}_mse"] = float(err.mean()) if sel.any() else None
            row[f"{name}_share"] = float(err.sum() / max(1, len(gt)))
        rows.append(row)
    return rows


def near_boundary(dres: Mapping, name: str) -> tuple[float | None, float | None]:
    """(MSE within `NEAR_BOUNDARY` frames of a zone boundary, MSE elsewhere) of one series of a direction."""
    parts = {True: [0.0, 0], False: [0.0, 0]}
    for b in dres.get("by_boundary", []):
        if b.get(f"{name}_mse") is None:
            continue
        near = b["to"] is not None and b["to"] <= NEAR_BOUNDARY
        parts[near][0] += b[f"{name}_mse"] * b["frames"]
        parts[near][1] += b["frames"]
    return tuple(parts[k][0] / parts[k][1] if parts[k][1] else None for k in (True, False))


def lap_difference(per_lap: list[dict]) -> dict | None:
    """Hierarchical minus PilotNet lap by lap (None without PilotNet): ``mean``, the frame-weighted mean
    of the per-lap differences (which is the whole-lap ``hierarchical_mse - pilotnet_mse``); ``se``, its
    standard error from the spread of the per-lap differences (sd / sqrt(laps); None for one lap);
    ``ahead``, the laps on which the hierarchical model has the lower MSE, of ``laps``."""
    rows = [r for r in per_lap if r.get("pilotnet_mse") is not None]
    if not rows:
        return None
    d = np.array([r["hierarchical_mse"] - r["pilotnet_mse"] for r in rows])
    w = np.array([r["frames"] for r in rows], dtype=np.float64)
    return {"mean": float((d * w).sum() / w.sum()), "se": float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else None,
            "ahead": int((d < 0).sum()), "laps": len(d)}


def pooled_mse(directions: Mapping[str, Mapping], key: str = "hierarchical_mse") -> float:
    """The whole-lap MSE over every held-out lap of the directions given (the metrics' ``directions``):
    one MSE over all their frames, i.e. each direction's `key` weighted by its frames."""
    return sum(r[key] * r["frames"] for r in directions.values()) / sum(r["frames"] for r in directions.values())


def both_directions(dirs: Mapping[str, Mapping]) -> dict:
    """The whole-lap figures over every held-out lap of both directions: ``frames``, `pooled_mse` of the
    hierarchical model and of PilotNet, and `lap_difference` over all laps."""
    out = {"frames": sum(r["frames"] for r in dirs.values()), "laps": sum(len(r["per_lap"]) for r in dirs.values()),
           "hierarchical_mse": pooled_mse(dirs, "hierarchical_mse")}
    if all("pilotnet_mse" in r for r in dirs.values()):
        out["pilotnet_mse"] = pooled_mse(dirs, "pilotnet_mse")
        out["lap_difference"] = lap_difference([x for r in dirs.values() for x in r["per_lap"]])
    return out

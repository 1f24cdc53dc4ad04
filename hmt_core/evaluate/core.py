"""`python -m hmt_core.evaluate checkpoints=DIR`: the paper's evaluation on held-out laps.

For each driving direction (clockwise, counter-clockwise) of the held-out test laps:
1. the MCN's confusion matrix (PNG and numbers; the paper's confusion-matrix figure);
2. each SRN's MSE on the frames of its own zone, with predicted against ground-truth steering over
   sequential frames (the paper's SRN sample-prediction figures, one per direction);
3. whole-lap steering of the hierarchical model (MCN + SRNs, `Dispatcher.run_lap`) against the ground
   truth and against PilotNet trained on the same laps, with both MSEs (the multi-task figure), and
   the same whole lap with the ground-truth zone choosing the SRN (``zone_routed_mse``: what a
   perfect MCN would give, so the gap to ``hierarchical_mse`` is what the MCN's routing costs);
4. closed-loop driving on the simulator in both directions: laps, cones moved, steering against the
   expert (the paper's test-drive figure; `hmt_core.evaluate.closed_loop`), for the hierarchical model and
   for PilotNet.
The report also sets each SRN against PilotNet on the frames of the SRN's zone (``pilotnet_zone_mse``,
with each zone's share of the whole-lap difference: which servant a gap to PilotNet is in); gives
steps 1-3's figures lap by lap (``per_lap`` in ``metrics.json``): a direction's MSE can be one bad
lap, and the per-lap differences give the whole-lap difference to PilotNet a standard error and a count
of laps won (``lap_difference``); and the whole-lap MSEs by each frame's distance to the nearest zone boundary
(``by_boundary``): where a servant hands over to the next is where a hierarchy of zone specialists is
weakest, and this table says how much of the gap to PilotNet lies there. The whole-lap figures are
also pooled over both directions (``both_directions``). ``handover=auto`` fits the dispatcher's
handover on the validation laps first (`set_handover`). Everything lands in a
report folder (``report.md`` with the PNGs, the MP4, ``metrics.json``) and in an MLflow run.
`evaluate(cfg)` is the library entry the demo calls.
"""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, open_dict

from hmt_core.models.checkpoint import load_models, read_checkpoint_meta
from hmt_core.models.dispatcher import Dispatcher, SingleServant, handover_value, set_smoothing
from hmt_core.data.frames import FramesFile
from hmt_core.tasks import get_tasks
from hmt_core.train.plots import _plt, confusion_matrix, plot_confusion, plot_predictions, save_figure

log = logging.getLogger(__name__)
DIRECTIONS = ("cw", "ccw")
# frames from the nearest zone boundary: the report's rows are [0, 5), [5, 10), [10, 20) and [20, ...)
BOUNDARY_BINS = (0, 5, 10, 20)
NEAR_BOUNDARY = 10  # the summary line's split: within 10 frames of a boundary (2/3 s at 15 fps) or not


def boundary_distance(zones: np.ndarray) -> np.ndarray:
    """Frames from each frame of a lap to the nearest zone change: the two frames either side of a
    change are at 0, the next ones out at 1; a lap of one zone is ``len(zones)`` frames from any."""
    z = np.asarray(zones)
    n = len(z)
    first = np.flatnonzero(np.diff(z) != 0) + 1  # the first frame of each new run
    if not len(first):
        return np.full(n, n, dtype=np.int64)
    i = np.arange(n)[:, None]
    return np.min(np.where(i >= first[None], i - first[None], first[None] - 1 - i), axis=1).astype(np.int64)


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


def both_directions(dirs: dict) -> dict:
    """The whole-lap figures over every held-out lap of both directions: ``frames``, the frame-weighted
    ``hierarchical_mse`` and ``pilotnet_mse`` (as one pooled MSE), and `lap_difference` over all laps."""
    frames = sum(r["frames"] for r in dirs.values())
    out = {"frames": frames, "laps": sum(len(r["per_lap"]) for r in dirs.values()),
           "hierarchical_mse": sum(r["hierarchical_mse"] * r["frames"] for r in dirs.values()) / frames}
    if all("pilotnet_mse" in r for r in dirs.values()):
        out["pilotnet_mse"] = sum(r["pilotnet_mse"] * r["frames"] for r in dirs.values()) / frames
        out["lap_difference"] = lap_difference([x for r in dirs.values() for x in r["per_lap"]])
    return out


def _difference_text(r: dict) -> str | None:
    """'+0.25 ± 0.56 (one standard error over 8 laps); the hierarchical model ahead on 3 of 8 laps'."""
    ld = r.get("lap_difference")
    if not ld:
        return None
    se = f" ± {ld['se']:.2f} (one standard error over {ld['laps']} laps)" if ld["se"] is not None else ""
    return f"{ld['mean']:+.2f}{se}; the hierarchical model ahead on {ld['ahead']} of {ld['laps']} lap" + "s" * (ld["laps"] > 1)


def _split_laps(cfg: DictConfig, split: int) -> list[Path]:
    from hmt_core.train.laps import frames_files, split_data

    with open_dict(cfg):
        cfg.setdefault("trainer", {})
        cfg.trainer.setdefault("progress", True)
    return split_data(cfg, frames_files(cfg))[split]


def test_laps(cfg: DictConfig) -> list[Path]:
    """The held-out test laps of the data config: the same split training made (base laps play no part)."""
    return _split_laps(cfg, 2)


def val_laps(cfg: DictConfig) -> list[Path]:
    """The validation laps of the same split (each model's kept epoch and low-pass; ``handover=auto``)."""
    return _split_laps(cfg, 1)


def set_handover(dispatcher: Dispatcher, value, cfg: DictConfig, checkpoints: Path | None = None,
                 names: list[str] = ()) -> dict | None:
    """Apply a config's ``handover`` to `dispatcher`: a number of frames, or ``auto``: the value of
    `HANDOVER_GRID` with the lowest whole-lap MSE on the data config's validation laps (the laps that
    chose each model's kept epoch and low-pass; never the test laps). With `checkpoints` (the folder of
    the hierarchy's models `names`) the fit is saved there (``handover.json``), and laps with no
    validation split (another simulator seed, all held out) use the saved fit. Returns the fit, or None."""
    from hmt_core.models.checkpoint import load_handover_fit, save_handover_fit

    w = handover_value(value, allow_auto=True)
    if w != "auto":
        dispatcher.handover = w
        return None
    laps = val_laps(cfg)
    if not laps:
        if checkpoints is None:
            from hmt_core.errors import ConfigError

            raise ConfigError("handover=auto fits the handover on the validation laps, and the data config has none "
                              "(data.val_laps_per_direction=0): give a number of frames")
        fit = load_handover_fit(checkpoints, list(names))
        dispatcher.handover = fit["chosen"]
        log.info("handover=auto: %d frames, as fitted on %d validation laps (%s)", dispatcher.handover,
                 len(fit.get("laps") or []), Path(checkpoints) / "handover.json")
        return fit

    def read():
        for lap in laps:
            with FramesFile(lap) as f:
                yield f.x[:], np.asarray(f.steering[:], dtype=np.float32)

    dispatcher.handover, mse = dispatcher.fit_handover(read())
    log.info("handover=auto: %d frames (whole-lap MSE on %d validation laps: %s)", dispatcher.handover, len(laps),
             ", ".join(f"{k} {v:.3f}" for k, v in mse.items()))
    fit = {"chosen": dispatcher.handover, "mse": mse, "laps": [p.name for p in laps]}
    if checkpoints is not None:
        save_handover_fit(checkpoints, list(names), fit)
    return fit


def plot_lap(gt: np.ndarray, series: dict[str, np.ndarray], zones: np.ndarray, tasks, path: Path, title: str) -> Path:
    """Whole-lap steering: ground truth, each model, and the ground-truth zone as a coloured band."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 3.6))
    x = np.arange(len(gt))
    for t in tasks:
        m = zones == t.id
        if m.any():
            ax.fill_between(x, -105, -95, where=m, color=t.color, alpha=0.6, step="mid", label=f"zone {t.id} {t.name}")
    ax.plot(x, gt, color="black", lw=1.2, label="ground truth")
    colors = ["tab:red", "tab:blue", "tab:green"]
    for (name, y), c in zip(series.items(), colors):
        ax.plot(x, y, color=c, lw=1.0, alpha=0.85, label=f"{name} (MSE {np.mean((y - gt) ** 2):.1f})")
    ax.set_ylim(-106, 105)
    ax.set_xlabel("frame")
    ax.set_ylabel("steering")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right", fontsize=7, ncol=3)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def _direction(path: Path) -> str:
    with FramesFile(path) as f:
        return f.direction


def offline_metrics(dispatcher: Dispatcher, baseline: SingleServant | None, laps: list[Path], out: Path) -> dict:
    """Steps 1-3 of the module docstring for every held-out lap, grouped by direction."""
    tasks = dispatcher.tasks
    lut = tasks.label_map()
    res: dict[str, Any] = {"directions": {}}
    cms, srn_series = {}, {d: {} for d in DIRECTIONS}
    for d in DIRECTIONS:
        lap_files = [p for p in laps if _direction(p) == d]
        if not lap_files:
            continue
        y_cls, p_cls = [], []
        zone_true = {t.id: [] for t in tasks}
        zone_pred = {t.id: [] for t in tasks}
        zone_base = {t.id: [] for t in tasks}  # PilotNet's whole-lap steering on the same frames
        whole = {"gt": [], "hierarchical": [], "pilotnet": [], "zone_routed": [], "dist": []}
        per_lap = []
        first_lap_plot = None
        for lap in lap_files:
            with FramesFile(lap) as f:
                x, gt = f.x[:], np.asarray(f.steering[:], dtype=np.float32)
                zones = np.asarray(f.zone[:], dtype=np.int64)
            run = dispatcher.run_lap(x)  # the hierarchical model, frame by frame as on the car
            pred_cls = np.array([dispatcher.decide(p) for p in run["probs"]])
            known = (zones >= 0) & (zones < len(lut)) & (lut[np.clip(zones, 0, len(lut) - 1)] >= 0)
            y_cls.append(lut[zones[known]])
            p_cls.append(pred_cls[known])
            hier = run["steering"]
            pn = baseline.run_lap(x)["steering"] if baseline is not None else None
            routed = hier.copy()  # the SRN of the ground-truth zone at every frame: what a perfect MCN would give
            lap_res: dict[str, Any] = {"lap": Path(lap).name, "frames": len(gt),
                                       "mcn_accuracy": float(np.mean(y_cls[-1] == p_cls[-1])) if known.any() else None,
                                       "srn_mse": {}, "hierarchical_mse": float(np.mean((hier - gt) ** 2))}
            for t in tasks:  # each SRN on its own zone's frames (each run of them filtered from its start)
                own = np.flatnonzero(zones == t.id)
                if len(own):
                    zone_true[t.id].append(gt[own])
                    zone_pred[t.id].append(dispatcher.servant_lap(t.id, x, rows=own))
                    lap_res["srn_mse"][t.servant] = float(np.mean((zone_pred[t.id][-1] - gt[own]) ** 2))
                    routed[own] = zone_pred[t.id][-1]
                    if pn is not None:
                        zone_base[t.id].append(pn[own])
            lap_res["zone_routed_mse"] = float(np.mean((routed - gt) ** 2))
            whole["gt"].append(gt)
            whole["hierarchical"].append(hier)
            whole["zone_routed"].append(routed)
            whole["dist"].append(boundary_distance(zones))
            series = {"hierarchical (MCN + SRNs)": hier}
            if pn is not None:
                whole["pilotnet"].append(pn)
                series["PilotNet"] = pn
                lap_res["pilotnet_mse"] = float(np.mean((pn - gt) ** 2))
            per_lap.append(lap_res)
            if first_lap_plot is None:
                first_lap_plot = plot_lap(gt, series, zones, tasks, out / f"whole_lap_{d}.png",
                                          f"{d}: whole-lap steering on held-out lap {Path(lap).name}")
        cm = confusion_matrix(np.concatenate(y_cls), np.concatenate(p_cls), len(tasks))
        cms[d] = cm
        dres: dict[str, Any] = {"laps": [Path(p).name for p in lap_files],
                                "mcn_accuracy": float(np.trace(cm) / max(1, cm.sum())),
                                "confusion": cm.tolist(), "srn_mse": {}, "srn_frames": {}, "per_lap": per_lap}
        for t in tasks:
            if zone_true[t.id]:
                yt, yp = np.concatenate(zone_true[t.id]), np.concatenate(zone_pred[t.id])
                dres["srn_mse"][t.servant] = float(np.mean((yt - yp) ** 2))
                dres["srn_frames"][t.servant] = len(yt)
                if zone_base[t.id]:
                    dres.setdefault("pilotnet_zone_mse", {})[t.servant] = float(
                        np.mean((np.concatenate(zone_base[t.id]) - yt) ** 2))
                srn_series[d][f"zone {t.id} {t.name} ({t.servant})"] = (yt[:400], yp[:400])
        gt_all = np.concatenate(whole["gt"])
        dres["hierarchical_mse"] = float(np.mean((np.concatenate(whole["hierarchical"]) - gt_all) ** 2))
        dres["zone_routed_mse"] = float(np.mean((np.concatenate(whole["zone_routed"]) - gt_all) ** 2))
        if whole["pilotnet"]:
            dres["pilotnet_mse"] = float(np.mean((np.concatenate(whole["pilotnet"]) - gt_all) ** 2))
            dres["lap_difference"] = lap_difference(per_lap)
        dres["frames"] = len(gt_all)
        dres["by_boundary"] = mse_by_boundary(np.concatenate(whole["dist"]), gt_all,
                                              {k: np.concatenate(whole[k]) for k in ("hierarchical", "pilotnet",
                                                                                     "zone_routed") if whole[k]})
        res["directions"][d] = dres
        if srn_series[d]:
            plot_predictions(srn_series[d], out / f"srn_predictions_{d}.png",
                             title=f"SRNs on their own zones, held-out {d} laps (sequential frames)")
    if len(res["directions"]) > 1:
        res["both_directions"] = both_directions(res["directions"])
    names = [t.name for t in tasks]
    plot_confusion(cms, names, out / "confusion_matrix.png", title="MCN on held-out laps")
    (out / "confusion_matrix.json").write_text(json.dumps({"classes": names, **{d: cm.tolist() for d, cm in cms.items()}}))
    return res


def closed_loop(pilots: dict, cfg: DictConfig, out: Path) -> dict:
    from .closed_loop import run_closed_loop

    c = cfg.closed_loop
    results = {}
    for name, pilot in pilots.items():
        d = out / f"closed_loop_{name}"
        results[name] = run_closed_loop(pilot, track=str(c.track), laps=int(c.laps), directions=tuple(c.directions),
                                        out_dir=d, seed=int(c.seed), video=bool(c.video) and name == "hierarchical")
    return results


def _per_lap_table(res: dict, tasks) -> list[str]:
    """The summary's figures lap by lap: how much of a direction's MSE one lap carries."""
    rows = [(d, r) for d, dr in res["directions"].items() for r in dr.get("per_lap", [])]
    if not rows:
        return []
    def f(v, pct=False):
        return "-" if v is None else (f"{100 * v:.1f}%" if pct else f"{v:.2f}")
    lines = ["", "## Per held-out lap", "",
             "The summary's figures for each lap: a direction's MSE is the frame-weighted mean of its laps'.", "",
             "| direction | lap | frames | MCN accuracy | " + " | ".join(t.servant + " MSE" for t in tasks)
             + " | hierarchical whole-lap MSE | PilotNet whole-lap MSE | ground-truth routing |",
             "|---|---|---:|---:|" + "---:|" * len(tasks) + "---:|---:|---:|"]
    for d, r in rows:
        srn = " | ".join(f(r["srn_mse"].get(t.servant)) for t in tasks)
        lines.append(f"| {d} | {r['lap']} | {r['frames']} | {f(r['mcn_accuracy'], True)} | {srn} | "
                     f"{f(r['hierarchical_mse'])} | {f(r.get('pilotnet_mse'))} | {f(r.get('zone_routed_mse'))} |")
    return lines


def _boundary_table(res: dict) -> list[str]:
    """The whole-lap MSEs by distance to the nearest zone boundary (`mse_by_boundary`)."""
    rows = [(d, b) for d, dr in res["directions"].items() for b in dr.get("by_boundary", [])]
    if not rows:
        return []
    def f(v):
        return "-" if v is None else f"{v:.2f}"
    lines = ["", "## Whole lap by distance to a zone boundary", "",
             "Each band's MSE over its own frames, and in brackets its share of the whole-lap MSE (its squared "
             "errors over all of the direction's frames; a column's shares add up to its whole-lap MSE).", "",
             "| direction | frames from a boundary | frames | hierarchical | PilotNet | ground-truth routing |",
             "|---|---|---:|---:|---:|---:|"]
    for d, b in rows:
        band = f"{b['from']}-{b['to'] - 1}" if b["to"] is not None else f"{b['from']}+"
        cells = [f"{f(b.get(k + '_mse'))} ({f(b.get(k + '_share'))})" if k + "_mse" in b else "-"
                 for k in ("hierarchical", "pilotnet", "zone_routed")]
        lines.append(f"| {d} | {band} | {b['frames']} | " + " | ".join(cells) + " |")
    return lines


def near_boundary(dres: dict, name: str) -> tuple[float | None, float | None]:
    """(MSE within `NEAR_BOUNDARY` frames of a zone boundary, MSE elsewhere) of one series of a direction."""
    parts = {True: [0.0, 0], False: [0.0, 0]}
    for b in dres.get("by_boundary", []):
        if b.get(f"{name}_mse") is None:
            continue
        near = b["to"] is not None and b["to"] <= NEAR_BOUNDARY
        parts[near][0] += b[f"{name}_mse"] * b["frames"]
        parts[near][1] += b["frames"]
    return tuple(parts[k][0] / parts[k][1] if parts[k][1] else None for k in (True, False))


def _zone_table(res: dict, tasks) -> list[str]:
    """Each SRN against PilotNet on the frames of its zone; the last column is the difference weighted
    by the zone's share of the direction's frames, so a direction's column adds up to the ground-truth
    routing's whole-lap MSE minus PilotNet's (every frame labelled): which servant the gap is in."""
    rows = [(d, t, r) for d, r in res["directions"].items() for t in tasks if t.servant in r.get("pilotnet_zone_mse", {})]
    if not rows:
        return []
    lines = ["", "## Each SRN against PilotNet on its zone", "",
             "| direction | zone | frames | SRN MSE | PilotNet MSE | share of the whole-lap difference |",
             "|---|---|---:|---:|---:|---:|"]
    for d, t, r in rows:
        srn, pn, n = r["srn_mse"][t.servant], r["pilotnet_zone_mse"][t.servant], r["srn_frames"][t.servant]
        lines.append(f"| {d} | {t.id} {t.name} ({t.servant}) | {n} | {srn:.2f} | {pn:.2f} | "
                     f"{(srn - pn) * n / r['frames']:+.2f} |")
    return lines


def write_report(out: Path, res: dict, tasks) -> Path:
    lines = ["# hmt evaluation report", "", f"Generated {time.strftime('%Y-%m-%d %H:%M:%S')}; checkpoints "
             f"`{res['checkpoints']}`; held-out laps: {sum(len(v['laps']) for v in res['directions'].values())}.", ""]
    if res.get("base_laps"):
        lines += ["Laps each model trained on: " + ", ".join(f"{n} {k}" for n, k in res["base_laps"].items()) + ".", ""]
    if res.get("smoothing"):
        lines += ["Steering low-pass of each servant (`smoothing`, applied by the dispatcher): "
                  + ", ".join(f"{n} {v:g}" for n, v in res["smoothing"].items()) + ".", ""]
    fit = res.get("handover_fit")
    if res.get("handover") or fit:
        lines += [f"Handover (`handover`): for {res['handover']} frames from each task switch on, the outgoing and "
                  "the incoming servant share the steering (their mean)" + ("." if not fit else
                  f"; `auto`: fitted on the {len(fit['laps'])} validation laps, whole-lap MSE by frames "
                  + ", ".join(f"{k}: {v:.3f}" for k, v in fit["mse"].items()) + "."), ""]
    lines += ["## Summary", "", "| direction | MCN accuracy | " + " | ".join(t.servant + " MSE" for t in tasks)
              + " | hierarchical whole-lap MSE | PilotNet whole-lap MSE | whole lap, ground-truth routing |",
              "|---|---:|" + "---:|" * len(tasks) + "---:|---:|---:|"]
    for d, r in res["directions"].items():
        srn = " | ".join(f"{r['srn_mse'][t.servant]:.2f}" if t.servant in r["srn_mse"] else "-" for t in tasks)
        lines.append(f"| {d} | {100 * r['mcn_accuracy']:.1f}% | {srn} | {r['hierarchical_mse']:.2f} | "
                     f"{r.get('pilotnet_mse', float('nan')):.2f} | {r['zone_routed_mse']:.2f} |")
    lines += ["", "Ground-truth routing: the same SRNs, each on the frames of its own zone (the MCN's choice only "
              "where no task's zone is labelled); the gap to the hierarchical MSE is what the MCN's routing costs."]
    diffs = [(d, text) for d, r in res["directions"].items() if (text := _difference_text(r))]
    both = res.get("both_directions") or {}
    if diffs and (text := _difference_text(both)):
        diffs.append((f"both directions ({both['hierarchical_mse']:.2f} vs {both['pilotnet_mse']:.2f})", text))
    if diffs:
        lines += ["", "Whole-lap MSE, hierarchical minus PilotNet (the standard error is that of the per-lap "
                  "differences' mean; the per-lap table is below): " + "; ".join(f"{d} {t}" for d, t in diffs) + "."]
    lines += ["", "Quality bar:", ""] + [f"- [{'x' if ok else ' '}] {n}: {f}" for n, ok, f in quality_bar(res)]
    lines += _zone_table(res, tasks)
    lines += _boundary_table(res)
    lines += _per_lap_table(res, tasks)
    lines += ["", "## MCN confusion matrices", "", "![confusion](confusion_matrix.png)", ""]
    lines += ["## SRN sample predictions", ""]
    lines += [f"![srn {d}](srn_predictions_{d}.png)" for d in res["directions"]]
    lines += ["", "## Whole-lap steering: hierarchical model against PilotNet", ""]
    lines += [f"![whole lap {d}](whole_lap_{d}.png)" for d in res["directions"]]
    cl = res.get("closed_loop")
    if cl:
        lines += ["", "## Closed loop on the simulator", "",
                  "| pilot | direction | laps completed | cones moved | off track | steering MSE vs expert | "
                  "3 clean laps |", "|---|---|---:|---:|---:|---:|---|"]
        for name, r in cl.items():
            for d, dr in r["directions"].items():
                lines.append(f"| {name} | {d} | {dr['laps_completed']} | {dr['cones_moved']} | {dr['off_track']} | "
                             f"{dr['steering_mse_vs_expert']:.2f} | {'pass' if dr['passed'] else 'fail'} |")
            lines.append(f"| {name} | both | | | | | **{'PASS' if r['passed'] else 'FAIL'}** |")
        for name, r in cl.items():
            for key in ("plot", "video"):
                for d, p in (r.get(f"{key}s") or {}).items():
                    rel = Path(p).relative_to(out) if Path(p).is_relative_to(out) else p
                    lines.append(f"\n{name} {d} {key}: " + (f"![{key}]({rel})" if key == "plot" else f"[{rel}]({rel})"))
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def evaluate(cfg: DictConfig) -> dict:
    """Run the evaluation of a folder of checkpoints; returns the metrics (also in metrics.json)."""
    from hmt_core.train.tracking import Tracker

    tasks = get_tasks()
    hierarchy = [cfg.classifier, *[t.servant for t in tasks]]
    names = hierarchy + ([cfg.baseline] if cfg.baseline else [])
    models = load_models(cfg.checkpoints, names)
    set_smoothing(models, cfg.get("smoothing"))
    out = Path(str(cfg.out_dir)) if cfg.out_dir else Path(str(cfg.checkpoints)).parent / "report"
    out.mkdir(parents=True, exist_ok=True)
    dispatcher = Dispatcher.from_registry(models, classifier=cfg.classifier, tasks=tasks)
    handover_fit = set_handover(dispatcher, cfg.get("handover"), cfg, Path(str(cfg.checkpoints)), hierarchy)
    baseline = SingleServant(models[cfg.baseline], throttle=float(cfg.baseline_throttle)) if cfg.baseline else None
    laps = test_laps(cfg)
    log.info("evaluating on %d held-out laps", len(laps))
    tested = (read_checkpoint_meta(Path(str(cfg.checkpoints)) / f"{cfg.classifier}.safetensors").get("laps") or {}).get("test")
    if tested is not None and sorted(tested) != sorted(p.name for p in laps):
        log.warning("the held-out laps differ from those %s was tested on in training (%s ...): give evaluate the "
                    "data.* lap counts (or the experiment) that training used", cfg.classifier, ", ".join(sorted(tested)[:2]))
    res = offline_metrics(dispatcher, baseline, laps, out)
    res["checkpoints"] = str(cfg.checkpoints)
    res["base_laps"] = base_laps_of(cfg.checkpoints, names)
    res["smoothing"] = {n: m.smoothing for n, m in models.items() if m.role == "servant"}
    res["handover"] = dispatcher.handover
    if handover_fit:
        res["handover_fit"] = handover_fit
    if cfg.closed_loop.enabled:
        pilots = {"hierarchical": dispatcher}
        if baseline is not None and cfg.closed_loop.baseline:
            pilots["pilotnet"] = baseline
        res["closed_loop"] = closed_loop(pilots, cfg, out)
    res["report"] = str(write_report(out, res, tasks))
    (out / "metrics.json").write_text(json.dumps(res, indent=1, default=str))
    if cfg.tracking.enabled:
        tr = Tracker.start(cfg.tracking, run_name="evaluate", tags={"hmt.kind": "evaluate"})
        flat = {"handover_frames": res["handover"]}  # the dispatcher's handover (fitted where handover=auto)
        both = res.get("both_directions") or {}
        flat.update({f"{k}_both": both[k] for k in ("hierarchical_mse", "pilotnet_mse") if k in both})
        for d, r in res["directions"].items():
            flat[f"mcn_accuracy_{d}"] = r["mcn_accuracy"]
            flat[f"hierarchical_mse_{d}"] = r["hierarchical_mse"]
            flat[f"zone_routed_mse_{d}"] = r["zone_routed_mse"]
            if "pilotnet_mse" in r:
                flat[f"pilotnet_mse_{d}"] = r["pilotnet_mse"]
            if r.get("lap_difference"):
                flat[f"laps_ahead_of_pilotnet_{d}"] = r["lap_difference"]["ahead"]
                if r["lap_difference"]["se"] is not None:
                    flat[f"whole_lap_difference_se_{d}"] = r["lap_difference"]["se"]
            for name in ("hierarchical", "pilotnet"):
                near, far = near_boundary(r, name)
                if near is not None:
                    flat[f"{name}_mse_near_boundary_{d}"] = near
                if far is not None:
                    flat[f"{name}_mse_off_boundary_{d}"] = far
            flat.update({f"{k}_mse_{d}": v for k, v in r["srn_mse"].items()})
            flat.update({f"pilotnet_on_{k}_mse_{d}": v for k, v in r.get("pilotnet_zone_mse", {}).items()})
        for name, r in (res.get("closed_loop") or {}).items():
            flat[f"closed_loop_{name}_passed"] = float(bool(r["passed"]))
            for d, dr in r["directions"].items():
                flat[f"closed_loop_{name}_cones_{d}"] = dr["cones_moved"]
        tr.log_metrics(flat)
        for p in sorted(out.rglob("*")):
            if p.is_file() and p.suffix in (".png", ".md", ".json", ".mp4"):
                tr.log_artifact(p, str(p.parent.relative_to(out)) if p.parent != out else None)
        tr.end()
        res["run_id"] = tr.run_id
    return res


# the SRNs that the paper (Table 1) trains on 8 base laps; the quality bar asks the same of them
PAPER_8_LAP_SERVANTS = ("srn_zone1", "srn_zone4", "srn_zone5")


def base_laps_of(folder, names) -> dict[str, int]:
    """{model: the number of laps it was trained on}, from its checkpoint's metadata."""
    out = {}
    for n in names:
        laps = (read_checkpoint_meta(Path(str(folder)) / f"{n}.safetensors").get("laps") or {}).get("train")
        if laps is not None:
            out[n] = len(laps)
    return out


def quality_bar(res: dict) -> list[tuple[str, bool, str]]:
    """The project's quality bar (issue 6), each (criterion, met, figures): MCN accuracy >= 95% in each
    direction; every SRN at MSE <= 12 on its zone; the hierarchical whole-lap MSE no worse than
    PilotNet's; the hierarchical model drives 3 clean laps each way closed loop with SRNs 1, 4 and 5
    trained on at most 8 base laps (the figures say how many each had)."""
    dirs = res["directions"]
    rows = [("MCN accuracy >= 95% in each direction", all(r["mcn_accuracy"] >= 0.95 for r in dirs.values()),
             ", ".join(f"{d} {100 * r['mcn_accuracy']:.1f}%" for d, r in dirs.items()))]
    worst = {}
    for r in dirs.values():
        for k, v in r["srn_mse"].items():
            worst[k] = max(worst.get(k, 0.0), v)
    rows.append(("every SRN at MSE <= 12 on its zone (worst direction)", all(v <= 12 for v in worst.values()),
                 ", ".join(f"{k.replace('srn_', '')} {v:.1f}" for k, v in worst.items())))
    if all("pilotnet_mse" in r for r in dirs.values()):
        both = res.get("both_directions") or {}
        rows.append(("hierarchical whole-lap MSE <= PilotNet's in each direction",
                     all(r["hierarchical_mse"] <= r["pilotnet_mse"] for r in dirs.values()),
                     ", ".join(f"{d} {r['hierarchical_mse']:.1f} vs {r['pilotnet_mse']:.1f}" for d, r in dirs.items())
                     + (f" (both directions {both['hierarchical_mse']:.2f} vs {both['pilotnet_mse']:.2f})"
                        if "pilotnet_mse" in both else "")))
    cl = (res.get("closed_loop") or {}).get("hierarchical")
    if cl:
        laps = res.get("base_laps") or {}
        few = all(laps.get(n, 0) <= 8 for n in PAPER_8_LAP_SERVANTS if n in laps) and bool(laps)
        figs = ", ".join(f"{d} {x['laps_completed']} laps {x['cones_moved']} cones" for d, x in cl["directions"].items())
        figs += "; base laps " + (", ".join(f"{n.replace('srn_', '')} {laps[n]}" for n in PAPER_8_LAP_SERVANTS
                                           if n in laps) or "unknown")
        rows.append(("hierarchical: 3 laps each way without moving a cone, SRNs 1, 4, 5 on <= 8 base laps",
                     bool(cl["passed"]) and few, figs))
    return rows


def format_summary(res: dict) -> str:
    rows = []
    fit = res.get("handover_fit")
    if res.get("handover") or fit:
        rows.append(f"handover at a task switch: {res['handover']} frames" + (
            f" (auto: fitted on {len(fit.get('laps') or [])} validation laps)" if fit else ""))
    for d, r in res["directions"].items():
        srn = ", ".join(f"{k.replace('srn_', '')} {v:.1f}" for k, v in r["srn_mse"].items())
        rows.append(f"{d}: MCN accuracy {100 * r['mcn_accuracy']:.1f}%; SRN MSE {srn}; whole-lap MSE hierarchical "
                    f"{r['hierarchical_mse']:.1f} vs PilotNet {r.get('pilotnet_mse', float('nan')):.1f} "
                    f"(ground-truth routing {r['zone_routed_mse']:.1f})")
        if text := _difference_text(r):
            rows.append(f"{d}: whole lap, hierarchical minus PilotNet {text}")
        if r.get("pilotnet_zone_mse"):
            rows.append(f"{d}: each SRN against PilotNet on its zone: " + ", ".join(
                f"{k.replace('srn_', '')} {r['srn_mse'][k]:.1f} vs {v:.1f}" for k, v in r["pilotnet_zone_mse"].items()))
        if "pilotnet_mse" in r and r.get("by_boundary"):
            (hn, hf), (pn, pf) = near_boundary(r, "hierarchical"), near_boundary(r, "pilotnet")
            if None not in (hn, hf, pn, pf):
                rows.append(f"{d}: within {NEAR_BOUNDARY} frames of a zone boundary hierarchical {hn:.1f} vs PilotNet "
                            f"{pn:.1f}; elsewhere {hf:.1f} vs {pf:.1f}")
    both = res.get("both_directions")
    if both and "pilotnet_mse" in both:
        rows.append(f"both directions: whole-lap MSE hierarchical {both['hierarchical_mse']:.2f} vs PilotNet "
                    f"{both['pilotnet_mse']:.2f}; hierarchical minus PilotNet {_difference_text(both)}")
    for name, r in (res.get("closed_loop") or {}).items():
        per = "; ".join(f"{d} {dr['laps_completed']} laps, {dr['cones_moved']} cones" for d, dr in r["directions"].items())
        rows.append(f"closed loop {name}: {per} -> {'PASS' if r['passed'] else 'FAIL'}")
    rows.append("quality bar:")
    rows += [f"  [{'x' if ok else ' '}] {name}: {figs}" for name, ok, figs in quality_bar(res)]
    rows.append(f"report: {res['report']}")
    return "\n".join(rows)

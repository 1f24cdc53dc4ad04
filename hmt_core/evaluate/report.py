"""What an evaluation leaves behind: the figures (`write_figures`: confusion matrices, SRN sample
predictions, whole-lap steering), ``report.md`` (`write_report`), the project's quality bar
(`quality_bar`) and the summary an app prints (`format_summary`). Everything here reads the metrics
(``metrics.json``'s layout, `hmt_core.evaluate.offline.offline_metrics`) and the scored laps; nothing
computes a figure the metrics do not hold."""
from __future__ import annotations

import json
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from hmt_core.tasks import TaskRegistry
from hmt_core.train.plots import pyplot, plot_confusion, plot_predictions, save_figure

from .offline import MCN_NEAR, NEAR_BOUNDARY, LapScore, near_boundary
from .reference import reference_lines, whole_lap_text

# the SRNs that the paper (Table 1) trains on 8 base laps; the quality bar asks the same of them
PAPER_8_LAP_TASKS = ("straightaway", "gradual_turn", "chicane")  # the paper trains their servants on 8 base laps
SRN_SAMPLE_FRAMES = 400  # the SRN sample-prediction figures show each zone's first 400 held-out frames


def plot_lap(gt: np.ndarray, series: dict[str, np.ndarray], zones: np.ndarray, tasks, path: Path, title: str) -> Path:
    """Whole-lap steering: ground truth, each model, and the ground-truth zone as a coloured band."""
    plt = pyplot()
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


def _srn_samples(laps: list[LapScore], tasks: TaskRegistry) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each SRN's ground truth and prediction over the first held-out frames of its zone."""
    out = {}
    for t in tasks:
        mine = [s for s in laps if t.id in s.srn]
        if mine:
            yt = np.concatenate([s.gt[s.own(t.id)] for s in mine])
            yp = np.concatenate([s.srn[t.id] for s in mine])
            out[f"zone {t.id} {t.name} ({t.servant})"] = (yt[:SRN_SAMPLE_FRAMES], yp[:SRN_SAMPLE_FRAMES])
    return out


def write_figures(out: Path, scores: Mapping[str, list[LapScore]], res: dict, tasks: TaskRegistry) -> None:
    """The report's pictures, by direction: the first held-out lap's whole-lap steering
    (``whole_lap_<d>.png``), the SRNs on their zones (``srn_predictions_<d>.png``), and the MCN's
    confusion matrices (``confusion_matrix.png``, and in numbers ``confusion_matrix.json``)."""
    for d, laps in scores.items():
        first = laps[0]
        series = {"hierarchical (MCN + SRNs)": first.hierarchical}
        if first.pilotnet is not None:
            series["PilotNet"] = first.pilotnet
        plot_lap(first.gt, series, first.zones, tasks, out / f"whole_lap_{d}.png",
                 f"{d}: whole-lap steering on held-out lap {first.lap}")
        if samples := _srn_samples(laps, tasks):
            plot_predictions(samples, out / f"srn_predictions_{d}.png",
                             title=f"SRNs on their own zones, held-out {d} laps (sequential frames)")
    cms = {d: np.array(r["confusion"]) for d, r in res["directions"].items()}
    names = [t.name for t in tasks]
    plot_confusion(cms, names, out / "confusion_matrix.png", title="MCN on held-out laps")
    (out / "confusion_matrix.json").write_text(json.dumps({"classes": names, **{d: cm.tolist() for d, cm in cms.items()}}))


def _difference_text(r: dict) -> str | None:
    """'+0.25 ± 0.56 (one standard error over 8 laps); the hierarchical model ahead on 3 of 8 laps'."""
    ld = r.get("lap_difference")
    if not ld:
        return None
    se = f" ± {ld['se']:.2f} (one standard error over {ld['laps']} laps)" if ld["se"] is not None else ""
    return f"{ld['mean']:+.2f}{se}; the hierarchical model ahead on {ld['ahead']} of {ld['laps']} lap" + "s" * (ld["laps"] > 1)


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


def _band_label(b: dict) -> str:
    """A distance band's label: ``0``, ``5-9``, ``20+``."""
    if b["to"] is None:
        return f"{b['from']}+"
    return str(b["from"]) if b["to"] == b["from"] + 1 else f"{b['from']}-{b['to'] - 1}"


def _band_table(res: dict, key: str, title: str, note: str, columns: list[str], cells) -> list[str]:
    """A table of each direction's figures by distance to the nearest zone boundary (``res['directions'][d][key]``,
    one row per band; `cells`: a band's cells under `columns`)."""
    rows = [(d, b) for d, dr in res["directions"].items() for b in dr.get(key, [])]
    if not rows:
        return []
    return ["", f"## {title}", "", note, "", "| direction | frames from a boundary | frames | " + " | ".join(columns) + " |",
            "|---|---|---:|" + "---:|" * len(columns)] + [
        f"| {d} | {_band_label(b)} | {b['frames']} | " + " | ".join(cells(b)) + " |" for d, b in rows]


def _boundary_table(res: dict) -> list[str]:
    """The whole-lap MSEs by distance to the nearest zone boundary (`offline.mse_by_boundary`)."""
    def f(v):
        return "-" if v is None else f"{v:.2f}"

    return _band_table(
        res, "by_boundary", "Whole lap by distance to a zone boundary",
        "Each band's MSE over its own frames, and in brackets its share of the whole-lap MSE (its squared "
        "errors over all of the direction's frames; a column's shares add up to its whole-lap MSE).",
        ["hierarchical", "PilotNet", "ground-truth routing"],
        lambda b: [f"{f(b.get(k + '_mse'))} ({f(b.get(k + '_share'))})" if k + "_mse" in b else "-"
                   for k in ("hierarchical", "pilotnet", "zone_routed")])


def _mcn_boundary_table(res: dict) -> list[str]:
    """The MCN's decisions by distance to the nearest zone boundary (`offline.mcn_by_boundary`)."""
    return _band_table(
        res, "mcn_by_boundary", "The MCN by distance to a zone boundary",
        "Frames with a task's zone; a miss \"across\" names the task on the other side of the nearest boundary "
        "(near it, a switch made early or late).",
        ["misses", "accuracy", "share of the misses", "across"],
        lambda b: [str(b["misses"]), "-" if b["accuracy"] is None else f"{100 * b['accuracy']:.2f}%",
                   f"{100 * b['share']:.0f}%", str(b["across"])])


def mcn_near_text(d: str, bands: list[dict]) -> str | None:
    """One summary line: how many of a direction's MCN misses lie within `MCN_NEAR` frames of a zone boundary."""
    total = sum(b["misses"] for b in bands)
    if not total:
        return None
    near = [b for b in bands if b["to"] is not None and b["to"] <= MCN_NEAR]
    n, across = sum(b["misses"] for b in near), sum(b["across"] for b in near)
    return (f"{d}: MCN misses within {MCN_NEAR} frames of a zone boundary: {n} of {total} ({100 * n / total:.0f}%; "
            f"{across} of them name the task across it)")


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


def _f(v, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v, fmt)


def _m(v) -> str:
    """An MSE against the noise-free expert: two decimals (closed loop it is often below 1)."""
    return _f(v, ".2f")


def attribution_lines(name: str, r: dict) -> list[str]:
    """One line per direction of a closed-loop run's `attribution` (closed_loop.attribution=true): where
    the steering error against the expert lies, and what the shadow pilots steer on the same frames."""
    out = []
    for d, dr in r["directions"].items():
        a = dr.get("attribution")
        if not a:
            continue
        parts = [f"MSE {_m(a['steering_mse'])} (before the low-pass {_m(a['raw_mse'])})"]
        if a["misrouted_share"] is not None:
            parts.append(f"misrouted frames {_f(100 * a['misrouted_share'], '.0f')}% at {_m(a['misrouted_mse'])}, "
                         f"routed {_m(a['routed_mse'])}")
        parts.append(f"near zone boundaries ({_f(100 * a['near_boundary_share'], '.0f')}% of frames) "
                     f"{_m(a['near_boundary_mse'])}, elsewhere {_m(a['elsewhere_mse'])}")
        if a["task_switches_per_lap"] is not None:
            parts.append(f"{_f(a['task_switches_per_lap'])} task switches per lap ({_f(a['flickers_per_lap'])} "
                         f"flickers; {_f(a['zone_changes_per_lap'])} zone changes)")
        if a["shadows"]:
            parts.append("the same frames through " + ", ".join(f"{k} {_m(v)}" for k, v in a["shadows"].items()))
        if a.get("mse_by_lag"):
            parts.append(f"against the expert 0-{max(map(int, a['mse_by_lag']))} frames earlier "
                         + " / ".join(_m(v) for v in a["mse_by_lag"].values())
                         + f" (best fit: {a['lag_frames']} frame{'' if a['lag_frames'] == 1 else 's'} late)")
        if a.get("phase_by_zone"):
            parts.append("per zone, ahead of the expert by (frames) -> MSE without that phase: " + ", ".join(
                f"{z} {v['lead_frames']:+.2f} -> {_m(v['mse_without_lead'])}" for z, v in a["phase_by_zone"].items()))
        out.append(f"  closed loop {name} {d}: " + "; ".join(parts))
    return out


def _closed_loop_lines(out: Path, cl: dict) -> list[str]:
    lines = ["", "## Closed loop on the simulator", "",
             "| pilot | direction | laps completed | cones moved | off track | steering MSE vs expert | "
             "3 clean laps |", "|---|---|---:|---:|---:|---:|---|"]
    for name, r in cl.items():
        for d, dr in r["directions"].items():
            lines.append(f"| {name} | {d} | {dr['laps_completed']} | {dr['cones_moved']} | {dr['off_track']} | "
                         f"{dr['steering_mse_vs_expert']:.2f} | {'pass' if dr['passed'] else 'fail'} |")
        lines.append(f"| {name} | both | | | | | **{'PASS' if r['passed'] else 'FAIL'}** |")
    passages = [(name, d, p) for name, r in cl.items() for d, dr in r["directions"].items()
                for p in (dr.get("fork_passages") or {}).get("passages", [])]
    if passages:
        lines += ["", "### Fork passages: the intended and the taken route", "",
                  "| pilot | direction | lap | fork | intended | taken |", "|---|---|---:|---|---|---|"]
        lines += [f"| {n} | {d} | {p['lap']} | {p['fork']} | {p['intended'] or '-'} | {p['taken'] or 'none: the run ended there'} |" for n, d, p in passages]
    attributed = [line for name, r in cl.items() for line in attribution_lines(name, r)]
    if attributed:
        lines += ["", "### Where the closed-loop error lies (`closed_loop.attribution=true`)", "",
                  "Steering MSE against the noise-free expert on each run's frames: split by frames the MCN "
                  "routed to another task than the zone's, and by frames within "
                  f"{NEAR_BOUNDARY} of a zone change; before the steering low-pass; and the other pilots "
                  "on the very same frames (zone_routed: the same servants routed by the true zone).", ""]
        lines += [f"- {line.strip()}" for line in attributed]
    for name, r in cl.items():
        for key in ("plot", "video"):
            for d, p in (r.get(f"{key}s") or {}).items():
                rel = Path(p).relative_to(out) if Path(p).is_relative_to(out) else p
                lines.append(f"\n{name} {d} {key}: " + (f"![{key}]({rel})" if key == "plot" else f"[{rel}]({rel})"))
    return lines


def write_report(out: Path, res: dict, tasks) -> Path:
    """``report.md`` in `out`: the settings, the summary and per-lap tables, the quality bar, the figures
    (`write_figures`) and the closed-loop runs."""
    lines = ["# hmt evaluation report", "", f"Generated {time.strftime('%Y-%m-%d %H:%M:%S')}; checkpoints "
             f"`{res['checkpoints']}`; held-out laps: {sum(len(v['laps']) for v in res['directions'].values())}.", ""]
    if res.get("base_laps"):
        lines += ["Laps each model trained on: " + ", ".join(f"{n} {k}" for n, k in res["base_laps"].items()) + ".", ""]
    if res.get("smoothing"):
        lines += ["Steering low-pass of each servant (`smoothing`, applied by the dispatcher): "
                  + ", ".join(f"{n} {v:g}" for n, v in res["smoothing"].items()) + ".", ""]
    led = {n: k for n, k in (res.get("label_lead") or {}).items() if k}
    if led:
        lines += ["Trained with a label lead (`trainer.label_lead`, frames): " + ", ".join(f"{n} {k}" for n, k in
                  led.items()) + ". The offline figures below compare each frame with its own recorded steering "
                  "(the paper's figure), not with the later steering these servants learned; the closed loop "
                  "compares with the noise-free expert.", ""]
    fit = res.get("handover_fit")
    if res.get("handover") or fit:
        lines += [f"Handover (`handover`): for {res['handover']} frames from each task switch on, the outgoing and "
                  "the incoming servant share the steering (their mean)" + ("." if not fit else
                  f"; `auto`: fitted on the {len(fit['laps'])} validation laps, whole-lap MSE by frames "
                  + ", ".join(f"{k}: {v:.3f}" for k, v in fit["mse"].items()) + "."
                  + (f" On the same laps, every frame routed by its ground-truth zone (each servant on its own zone): "
                     f"{fit['zone_routed_mse']:.3f}." if fit and fit.get("zone_routed_mse") is not None else "")), ""]
    tf = res.get("task_filter_fit")
    if res.get("task_filter") or tf:
        lines += [f"Task filter (`task_filter`): the MCN's probabilities filtered over time, the task staying from one "
                  f"frame to the next with probability {res['task_filter']:g}" + ("." if not tf or "accuracy" not in tf
                  else f"; `auto`: fitted on the {len(tf['laps'])} validation laps, MCN accuracy by stay probability "
                  + ", ".join(f"{k}: {100 * v:.2f}%" for k, v in tf["accuracy"].items()) + "."), ""]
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
    lines += _vs_expert_table(res, tasks)
    lines += ["", "Quality bar:", ""] + [f"- [{'x' if ok else ' '}] {n}: {f}" for n, ok, f in quality_bar(res)]
    lines += _zone_table(res, tasks)
    lines += _boundary_table(res)
    lines += _mcn_boundary_table(res)
    lines += _per_lap_table(res, tasks)
    lines += ["", "## MCN confusion matrices", "", "![confusion](confusion_matrix.png)", ""]
    lines += ["## SRN sample predictions", ""]
    lines += [f"![srn {d}](srn_predictions_{d}.png)" for d in res["directions"]]
    lines += ["", "## Whole-lap steering: hierarchical model against PilotNet", ""]
    lines += [f"![whole lap {d}](whole_lap_{d}.png)" for d in res["directions"]]
    if res.get("closed_loop"):
        lines += _closed_loop_lines(out, res["closed_loop"])
    if res.get("expert_reference"):
        er = res["expert_reference"]
        lines += ["", "## Offline against the noise-free expert (`expert_reference`)", "",
                  f"{er['laps']} fresh laps each way on {er['track']} at simulator seed {er['seed']}, driven as a "
                  "recording is (no model trained on them); each servant on its zone's frames with its own low-pass "
                  "(`hmt_core.evaluate.reference`).", ""] + reference_lines(er)
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def vs_expert_text(d: str, v: dict) -> str:
    """One direction's held-out laps against the noise-free expert, as the summary prints it."""
    return (f"{d}: the held-out laps against the noise-free expert: whole lap hierarchical {v['hierarchical_mse']:.2f}"
            + (f" vs PilotNet {v['pilotnet_mse']:.2f}" if "pilotnet_mse" in v else "") + "; per zone " + ", ".join(
                f"{k.replace('srn_', '')} {m:.2f}" + (f" vs {v['pilotnet_zone_mse'][k]:.2f}" if "pilotnet_zone_mse" in v else "")
                for k, m in v["srn_mse"].items()))


def _vs_expert_table(res: dict, tasks) -> list[str]:
    """The held-out laps' figures against the simulator's noise-free expert (`offline.against_expert`)."""
    dirs = {d: r["vs_expert"] for d, r in res["directions"].items() if r.get("vs_expert")}
    if not dirs:
        return []
    lines = ["", "The same held-out laps against the noise-free expert (the simulator's steering at each frame's pose, "
             "without the recording's noise and lag: what closed loop scores against); PilotNet in brackets:", "",
             "| direction | " + " | ".join(f"SRN {t.id}" for t in tasks) + " | whole lap: hierarchical | whole lap: "
             "PilotNet | whole lap: ground-truth routing |",
             "|---|" + "---:|" * (len(tasks) + 3)]
    for d, v in dirs.items():
        zone = v.get("pilotnet_zone_mse") or {}
        srn = " | ".join(f"{v['srn_mse'][t.servant]:.2f}" + (f" ({zone[t.servant]:.2f})" if t.servant in zone else "")
                         if t.servant in v["srn_mse"] else "-" for t in tasks)
        lines.append(f"| {d} | {srn} | {v['hierarchical_mse']:.2f} | {v.get('pilotnet_mse', float('nan')):.2f} | "
                     f"{v['zone_routed_mse']:.2f} |")
    return lines


def quality_bar(res: dict) -> list[tuple[str, bool, str]]:
    """The project's quality bar, each (criterion, met, figures): MCN accuracy >= 95% in each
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
        served = res.get("servants") or {}  # task name -> servant (a zoo's; the paper's srn_zone1, 4, 5)
        eight = [served.get(t, f"srn_zone{i}") for t, i in zip(PAPER_8_LAP_TASKS, (1, 4, 5))]
        few = all(laps.get(n, 0) <= 8 for n in eight if n in laps) and bool(laps)
        figs = ", ".join(f"{d} {x['laps_completed']} laps {x['cones_moved']} cones" for d, x in cl["directions"].items())
        figs += "; base laps " + (", ".join(f"{n} {laps[n]}" for n in eight if n in laps) or "unknown")
        rows.append(("hierarchical: 3 laps each way without moving a cone, SRNs 1, 4, 5 on <= 8 base laps",
                     bool(cl["passed"]) and few, figs))
    return rows


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


def fork_lines(name: str, r: dict) -> list[str]:
    """One line per direction with fork passages: how many followed the intent, and the routes taken."""
    out = []
    for d, dr in r["directions"].items():
        fp = dr.get("fork_passages")
        if not fp:
            continue
        taken = ", ".join(f"{k} {v}" for k, v in fp["taken"].items())
        if fp.get("unfinished"):
            taken += f"; {fp['unfinished']} not completed (the run ended at the fork)"
        intent = (f"intended route taken at {fp['followed']}/{fp['with_intent']} passages "
                  f"({_pct(fp['followed_share'])}); " if fp["with_intent"] else "no intent (cannot follow one); ")
        out.append(f"  {name} {d} forks: {intent}routes taken: {taken}")
    return out


def format_summary(res: dict) -> str:
    """The evaluation in a few lines, as `hmt evaluate` and the demo print it."""
    rows = []
    fit = res.get("handover_fit")
    if res.get("handover") or fit:
        rows.append(f"handover at a task switch: {res['handover']} frames" + (
            f" (auto: fitted on {len(fit.get('laps') or [])} validation laps)" if fit else ""))
    tf = res.get("task_filter_fit")
    if res.get("task_filter") or tf:
        rows.append(f"task filter: the task stays with probability {res['task_filter']:g}" + (
            f" (auto: fitted on {len(tf.get('laps') or [])} validation laps)" if tf else ""))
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
        if r.get("vs_expert"):
            rows.append(vs_expert_text(d, r["vs_expert"]))
        if text := mcn_near_text(d, r.get("mcn_by_boundary") or []):
            rows.append(text)
        if "pilotnet_mse" in r and r.get("by_boundary"):
            (hn, hf), (pn, pf) = near_boundary(r, "hierarchical"), near_boundary(r, "pilotnet")
            if None not in (hn, hf, pn, pf):
                rows.append(f"{d}: within {NEAR_BOUNDARY} frames of a zone boundary hierarchical {hn:.1f} vs PilotNet "
                            f"{pn:.1f}; elsewhere {hf:.1f} vs {pf:.1f}")
    both = res.get("both_directions")
    if both and "pilotnet_mse" in both:
        rows.append(f"both directions: whole-lap MSE hierarchical {both['hierarchical_mse']:.2f} vs PilotNet "
                    f"{both['pilotnet_mse']:.2f}; hierarchical minus PilotNet {_difference_text(both)}")
    for d, o in ((res.get("options") or {}).get("directions") or {}).items():
        if o["fork_frames"]:
            rows.append(f"{d}: MCN option sets at forks ({o['fork_frames']} frames) precision {_pct(o['fork']['precision'])} "
                        f"recall {_pct(o['fork']['recall'])}; away from forks precision {_pct(o['away']['precision'])} "
                        f"recall {_pct(o['away']['recall'])}")
    for name, r in (res.get("closed_loop") or {}).items():
        per = "; ".join(f"{d} {dr['laps_completed']} laps, {dr['cones_moved']} cones" for d, dr in r["directions"].items())
        rows.append(f"closed loop {name}: {per} -> {'PASS' if r['passed'] else 'FAIL'}")
        rows += fork_lines(name, r)
        rows += attribution_lines(name, r)
    if res.get("expert_reference"):
        er = res["expert_reference"]
        rows += [f"whole lap against the noise-free expert, fresh laps: {whole_lap_text(d, r)}"
                 for d, r in (er.get("whole_lap") or {}).items()]
        rows.append(f"against the noise-free expert, {er['laps']} fresh laps each way (seed {er['seed']}): " + ", ".join(
            f"{n} {r['mse']:.2f}" + (f" vs PilotNet {r['pilotnet_mse']:.2f}" if "pilotnet_mse" in r else "")
            for n, r in er["servants"].items()) + "; the recorded steering " + ", ".join(
            f"{d} {r['mse']:.2f}" for d, r in er["recorded"].items()))
    rows.append("quality bar:")
    rows += [f"  [{'x' if ok else ' '}] {name}: {figs}" for name, ok, figs in quality_bar(res)]
    rows.append(f"report: {res['report']}")
    return "\n".join(rows)

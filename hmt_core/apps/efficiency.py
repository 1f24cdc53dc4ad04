"""`python -m hmt_core.efficiency`: the paper's main claim, data efficiency, as a plot.

The hierarchical model (MCN + SRNs) against PilotNet as the number of base laps shrinks: for each
`base_laps` value (total, half each direction) the five SRNs and PilotNet are trained on that many laps
(the MCN is trained once, on every training lap, as in the paper, or read from
``classifier_checkpoint``, e.g. the MCN of a demo run on the same laps), then both are scored on the same
held-out laps: whole-lap steering MSE over every held-out lap of both directions (one MSE over all their
frames, `hmt_core.evaluate.pooled_mse`, as evaluate's ``both_directions``) and, optionally, closed-loop
driving on the simulator. Writes ``efficiency.png``, ``efficiency.json`` and ``efficiency.md`` into the
output folder (each point's evaluation figures into ``<out_dir>/laps<N>/report``) and logs them to MLflow.

Each point's models land in ``<out_dir>/laps<N>/<model>``. With ``reuse_models=true`` a model whose
checkpoint is already there is loaded instead of trained (and the MCN from ``<out_dir>/mcn``), so a
stopped study resumes where it stopped and a finished one gains a base-lap count
(``base_laps=[2,4,8,20] reuse_models=true`` trains only the 20-lap point); every point is evaluated
again, which is deterministic, and the table and plot cover every count asked for.

A point of the curve only says something about data if its models finished learning. Each row lists
the models whose validation loss was still falling when their schedule ended (`still_improving`), so
a point that more epochs would move is marked as such rather than read as a data-efficiency figure.
"""
from __future__ import annotations

import functools
import json
import time
from pathlib import Path

from omegaconf import DictConfig

from hmt_core.config import hydra_app
from hmt_core.errors import ConfigError
from hmt_core.evaluate import offline_metrics, pooled_mse, score_laps, set_handover, test_laps
from hmt_core.evaluate.closed_loop import run_closed_loop
from hmt_core.evaluate.report import write_figures
from hmt_core.models.checkpoint import load_checkpoint
from hmt_core.models.dispatcher import Dispatcher, SingleServant
from hmt_core.tasks import get_tasks
from hmt_core.train import checkpoint_path, train
from hmt_core.train.compose import compose_with, study_paths, train_config
from hmt_core.train.plots import pyplot, save_figure
from hmt_core.train.tracking import Tracker

from ._common import say

_say = functools.partial(say, "efficiency")


IMPROVING_EPOCHS, IMPROVING_DROP = 3, 0.1  # still_improving's defaults, also quoted in efficiency.md


def still_improving(history: list[dict], epochs: int = IMPROVING_EPOCHS, drop: float = IMPROVING_DROP) -> bool:
    """True when a training run's validation loss fell at each of its last `epochs` epochs and by more
    than the fraction `drop` over them: its schedule stopped it while it was still learning. A noisy
    curve that goes up and down at the end is not flagged, nor a run too short to tell."""
    v = [float(r["val_loss"]) for r in history if r.get("val_loss") is not None]
    if len(v) <= epochs:
        return False
    tail = v[-epochs - 1:]
    return all(b < a for a, b in zip(tail, tail[1:])) and tail[-1] < (1.0 - drop) * tail[0]


def _train(cfg: DictConfig, name: str, out: Path, base_laps: int | None) -> Path:
    ck = checkpoint_path(out, name)
    if cfg.get("reuse_models") and ck.is_file():
        _say(f"    {name}: reusing {ck}")
        return ck
    return Path(train(train_config(cfg, name, out, **_study_point(name, base_laps)))["checkpoint"])


def _study_point(name: str, base_laps: int | None) -> dict:
    """What sets a model's training config of one point of the study apart: its run name and base laps."""
    extra: dict = {"tracking": {"run_name": f"{name}@{base_laps or 'all'}"}}
    if base_laps is not None:
        extra["data"] = {"base_laps": base_laps}
    return extra


def run(cfg: DictConfig) -> dict:
    out = Path(str(cfg.out_dir))
    out.mkdir(parents=True, exist_ok=True)
    tasks = get_tasks().with_servants(cfg.get("servants"))
    if cfg.get("classifier_checkpoint"):
        ck = Path(str(cfg.classifier_checkpoint))
        if not ck.is_file():
            raise ConfigError("classifier_checkpoint: no such checkpoint file", path=ck)
        _say(f"MCN from {ck}")
        mcn, _ = load_checkpoint(ck)
    else:
        _say(f"MCN on every training lap -> {out}")
        mcn, _ = load_checkpoint(_train(cfg, cfg.classifier, out / "mcn", None))
    ecfg = compose_with("evaluate", paths=study_paths(cfg), data=cfg.data)
    laps = test_laps(ecfg)
    rows = []
    for n in cfg.base_laps:
        _say(f"{n} base laps: training the SRNs and PilotNet")
        d = out / f"laps{n}"
        models, improving = {cfg.classifier: mcn}, []
        for name in [*tasks.servants(), cfg.baseline]:
            models[name], meta = load_checkpoint(_train(cfg, name, d / name, int(n)))
            if still_improving(meta.get("history") or []):
                improving.append(name)
        disp = Dispatcher.from_registry(models, classifier=cfg.classifier, tasks=tasks)
        fit = set_handover(disp, cfg.get("handover"), ecfg, lead=int((cfg.get("trainer") or {}).get("label_lead") or 0))
        base = SingleServant(models[cfg.baseline], throttle=0.5)
        scores = score_laps(disp, base, laps)
        res = offline_metrics(scores, tasks)
        (d / "report").mkdir(parents=True, exist_ok=True)
        write_figures(d / "report", scores, res, tasks)
        row = {"base_laps": int(n),  # whole-lap MSEs over every held-out lap of both directions, frame-weighted
               "hierarchical_mse": pooled_mse(res["directions"], "hierarchical_mse"),
               "pilotnet_mse": pooled_mse(res["directions"], "pilotnet_mse"),
               "still_improving": improving, "handover": disp.handover}
        if fit:
            row["handover_fit"] = fit["mse"]
        if cfg.closed_loop.enabled:
            for name, pilot in (("hierarchical", disp), ("pilotnet", base)):
                r = run_closed_loop(pilot, track=str(cfg.data.track), laps=int(cfg.closed_loop.laps),
                                    out_dir=d / f"closed_loop_{name}", seed=int(cfg.closed_loop.seed), video=False)
                row[f"{name}_cones"] = int(sum(x["cones_moved"] for x in r["directions"].values()))
                row[f"{name}_laps"] = int(sum(x["laps_completed"] for x in r["directions"].values()))
                row[f"{name}_passed"] = bool(r["passed"])
        _say(f"    {row}")
        rows.append(row)
    (out / "efficiency.json").write_text(json.dumps(rows, indent=1))
    plot(rows, out / "efficiency.png")
    table = markdown_table(rows)
    (out / "efficiency.md").write_text(table + "\n" + STILL_IMPROVING_NOTE + "\n![efficiency](efficiency.png)\n")
    if cfg.tracking.enabled:
        tr = Tracker.start(cfg.tracking, run_name="data-efficiency", tags={"hmt.kind": "efficiency"})
        for r in rows:
            tr.log_metrics({"hierarchical_mse": r["hierarchical_mse"], "pilotnet_mse": r["pilotnet_mse"]},
                           step=r["base_laps"])
        for p in ("efficiency.png", "efficiency.json", "efficiency.md"):
            tr.log_artifact(out / p)
        tr.end()
    print(table)
    return {"rows": rows, "plot": str(out / "efficiency.png")}


STILL_IMPROVING_NOTE = (f"\n\"Still improving\": the model's validation loss fell at each of its last "
                        f"{IMPROVING_EPOCHS} epochs, by more than {IMPROVING_DROP:.0%} in all; more epochs would "
                        "move that point.\n")


def markdown_table(rows: list[dict]) -> str:
    """efficiency.md's table: one row per base-lap count."""
    ho = any(r.get("handover") or "handover_fit" in r for r in rows)  # a column where a handover is used or fitted
    table = ["| base laps | hierarchical whole-lap MSE | PilotNet whole-lap MSE | closed loop (hierarchical / PilotNet) "
             "| still improving at the last epoch |" + " handover (frames) |" * ho, "|---:|---:|---:|---|---|" + "---:|" * ho]
    for r in rows:
        cl = " / ".join(f"{_n(r[p + '_laps'], 'lap')}, {_n(r[p + '_cones'], 'cone')}"
                        for p in ("hierarchical", "pilotnet")) if "hierarchical_laps" in r else "-"
        table.append(f"| {r['base_laps']} | {r['hierarchical_mse']:.1f} | {r['pilotnet_mse']:.1f} | {cl} "
                     f"| {', '.join(r.get('still_improving') or []) or '-'} |" + f" {r.get('handover', 0)} |" * ho)
    return "\n".join(table)


def _n(k: int, word: str) -> str:
    return f"{k} {word}{'' if k == 1 else 's'}"


def plot(rows: list[dict], path: Path) -> Path:
    plt = pyplot()
    n = [r["base_laps"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(n, [r["hierarchical_mse"] for r in rows], "o-", color="tab:red", label="hierarchical (MCN + SRNs)")
    ax.plot(n, [r["pilotnet_mse"] for r in rows], "s-", color="tab:blue", label="PilotNet")
    for r in rows:
        if "hierarchical_cones" in r:
            ax.annotate(f"{r['hierarchical_cones']}c", (r["base_laps"], r["hierarchical_mse"]), fontsize=7,
                        textcoords="offset points", xytext=(4, 4), color="tab:red")
            ax.annotate(f"{r['pilotnet_cones']}c", (r["base_laps"], r["pilotnet_mse"]), fontsize=7,
                        textcoords="offset points", xytext=(4, -10), color="tab:blue")
    ax.set_xscale("log", base=2)
    ax.set_xticks(n, [str(v) for v in n])
    ax.set_xlabel("base laps (half clockwise, half counter-clockwise)")
    ax.set_ylabel("whole-lap steering MSE, held-out laps")
    ax.set_title(f"Data efficiency ({time.strftime('%Y-%m-%d')}); 'Nc' = cones moved closed loop", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


@hydra_app("efficiency", forwards=("data", "trainer"))
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    main()

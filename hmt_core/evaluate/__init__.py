"""`hmt evaluate checkpoints=DIR` (``python -m hmt_core.evaluate``): the paper's evaluation on held-out laps.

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
weakest, and this table says how much of the gap to PilotNet lies there; and the MCN's misses by the same
distance (``mcn_by_boundary``), with how many name the task across the boundary: near it, a switch made
early or late; further in, one zone taken for another. The whole-lap figures are
also pooled over both directions (``both_directions``, `pooled_mse`). ``handover=auto`` fits the
dispatcher's handover on the validation laps first (`set_handover`), ``task_filter=auto`` its filter of
the MCN's probabilities over time (`set_task_filter`). Everything lands in a report
folder (``report.md`` with the PNGs, the MP4, ``metrics.json``) and in an MLflow run.

The modules: `offline` (scores and metrics, numpy only), `handover` (the laps, the handover and task-filter fits),
`closed_loop` (driving on the simulator), `report` (figures, ``report.md``, the summary).
`evaluate(cfg)` is the library entry the demo calls.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

from omegaconf import DictConfig, ListConfig

from hmt_core.errors import ConfigError
from hmt_core.models.checkpoint import load_models, read_checkpoint_meta, trained_label_lead, trained_val_target
from hmt_core.models.dispatcher import Dispatcher, SingleServant, set_smoothing
from hmt_core.tasks import get_tasks
from hmt_core.train.tracking import Tracker

from .closed_loop import ZoneRouted, run_closed_loop, twin
from .handover import set_handover, set_task_filter, test_laps, val_laps
from .offline import near_boundary, offline_metrics, pooled_mse, score_laps
from .options import option_report
from .reference import fresh_laps, reference_report
from .report import format_summary, quality_bar, write_figures, write_report

__all__ = ["evaluate", "format_summary", "metrics_for_tracking", "offline_metrics", "pooled_mse", "quality_bar",
           "score_laps", "set_handover", "set_task_filter", "test_laps", "val_laps"]

log = logging.getLogger("hmt_core.evaluate")
ARTIFACT_SUFFIXES = (".png", ".md", ".json", ".mp4")  # what of the report folder goes to MLflow


def evaluate(cfg: DictConfig) -> dict:
    """Run the evaluation of a folder of checkpoints; returns the metrics (also in metrics.json)."""
    ref = cfg.get("expert_reference") or {}
    ref_laps = int(ref.get("laps") or 0)
    if ref_laps < 0:
        raise ConfigError(f"expert_reference.laps: must be a number of laps >= 0 (0: off), got {ref_laps}")
    tasks = get_tasks().with_servants(cfg.get("servants"))
    ckpts = Path(str(cfg.checkpoints))
    hierarchy = [cfg.classifier, *tasks.servants()]
    names = hierarchy + ([cfg.baseline] if cfg.baseline else [])
    models = load_models(ckpts, names)
    set_smoothing(models, cfg.get("smoothing"))
    out = Path(str(cfg.out_dir)) if cfg.out_dir else ckpts.parent / "report"
    out.mkdir(parents=True, exist_ok=True)
    dispatcher = Dispatcher.from_registry(models, classifier=cfg.classifier, tasks=tasks)
    leads = label_leads(ckpts, [n for n in names if models[n].role == "servant"])
    handover_fit = set_handover(dispatcher, cfg.get("handover"), cfg, ckpts, hierarchy,
                                lead=common_lead({n: leads[n] for n in tasks.servants()}),
                                target=common_val_target(ckpts, tasks.servants()))
    filter_fit = set_task_filter(dispatcher, cfg.get("task_filter"), cfg, ckpts, hierarchy)
    baseline = SingleServant(models[cfg.baseline], throttle=float(cfg.baseline_throttle)) if cfg.baseline else None
    laps = test_laps(cfg)
    log.info("evaluating on %d held-out laps", len(laps))
    _check_tested_laps(ckpts, cfg.classifier, laps)
    scores = score_laps(dispatcher, baseline, laps)
    res = offline_metrics(scores, tasks)
    res.update(checkpoints=str(cfg.checkpoints), base_laps=base_laps_of(ckpts, names),
               servants={t.name: t.servant for t in tasks},
               smoothing={n: m.smoothing for n, m in models.items() if m.role == "servant"}, handover=dispatcher.handover,
               task_filter=dispatcher.task_filter, label_lead=leads)
    if handover_fit:
        res["handover_fit"] = handover_fit
    if filter_fit:
        res["task_filter_fit"] = filter_fit
    res["options"] = option_report(dispatcher, val_laps(cfg), laps, ckpts)
    if cfg.closed_loop.enabled:
        pilots = {"hierarchical": dispatcher}
        if baseline is not None and cfg.closed_loop.baseline:
            pilots["pilotnet"] = baseline
        shadows = None
        if cfg.closed_loop.get("attribution"):  # the same frames through the other pilots (closed_loop.attribution)
            shadows = {"hierarchical": {"zone_routed": ZoneRouted(dispatcher)}, "pilotnet": {"hierarchical": twin(dispatcher)}}
            if baseline is not None:
                shadows["hierarchical"]["pilotnet"] = SingleServant(models[cfg.baseline], throttle=float(cfg.baseline_throttle))
        res["closed_loop"] = closed_loop(pilots, cfg.closed_loop, out, res["options"]["thresholds"], shadows)
    if ref_laps > 0:
        track_name = str(cfg.closed_loop.track)
        fresh = fresh_laps(track_name, seed=int(ref.seed), laps=ref_laps, tasks=tasks)
        res["expert_reference"] = {"track": track_name, "seed": int(ref.seed), "laps": ref_laps,
                                   **reference_report(models, tasks, fresh, cfg.baseline, dispatcher)}
    write_figures(out, scores, res, tasks)
    res["report"] = str(write_report(out, res, tasks))
    (out / "metrics.json").write_text(json.dumps(res, indent=1, default=str))
    if cfg.tracking.enabled:
        res["run_id"] = track(cfg.tracking, res, out)
    return res


def _check_tested_laps(ckpts: Path, classifier: str, laps: list[Path]) -> None:
    """Warn when the held-out laps are not those the classifier was tested on in training."""
    tested = (read_checkpoint_meta(ckpts / f"{classifier}.safetensors").get("laps") or {}).get("test")
    if tested is not None and sorted(tested) != sorted(p.name for p in laps):
        log.warning("the held-out laps differ from those %s was tested on in training (%s ...): give evaluate the "
                    "data.* lap counts (or the experiment) that training used", classifier, ", ".join(sorted(tested)[:2]))


def label_leads(folder, names) -> dict[str, int]:
    """{servant: the ``trainer.label_lead`` it was trained with} (0 for a checkpoint that predates it)."""
    return {n: trained_label_lead(Path(str(folder)) / f"{n}.safetensors") for n in names}


def common_val_target(folder, names) -> str:
    """What the handover fit scores against: ``expert`` when every servant of the hierarchy was validated
    against the simulator's noise-free expert (``trainer.val_target``), else the recorded steering."""
    targets = {trained_val_target(Path(str(folder)) / f"{n}.safetensors") for n in names}
    return "expert" if targets == {"expert"} else "steering"


def common_lead(leads: dict[str, int]) -> int:
    """The hierarchy's servants' common label lead, which the handover fit scores against; servants trained
    with different leads are fitted against the recorded steering itself (0), with a warning."""
    values = set(leads.values())
    if len(values) > 1:
        log.warning("the servants were trained with different trainer.label_lead (%s): the handover is fitted "
                    "against the recorded steering", ", ".join(f"{n} {k}" for n, k in leads.items()))
        return 0
    return values.pop() if values else 0


def base_laps_of(folder, names) -> dict[str, int]:
    """{model: the number of laps it was trained on}, from its checkpoint's metadata."""
    out = {}
    for n in names:
        laps = (read_checkpoint_meta(Path(str(folder)) / f"{n}.safetensors").get("laps") or {}).get("train")
        if laps is not None:
            out[n] = len(laps)
    return out


def closed_loop(pilots: dict, c: DictConfig, out: Path, thresholds=None, shadows: dict | None = None) -> dict:
    """`run_closed_loop` for each pilot with the evaluate config's ``closed_loop`` settings (the video of
    the hierarchical model only), each into ``<out>/closed_loop_<name>``; on a track with forks the
    ``intents`` (or ``destination``) go to the hierarchy's decision engine with the option `thresholds`;
    `shadows`: pilot name -> {name: shadow pilot} for that pilot's run (`run_closed_loop`'s attribution)."""
    intents = c.get("intents")
    intents = list(intents) if isinstance(intents, (list, tuple, ListConfig)) else intents
    return {name: run_closed_loop(pilot, track=str(c.track), laps=int(c.laps), directions=tuple(c.directions),
                                  out_dir=out / f"closed_loop_{name}", seed=int(c.seed),
                                  video=bool(c.video) and name == "hierarchical", intents=intents,
                                  destination=c.get("destination"), thresholds=thresholds,
                                  randomize=bool(c.get("randomize", False)),
                                  shadows=None if shadows is None else shadows.get(name, {}))
            for name, pilot in pilots.items()}


def metrics_for_tracking(res: dict) -> dict[str, float]:
    """The metrics as the flat ``name_<direction>`` figures of an MLflow run."""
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
    return flat


def track(tracking: DictConfig, res: dict, out: Path) -> str:
    """One MLflow run "evaluate": the flat metrics and the report folder's files; returns its id."""
    tr = Tracker.start(tracking, run_name="evaluate", tags={"hmt.kind": "evaluate"})
    tr.log_metrics(metrics_for_tracking(res))
    for p in sorted(out.rglob("*")):
        if p.is_file() and p.suffix in ARTIFACT_SUFFIXES:
            tr.log_artifact(p, str(p.parent.relative_to(out)) if p.parent != out else None)
    tr.end()
    return tr.run_id

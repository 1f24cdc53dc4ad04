"""`python -m hmt_core.demo`: the whole paper on the simulator, from nothing, in one command.

1. records a small simulated dataset (both directions, ground-truth zones) and edits it into
   hmt-frames files (reused on later runs);
2. trains the MCN, the five SRNs and PilotNet (`hmt_core.train.train`, each an MLflow run under one
   parent run "demo"), each on its base laps as in the paper's Table 1, scaled down;
   with ``dagger: N`` (experiment=generalize: 1), then N rounds of DAgger: the trained hierarchy drives the
   training tracks with the expert taking over off the line (``data.pilot_laps``), and the models of
   ``data.pilot_laps.models`` train again with those laps (and the earlier rounds'); each round's starting
   checkpoints stay in ``checkpoints-round<k>``;
3. evaluates on held-out laps and drives closed loop on the simulator (`hmt_core.evaluate`);
4. prints a summary table and the report's path.
"""
from __future__ import annotations

import functools
import shutil
import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from hmt_core.config import hydra_app
from hmt_core.evaluate import evaluate, format_summary
from hmt_core.evaluate.handover import set_handover, set_task_filter
from hmt_core.models.builder import find_model_file
from hmt_core.models.checkpoint import load_models
from hmt_core.models.dispatcher import Dispatcher
from hmt_core.config.schema import handover_value, task_filter_value
from hmt_core.errors import ConfigError
from hmt_core.tasks import get_tasks
from hmt_core.train import headline_metric, train
from hmt_core.train.compose import compose_with, study_paths, train_config
from hmt_core.train.laps import TRAIN_SEED, VAL_SEED, frames_files, role_laps, schedule_entry
from hmt_core.train.tracking import Tracker

from ._common import say

_say = functools.partial(say, "demo")


def train_all(cfg: DictConfig, out: Path, parent_run_id: str | None, names: list[str] | None = None,
              pilot_laps: dict | None = None, tag: str = "", trainer: dict | None = None,
              start: Path | None = None) -> dict[str, dict]:
    """Train every model of the hierarchy and the baseline (or `names`); checkpoints land in out/checkpoints.
    `pilot_laps`: ``data.pilot_laps`` keys for these trainings and `trainer` trainer keys (a DAgger round), `tag`
    their runs' suffix; `start`: the round's starting checkpoints (``reuse_models`` reuses only a checkpoint that
    is not the same file as its start, i.e. one this round already trained)."""
    if names is None:
        names = [cfg.classifier, *get_tasks().with_servants(cfg.get("servants")).servants(), cfg.baseline]
    ckpts = out / "checkpoints"
    ckpts.mkdir(parents=True, exist_ok=True)
    results = {}
    for i, name in enumerate(names, 1):
        if name in results:  # trained already, as another model's distillation teacher
            continue
        dst = ckpts / f"{name}.safetensors"
        fresh = start is not None and dst.is_file() and (start / dst.name).is_file() and \
            dst.read_bytes() == (start / dst.name).read_bytes()
        if cfg.reuse_models and dst.is_file() and not fresh:
            _say(f"({i}/{len(names)}) {name}: reusing {dst}")
            results[name] = {"model": name, "checkpoint": str(dst), "reused": True}
            continue
        extra = {"data": {"pilot_laps": pilot_laps}} if pilot_laps else {}
        if trainer:
            extra["trainer"] = trainer
        tcfg = train_config(cfg, name, out / "train" / f"{name}{tag}",
                            tracking={"run_name": f"{name}{tag}", "parent_run_id": parent_run_id}, **extra)
        teacher = str(tcfg.trainer.distill.teacher or "")
        if teacher and not Path(teacher).is_file() and find_model_file(teacher) is not None:
            # a teacher named by its model (`trainer.distill.teacher: mcn`): trained here first, once
            if teacher not in results:
                results.update(train_all(cfg, out, parent_run_id, names=[teacher], pilot_laps=pilot_laps, tag=tag,
                                         trainer=trainer, start=start))
            path = str(ckpts / f"{teacher}.safetensors")
            tcfg.trainer.distill.teacher = path
            if OmegaConf.select(tcfg, f"schedule.models.{name}.trainer.distill.teacher", default=None) is not None:
                OmegaConf.update(tcfg, f"schedule.models.{name}.trainer.distill.teacher", path)
        laps, epochs = schedule_entry(tcfg, name, tcfg.model.get("schedule_as"))
        _say(f"({i}/{len(names)}) training {name}: {epochs or tcfg.trainer.epochs} epochs on "
             f"{laps or 'all'} base laps")
        t0 = time.time()
        r = train(tcfg)
        r["seconds"] = time.time() - t0
        shutil.copyfile(r["checkpoint"], dst)
        key = headline_metric(r["role"])
        _say(f"    {name}: {key} {r['metrics'][key]:.4g} on held-out laps, {r['n_params']:,} parameters, "
             f"{r['seconds']:.0f} s")
        results[name] = r
    return results


def drive_settings(cfg: DictConfig, out: Path, folder: Path) -> None:
    """The hierarchy of `folder` drives as the evaluation will: its ``task_filter`` and ``handover`` fitted on the
    validation laps (``auto``) and saved beside its checkpoints, where the DAgger round's driver reads them."""
    tasks = get_tasks().with_servants(cfg.get("servants"))
    names = [str(cfg.classifier), *tasks.servants()]
    ecfg = evaluate_config(cfg, out)
    d = Dispatcher.from_registry(load_models(folder, names), classifier=str(cfg.classifier), tasks=tasks)
    trainer = cfg.get("trainer") or {}
    set_task_filter(d, cfg.get("task_filter", 0), ecfg, checkpoints=folder, names=names)
    set_handover(d, cfg.get("handover", 0), ecfg, checkpoints=folder, names=names, lead=int(trainer.get("label_lead", 0)),
                 target="expert" if str(trainer.get("val_target") or trainer.get("target")) == "expert" else "steering")


def dagger_rounds(cfg: DictConfig) -> int:
    """``dagger``: DAgger's rounds after the first training (0: none); one line when it is not a count."""
    n = cfg.get("dagger", 0)
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ConfigError(f"dagger: must be a number of DAgger rounds >= 0, got {n!r}")
    return n


def dagger_round(cfg: DictConfig, out: Path, parent_run_id: str | None, k: int = 1) -> dict[str, dict]:
    """DAgger's round `k` (``dagger: N`` runs rounds 1..N): the checkpoints trained so far are kept in
    ``out/checkpoints-round<k-1>`` (with ``reuse_models``, an existing one is kept as it is), with the task filter
    and handover they drive with (`drive_settings`); the hierarchy of each earlier round drives its laps of
    ``data.pilot_laps`` (`hmt_core.train.laps.pilot_laps`: each round's laps are recorded once), and each model of
    ``data.pilot_laps.models`` trains again on its base laps and all of those, with ``dagger_trainer``'s keys,
    into ``out/checkpoints``."""
    models = [str(m) for m in (cfg.data.get("pilot_laps") or {}).get("models") or []]
    if not models:
        raise ConfigError("dagger: needs data.pilot_laps.models, the models to train again on the laps the "
                          "hierarchy drives")
    ckpts, last = out / "checkpoints", out / f"checkpoints-round{k - 1}"
    if not (cfg.reuse_models and last.is_dir()):
        shutil.rmtree(last, ignore_errors=True)
        shutil.copytree(ckpts, last)
        drive_settings(cfg, out, last)
    rounds = [str(out / f"checkpoints-round{j}") for j in range(k)]
    _say(f"    DAgger round {k}: the hierarchies of {', '.join(rounds)} drive the training tracks; training "
         f"{', '.join(models)} again")
    servants = OmegaConf.to_container(cfg.servants, resolve=True) if cfg.get("servants") else None
    trainer = OmegaConf.to_container(cfg.dagger_trainer, resolve=True) if cfg.get("dagger_trainer") else None
    return train_all(cfg, out, parent_run_id, names=models, tag=f"-dagger{k}", trainer=trainer, start=last,
                     pilot_laps={"checkpoints": rounds, "classifier": str(cfg.classifier), "servants": servants})


def summary_table(results: dict[str, dict], evaluation: dict) -> str:
    lines = ["| model | parameters | held-out metric | train time |", "|---|---:|---|---:|"]
    for name, r in results.items():
        if r.get("reused"):
            lines.append(f"| {name} | | (reused checkpoint) | |")
            continue
        key = headline_metric(r["role"])
        v = r["metrics"][key]
        metric = f"accuracy {100 * v:.1f}%" if key == "test_accuracy" else f"MSE {v:.2f}"
        lines.append(f"| {name} | {r['n_params']:,} | {metric} | {r['seconds']:.0f} s |")
    return "\n".join(lines)


def evaluate_config(cfg: DictConfig, out: Path) -> DictConfig:
    """The evaluate config of the demo's last step: its checkpoints and report folder under `out`, and
    the demo's data, closed-loop, tracking, handover and task-filter settings (an experiment bundle's included)."""
    return compose_with("evaluate", checkpoints=str(out / "checkpoints"), out_dir=str(out / "report"),
                        classifier=cfg.classifier, servants=cfg.get("servants") or {}, baseline=cfg.baseline,
                        paths=study_paths(cfg), tracking={"enabled": cfg.tracking.enabled},
                        handover=handover_value(cfg.get("handover"), allow_auto=True),
                        task_filter=task_filter_value(cfg.get("task_filter"), allow_auto=True),
                        data=cfg.data, closed_loop=cfg.closed_loop,
                        expert_reference=cfg.get("expert_reference") or {"laps": 0})


def run_demo(cfg: DictConfig) -> dict:
    t0 = time.time()
    out = Path(str(cfg.out_dir))
    out.mkdir(parents=True, exist_ok=True)
    _say(f"output folder {out}; data folder {cfg.paths.data_dir}")
    n_train, n_val, n_test = role_laps(cfg.data, "train")
    _say(f"1/3 data: {n_train} training + {f'{n_val} validation + ' if n_val else ''}{n_test} held-out test laps "
         f"per direction on track {cfg.data.track} (recorded on first use, reused after)")
    for key, role, what in (("val_tracks", "val", "validation"), ("test_tracks", "test", "test")):
        if cfg.data.get(key):
            _say(f"    and {sum(role_laps(cfg.data, role))} {what} laps per direction on each of data.{key} {cfg.data[key]}")
    for key, role, what in (("val_seeds", VAL_SEED, "validation"), ("train_seeds", TRAIN_SEED, "training")):
        if cfg.data.get(key) is not None:
            _say(f"    and {sum(role_laps(cfg.data, role))} {what} laps per direction on each training track at "
                 f"each of data.{key} {cfg.data[key]}")
    tcfg = train_config(cfg, cfg.classifier)
    files = frames_files(tcfg.data, tcfg.paths.data_dir, progress=bool(tcfg.trainer.progress))
    _say(f"    {len(files)} laps ready ({time.time() - t0:.0f} s)")
    parent = Tracker.start(cfg.tracking, run_name="demo", tags={"hmt.kind": "demo"}) if cfg.tracking.enabled else None
    _say("2/3 training the MCN, the SRNs and PilotNet")
    results = train_all(cfg, out, parent.run_id if parent else None)
    for k in range(1, dagger_rounds(cfg) + 1):
        results.update({f"{name} (DAgger {k})": r for name, r in
                        dagger_round(cfg, out, parent.run_id if parent else None, k).items()})
    _say("3/3 evaluating on held-out laps and driving closed loop")
    ecfg = evaluate_config(cfg, out)
    if parent:
        parent.end()
    evaluation = evaluate(ecfg)
    table = summary_table(results, evaluation)
    (out / "summary.md").write_text(table + "\n\n" + format_summary(evaluation) + "\n")
    print("\n" + table + "\n")
    print(format_summary(evaluation))
    _say(f"done in {(time.time() - t0) / 60:.1f} min; report: {evaluation['report']}")
    return {"train": results, "evaluation": evaluation, "seconds": time.time() - t0}


@hydra_app("demo", forwards=("data", "trainer"))
def main(cfg: DictConfig) -> None:
    run_demo(cfg)


if __name__ == "__main__":
    main()

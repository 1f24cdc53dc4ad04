"""`python -m hmt_core.demo`: the whole paper on the simulator, from nothing, in one command.

1. records a small simulated dataset (both directions, ground-truth zones) and edits it into
   hmt-frames files (reused on later runs);
2. trains the MCN, the five SRNs and PilotNet (`hmt_core.train.train`, each an MLflow run under one
   parent run "demo"), each on its base laps as in the paper's Table 1, scaled down;
3. evaluates on held-out laps and drives closed loop on the simulator (`hmt_core.evaluate`);
4. prints a summary table and the report's path.
"""
from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from hmt_core.config import compose, hydra_app
from hmt_core.tasks import get_tasks
from hmt_core.train.laps import schedule_entry

log = logging.getLogger(__name__)


def _say(msg: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def train_all(cfg: DictConfig, out: Path, parent_run_id: str | None) -> dict[str, dict]:
    """Train every model of the hierarchy and the baseline; checkpoints land in out/checkpoints."""
    from hmt_core.train.core import train

    tasks = get_tasks()
    names = [cfg.classifier, *[t.servant for t in tasks], cfg.baseline]
    ckpts = out / "checkpoints"
    ckpts.mkdir(parents=True, exist_ok=True)
    results = {}
    for i, name in enumerate(names, 1):
        dst = ckpts / f"{name}.safetensors"
        if cfg.reuse_models and dst.is_file():
            _say(f"({i}/{len(names)}) {name}: reusing {dst}")
            results[name] = {"model": name, "checkpoint": str(dst), "reused": True}
            continue
        overrides = [f"model={name}", f"paths.run_dir={out / 'train' / name}", f"seed={cfg.seed}",
                     f"paths.data_dir={cfg.paths.data_dir}", f"paths.output_dir={cfg.paths.output_dir}",
                     f"tracking.enabled={cfg.tracking.enabled}", f"tracking.run_name={name}",
                     *forwarded(cfg)]
        if parent_run_id:
            overrides.append(f"tracking.parent_run_id={parent_run_id}")
        tcfg = compose("train", overrides)
        laps, epochs = schedule_entry(tcfg, name)
        _say(f"({i}/{len(names)}) training {name}: {epochs or tcfg.trainer.epochs} epochs on "
             f"{laps or 'all'} base laps")
        t0 = time.time()
        r = train(tcfg)
        r["seconds"] = time.time() - t0
        shutil.copyfile(r["checkpoint"], dst)
        key = "test_accuracy" if r["role"] == "classifier" else "test_mse"
        _say(f"    {name}: {key} {r['metrics'][key]:.4g} on held-out laps, {r['n_params']:,} parameters, "
             f"{r['seconds']:.0f} s")
        results[name] = r
    return results


def _value(v) -> str:
    """A value in Hydra's override grammar (dicts and lists included)."""
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}:{_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_value(x) for x in v) + "]"
    if v is None:
        return "null"
    if isinstance(v, str) and not v.replace("_", "").replace("-", "").replace(".", "").replace("/", "").isalnum():
        return "'" + v.replace("'", "\\'") + "'"
    return str(v)


def forwarded(cfg: DictConfig) -> list[str]:
    """The demo's data./trainer. keys as overrides of a training config, and its schedule whole."""
    out = [f"++data.{k}={_value(v)}" for k, v in _flat(cfg.data)]  # ++: set, whether or not the key exists
    out += [f"++trainer.{k}={_value(v)}" for k, v in _flat(cfg.get("trainer"))]
    if cfg.get("schedule") is not None:
        out.append(f"schedule={_value(OmegaConf.to_container(cfg.schedule, resolve=True))}")
    return out


def _flat(d, prefix=""):
    if d is None:
        return []
    d = OmegaConf.to_container(d, resolve=True) if not isinstance(d, dict) else d
    out: list = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out += _flat(v, key + ".")
        else:
            out.append((key, "null" if v is None else v))
    return out


def summary_table(results: dict[str, dict], evaluation: dict) -> str:
    lines = ["| model | parameters | held-out metric | train time |", "|---|---:|---|---:|"]
    for name, r in results.items():
        if r.get("reused"):
            lines.append(f"| {name} | | (reused checkpoint) | |")
            continue
        key = "test_accuracy" if r["role"] == "classifier" else "test_mse"
        v = r["metrics"][key]
        metric = f"accuracy {100 * v:.1f}%" if key == "test_accuracy" else f"MSE {v:.2f}"
        lines.append(f"| {name} | {r['n_params']:,} | {metric} | {r['seconds']:.0f} s |")
    return "\n".join(lines)


def evaluate_config(cfg: DictConfig, out: Path) -> DictConfig:
    """The evaluate config of the demo's last step: its checkpoints and report folder under `out`, and
    the demo's data, closed-loop, tracking and handover settings (an experiment bundle's included)."""
    from hmt_core.models.dispatcher import handover_value

    return compose("evaluate", [f"checkpoints={out / 'checkpoints'}", f"out_dir={out / 'report'}",
                                f"paths.data_dir={cfg.paths.data_dir}", f"paths.output_dir={cfg.paths.output_dir}",
                                f"tracking.enabled={cfg.tracking.enabled}",
                                f"handover={handover_value(cfg.get('handover'), allow_auto=True)}",
                                *[f"++data.{k}={_value(v)}" for k, v in _flat(cfg.data)],
                                *[f"closed_loop.{k}={v}" for k, v in _flat(cfg.closed_loop)]])


def run_demo(cfg: DictConfig) -> dict:
    from hmt_core.evaluate.core import evaluate, format_summary
    from hmt_core.train.tracking import Tracker
    from hmt_core.train.laps import frames_files, laps_per_direction

    t0 = time.time()
    out = Path(str(cfg.out_dir))
    out.mkdir(parents=True, exist_ok=True)
    _say(f"output folder {out}; data folder {cfg.paths.data_dir}")
    n_train, n_val, n_test = laps_per_direction(cfg.data)
    _say(f"1/3 data: {n_train} training + {f'{n_val} validation + ' if n_val else ''}{n_test} held-out test laps "
         f"per direction on track {cfg.data.track} (recorded on first use, reused after)")
    tcfg = compose("train", [*forwarded(cfg), f"paths.data_dir={cfg.paths.data_dir}"])
    files = frames_files(tcfg)
    _say(f"    {len(files)} laps ready ({time.time() - t0:.0f} s)")
    parent = Tracker.start(cfg.tracking, run_name="demo", tags={"hmt.kind": "demo"}) if cfg.tracking.enabled else None
    _say("2/3 training the MCN, the SRNs and PilotNet")
    results = train_all(cfg, out, parent.run_id if parent else None)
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

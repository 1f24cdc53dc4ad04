"""`python -m hmt_core.runs`: the training runs in MLflow as a table.

Columns: start time, run name, model, parameter count, the key held-out metric (``test_mse`` for a
servant, ``test_accuracy`` for a classifier, ``best_objective`` for a sweep's parent), status, run id
and parent run id. A multirun's children are listed under their parent.

    python -m hmt_core.runs                      # newest 50 runs of experiment "hmt"
    python -m hmt_core.runs limit=200 model=srn_zone2 format=markdown
    python -m hmt_core.runs parent=<run id>      # the jobs of one sweep
    python -m hmt_core.runs pareto=<run id>      # a search's trials: live cost against validation figure

``pareto=<parent run id>`` lists the trials of one sweep (an ``hparams_search`` bundle) by their live
cost (``step_macs``: MACs per live step; ``params``) and the validation figure they were chosen on
(``val_mse`` for a servant, ``val_accuracy`` for the classifier; never a test figure), and marks the
Pareto front: the trials no other trial beats on both cost and figure at once. The finalist (``F``)
is the trial the search's own objective ranks first (``objective=shallow``: the cheapest within the
quality bound, else the nearest to it; without an objective, the best validation figure; ties: the
fewer MACs), among those with at most ``max_params`` weights when it is given; the layer values that
differ between the trials (what the search chose) are printed for it below the table, to be written
into the model's YAML.
"""
from __future__ import annotations

from hmt_core.config import hydra_app
from hmt_core.errors import ConfigError
from hmt_core.train.tracking import get_client, sqlite_path


def _fmt_metric(name: str | None, value: float | None) -> str:
    if name is None or value is None:
        return ""
    if name.endswith("accuracy"):
        return f"{name}={100 * value:.1f}%"
    return f"{name}={value:.4g}"


def _store(tcfg):
    """(MLflow client, the tracking config's experiment, the parent-run tag's name); one line if either
    the store or the experiment is not there."""
    db = sqlite_path(str(tcfg.uri))
    if db is not None and not db.exists():
        raise ConfigError("no MLflow database yet (train something first)", path=db)
    from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID  # slow: only once there is a store

    client = get_client(str(tcfg.uri))
    exp = client.get_experiment_by_name(str(tcfg.experiment))
    if exp is None:
        raise ConfigError(f"no MLflow experiment named {tcfg.experiment!r} in {tcfg.uri}")
    return client, exp, MLFLOW_PARENT_RUN_ID


def run_rows(tcfg, limit: int = 50, model: str | None = None, parent: str | None = None) -> list[dict]:
    """Runs of the tracking config's experiment, newest first, parents followed by their children."""
    import time

    client, exp, parent_tag = _store(tcfg)
    filt = []
    if model:
        filt.append(f"tags.`hmt.model` = '{model}'")
    if parent:
        filt.append(f"tags.`{parent_tag}` = '{parent}'")
    runs = client.search_runs([exp.experiment_id], filter_string=" and ".join(filt),
                              order_by=["attributes.start_time DESC"], max_results=int(limit))
    rows = []
    for r in runs:
        m, tags = r.data.metrics, r.data.tags
        role = tags.get("hmt.role")
        key = {"servant": "test_mse", "classifier": "test_accuracy"}.get(role or "")
        if tags.get("hmt.kind") == "multirun":
            key = "best_objective" if "best_objective" in m else None
        n_params = m.get("n_params")
        rows.append({
            "start": time.strftime("%Y-%m-%d %H:%M", time.localtime(r.info.start_time / 1000)),
            "name": r.info.run_name or "", "model": tags.get("hmt.model", ""),
            "params": f"{int(n_params):,}" if n_params is not None else "",
            "metric": _fmt_metric(key, m.get(key) if key else None),
            "objective": f"{m['objective']:.4g}" if "objective" in m else "",
            "status": r.info.status, "run_id": r.info.run_id, "parent": tags.get(parent_tag, ""),
            "kind": tags.get("hmt.kind", ""),
        })
    # parents first, each followed by its children (newest first within each level)
    ids = {r["run_id"] for r in rows}
    children: dict[str, list[dict]] = {}
    top = []
    for r in rows:
        if r["parent"] and r["parent"] in ids:
            children.setdefault(r["parent"], []).append(r)
        else:
            top.append(r)
    ordered = []
    for r in top:
        ordered.append(r)
        for c in sorted(children.get(r["run_id"], []), key=lambda c: c["name"]):
            ordered.append({**c, "name": "  " + c["name"]})
    return ordered


COLUMNS = ["start", "name", "model", "params", "metric", "objective", "status", "run_id", "parent"]
PARETO_COLUMNS = ["front", "finalist", "name", "macs", "params", "val", "objective", "run_id"]


def pareto_front(points: list[tuple[float, float]]) -> list[bool]:
    """For (cost, error) pairs, lower both better: whether each is on the Pareto front (no other point
    is at most as costly and at most as wrong, and strictly better in one)."""
    return [not any(c2 <= c and e2 <= e and (c2 < c or e2 < e) for c2, e2 in points) for c, e in points]


def pareto_rows(tcfg, parent: str, max_params: int | None = None) -> list[dict]:
    """The finished trials of sweep `parent` with their live cost and validation figure, cheapest first,
    ``front`` marking the Pareto front of (MACs per live step, validation error), ``finalist`` the best
    objective (else validation figure) within `max_params` weights (the row's ``searched``: its layer
    values that differ between the trials)."""
    client, exp, parent_tag = _store(tcfg)
    runs = client.search_runs([exp.experiment_id], filter_string=f"tags.`{parent_tag}` = '{parent}'",
                              max_results=10000)
    trials = []
    for r in runs:
        m = r.data.metrics
        key = "val_accuracy" if "val_accuracy" in m else "val_mse" if "val_mse" in m else None
        if r.info.status != "FINISHED" or key is None or "step_macs" not in m:
            continue
        err = 1.0 - m[key] if key == "val_accuracy" else m[key]
        trials.append((r, key, float(m["step_macs"]), float(err)))
    if not trials:
        raise ConfigError(f"pareto: run {parent!r} has no finished trial with step_macs and a validation "
                          "figure (val_mse / val_accuracy; trials need data.val_laps_per_direction >= 1)")
    front = pareto_front([(c, e) for _, _, c, e in trials])
    fits = [t for t in trials if max_params is None or t[0].data.metrics.get("n_params", float("inf")) <= max_params]
    if not fits:
        raise ConfigError(f"max_params: no trial of run {parent!r} has at most {max_params:,} weights")
    best = min(fits, key=lambda t: (round(t[0].data.metrics.get("objective", t[3]), 6), t[2]))[0].info.run_id
    layer_keys = sorted({k for r, *_ in trials for k in r.data.params if k.startswith("model.layers.")})
    searched = [k for k in layer_keys if len({r.data.params.get(k) for r, *_ in trials}) > 1]
    rows = []
    for (r, key, macs, _), on in sorted(zip(trials, front), key=lambda t: (t[0][2], t[0][3])):
        m = r.data.metrics
        rows.append({"front": "*" if on else "", "finalist": "F" if r.info.run_id == best else "",
                     "name": r.info.run_name or "", "macs": f"{int(macs):,}",
                     "params": f"{int(m['n_params']):,}" if "n_params" in m else "",
                     "val": _fmt_metric(key, m[key]),
                     "objective": f"{m['objective']:.4g}" if "objective" in m else "", "run_id": r.info.run_id,
                     "searched": " ".join(f"{k}={r.data.params.get(k)}" for k in searched)})
    return rows


def format_table(rows: list[dict], fmt: str = "table", columns: list[str] | None = None) -> str:
    COLS = columns or COLUMNS
    if fmt == "csv":
        import csv
        import io

        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=COLS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
        return buf.getvalue().rstrip("\n")
    cols = [c for c in COLS if c != "objective" or any(r["objective"] for r in rows)]
    if fmt == "markdown":
        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(str(r[c]).strip() for c in cols) + " |" for r in rows]
        return "\n".join(lines)
    width = {c: max([len(c)] + [len(str(r[c])) for r in rows]) for c in cols}
    lines = ["  ".join(c.ljust(width[c]) for c in cols), "  ".join("-" * width[c] for c in cols)]
    lines += ["  ".join(str(r[c]).ljust(width[c]) for c in cols) for r in rows]
    return "\n".join(lines)


@hydra_app("runs")
def main(cfg) -> None:
    if cfg.format not in ("table", "markdown", "csv"):
        raise ConfigError(f"format: must be table, markdown or csv, got {cfg.format!r}")
    if cfg.get("pareto"):
        rows = pareto_rows(cfg.tracking, str(cfg.pareto), cfg.get("max_params"))
        print(format_table(rows, cfg.format, PARETO_COLUMNS))
        n = sum(r["front"] == "*" for r in rows)
        print(f"{len(rows)} trials, {n} on the Pareto front (*) of MACs per live step against the validation figure")
        (fin,) = [r for r in rows if r["finalist"]]
        within = f" within {int(cfg.max_params):,} weights" if cfg.get("max_params") is not None else ""
        print(f"finalist (F, the search's best objective{within}): {fin['name']} {fin['run_id']}: {fin['searched']}")
        return
    rows = run_rows(cfg.tracking, limit=cfg.limit, model=cfg.get("model"), parent=cfg.get("parent"))
    if not rows:
        print(f"no runs in experiment {cfg.tracking.experiment!r} ({cfg.tracking.uri})")
        return
    print(format_table(rows, cfg.format))


if __name__ == "__main__":
    main()

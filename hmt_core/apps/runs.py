"""`python -m hmt_core.runs`: the training runs in MLflow as a table.

Columns: start time, run name, model, parameter count, the key held-out metric (``test_mse`` for a
servant, ``test_accuracy`` for a classifier, ``best_objective`` for a sweep's parent), status, run id
and parent run id. A multirun's children are listed under their parent.

    python -m hmt_core.runs                      # newest 50 runs of experiment "hmt"
    python -m hmt_core.runs limit=200 model=srn_zone2 format=markdown
    python -m hmt_core.runs parent=<run id>      # the jobs of one sweep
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


def run_rows(tcfg, limit: int = 50, model: str | None = None, parent: str | None = None) -> list[dict]:
    """Runs of the tracking config's experiment, newest first, parents followed by their children."""
    import time

    db = sqlite_path(str(tcfg.uri))
    if db is not None and not db.exists():
        raise ConfigError("no MLflow database yet (train something first)", path=db)
    from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID  # slow: only once there is a store

    client = get_client(str(tcfg.uri))
    exp = client.get_experiment_by_name(str(tcfg.experiment))
    if exp is None:
        raise ConfigError(f"no MLflow experiment named {tcfg.experiment!r} in {tcfg.uri}")
    filt = []
    if model:
        filt.append(f"tags.`hmt.model` = '{model}'")
    if parent:
        filt.append(f"tags.`{MLFLOW_PARENT_RUN_ID}` = '{parent}'")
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
            "status": r.info.status, "run_id": r.info.run_id, "parent": tags.get(MLFLOW_PARENT_RUN_ID, ""),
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


def format_table(rows: list[dict], fmt: str = "table") -> str:
    if fmt == "csv":
        import csv
        import io

        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
        return buf.getvalue().rstrip("\n")
    cols = [c for c in COLUMNS if c != "objective" or any(r["objective"] for r in rows)]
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
    rows = run_rows(cfg.tracking, limit=cfg.limit, model=cfg.get("model"), parent=cfg.get("parent"))
    if not rows:
        print(f"no runs in experiment {cfg.tracking.experiment!r} ({cfg.tracking.uri})")
        return
    print(format_table(rows, cfg.format))


if __name__ == "__main__":
    main()

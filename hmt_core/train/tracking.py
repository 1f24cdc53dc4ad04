"""MLflow tracking for training runs, through `MlflowClient` only (no global "active run" state, so a
process can train many models in a row, as the demo does).

- The store is a SQLite database (``tracking.uri``, default ``sqlite:///<output_dir>/mlflow.db``);
  MLflow 3 refuses the old file store. Artifacts are plain files under ``tracking.artifact_dir``: the
  experiment is created with that artifact location.
- A Hydra multirun is ONE parent run with a child run per job. `MultirunParentCallback` (listed under
  ``hydra.callbacks`` in ``conf/train.yaml``) creates the database, the experiment and the parent run
  in the launching process before any job starts, and writes the parent's id to
  ``<sweep dir>/mlflow_parent.json``; every job (in-process, joblib worker or SLURM job via submitit)
  reads it there, so parallel jobs never race to create a fresh SQLite file.
- A fresh SQLite database gets its schema once: MLflow builds it on first use, and two processes doing
  so at once both fail (``duplicate column name``, ``table ... already exists``). `get_client` builds it
  under a file lock beside the database (``mlflow.db.lock``), so trainings started together on a fresh
  machine (two terminals, a joblib sweep) wait for each other instead.
- Writes are retried a few times when SQLite reports that the database is locked (parallel jobs).
"""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import yaml
from filelock import FileLock
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import OmegaConf

PARENT_FILE = "mlflow_parent.json"
_log = logging.getLogger(__name__)


def _quiet() -> None:
    for name in ("alembic", "alembic.runtime.migration", "mlflow.store.db.utils"):
        logging.getLogger(name).setLevel(logging.WARNING)


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///...`` URI (None for other stores)."""
    if uri.startswith("sqlite:///"):
        return Path(uri[len("sqlite:///"):])
    return None


def _retry(fn, *args, tries: int = 6, **kwargs):
    for i in range(tries):
        try:
            return fn(*args, **kwargs)
        except Exception as e:  # only "database is locked" is retried
            if "locked" not in str(e).lower() or i == tries - 1:
                raise
            time.sleep(0.2 * 2**i)
    return None  # pragma: no cover


def get_client(uri: str):
    """An MlflowClient on `uri`. For SQLite: the database's folder created first, and its schema built
    (or checked) under a file lock, so that processes opening a fresh database at once do not race."""
    _quiet()
    from mlflow.tracking import MlflowClient

    db = sqlite_path(uri)
    if db is None:
        return _retry(MlflowClient, tracking_uri=uri)
    db.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(db) + ".lock"):
        client = _retry(MlflowClient, tracking_uri=uri)
        _retry(client.search_experiments, max_results=1)  # the store's first use builds the schema
    return client


def get_experiment_id(client, name: str, artifact_dir: str | Path | None) -> str:
    """The experiment's id, created (with its artifact location) if it does not exist yet."""
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    loc = Path(artifact_dir).resolve().as_uri() if artifact_dir else None
    try:
        return client.create_experiment(name, artifact_location=loc)
    except Exception:  # another process created it first
        exp = client.get_experiment_by_name(name)
        if exp is None:
            raise
        return exp.experiment_id


def open_experiment(tcfg) -> tuple[Any, str]:
    """(client, experiment id) for a ``tracking`` config section."""
    client = get_client(str(tcfg.uri))
    return client, _retry(get_experiment_id, client, str(tcfg.experiment), tcfg.get("artifact_dir"))


def flatten(d: Any, prefix: str = "") -> dict[str, str]:
    """Nested dicts/lists -> {"a.b.0.c": "value"} (MLflow params are strings of <= 6000 characters)."""
    out: dict[str, str] = {}
    if isinstance(d, dict):
        items = d.items()
    elif isinstance(d, (list, tuple)):
        items = enumerate(d)
    else:
        return {prefix: str(d)[:6000]}
    if not items and prefix:
        out[prefix] = "[]" if isinstance(d, (list, tuple)) else "{}"
    for k, v in items:
        out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


class Tracker:
    """One MLflow run. ``Tracker.disabled()`` gives a tracker whose methods do nothing (tracking off,
    or a data-parallel rank other than 0)."""

    def __init__(self, client=None, run_id: str | None = None, experiment_id: str | None = None):
        self.client, self.run_id, self.experiment_id = client, run_id, experiment_id

    @classmethod
    def disabled(cls) -> Tracker:
        return cls()

    @property
    def enabled(self) -> bool:
        return self.client is not None

    @classmethod
    def start(cls, tcfg, run_name: str, parent_run_id: str | None = None, tags: dict | None = None,
              resume_run_id: str | None = None) -> Tracker:
        from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID

        client, exp_id = open_experiment(tcfg)
        if resume_run_id:
            try:
                run = client.get_run(resume_run_id)
                client.update_run(resume_run_id, status="RUNNING")
                return cls(client, run.info.run_id, run.info.experiment_id)
            except Exception:  # noqa: BLE001 - the old run is gone (other store): start a new one
                _log.warning("MLflow run %s not found in %s; starting a new run", resume_run_id, tcfg.uri)
        all_tags = {str(k): str(v) for k, v in (tcfg.get("tags") or {}).items()}
        all_tags.update({str(k): str(v) for k, v in (tags or {}).items()})
        if parent_run_id:
            all_tags[MLFLOW_PARENT_RUN_ID] = parent_run_id
        run = _retry(client.create_run, exp_id, run_name=run_name, tags=all_tags)
        return cls(client, run.info.run_id, exp_id)

    def log_params(self, params: dict[str, Any]) -> None:
        if not self.enabled:
            return
        from mlflow.entities import Param

        have = set(self.client.get_run(self.run_id).data.params)
        items = [Param(k[:250], str(v)[:6000]) for k, v in params.items() if k[:250] not in have]
        for i in range(0, len(items), 100):
            _retry(self.client.log_batch, self.run_id, params=items[i:i + 100])

    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        if not self.enabled:
            return
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [Metric(k, float(v), now, int(step or 0)) for k, v in metrics.items() if v is not None]
        for i in range(0, len(items), 500):
            _retry(self.client.log_batch, self.run_id, metrics=items[i:i + 500])

    def set_tags(self, tags: dict[str, Any]) -> None:
        if not self.enabled:
            return
        from mlflow.entities import RunTag

        _retry(self.client.log_batch, self.run_id, tags=[RunTag(str(k), str(v)) for k, v in tags.items()])

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        if self.enabled:
            _retry(self.client.log_artifact, self.run_id, str(path), artifact_path)

    def log_text(self, text: str, name: str) -> None:
        if self.enabled:
            _retry(self.client.log_text, self.run_id, text, name)

    def end(self, status: str = "FINISHED") -> None:
        if self.enabled:
            _retry(self.client.set_terminated, self.run_id, status)


# --- multirun: one parent run ----------------------------------------------------------------------


def _select(cfg, key, default=None):
    v = OmegaConf.select(cfg, key, default=default)
    return default if v is None else v


def multirun_parent_id() -> str | None:
    """Inside a Hydra multirun job: the parent run id written by `MultirunParentCallback`."""
    try:
        if not HydraConfig.initialized():
            return None
        hc = HydraConfig.get()
        if hc.mode != RunMode.MULTIRUN:
            return None
        f = Path(hc.sweep.dir) / PARENT_FILE
    except Exception:  # noqa: BLE001 - no Hydra context
        return None
    if f.is_file():
        return json.loads(f.read_text()).get("run_id")
    return None


class MultirunParentCallback(Callback):
    """Hydra callback: one MLflow parent run per multirun, created before the first job starts."""

    def on_multirun_start(self, config, **kwargs) -> None:
        if not _select(config, "tracking.enabled", True):
            return
        tcfg = OmegaConf.create({
            "uri": str(_select(config, "tracking.uri")),
            "experiment": str(_select(config, "tracking.experiment", "hmt")),
            "artifact_dir": _select(config, "tracking.artifact_dir"),
            "tags": OmegaConf.to_container(_select(config, "tracking.tags", {})) or {},
        })
        sweep_dir = Path(str(config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        overrides = list(_select(config, "hydra.overrides.task", []))
        sweeper = str(_select(config, "hydra.sweeper._target_", "?")).rsplit(".", 1)[-1]
        name = _select(config, "tracking.run_name") or f"sweep {_select(config, 'model.name', '')}".strip()
        tracker = Tracker.start(tcfg, run_name=str(name), tags={
            "hmt.kind": "multirun", "hmt.sweep_dir": str(sweep_dir), "hmt.sweeper": sweeper,
            "hmt.overrides": " ".join(overrides)[:5000], "hmt.model": _select(config, "model.name", ""),
        })
        tracker.log_params({"sweep.overrides": " ".join(overrides), "sweep.sweeper": sweeper})
        (sweep_dir / PARENT_FILE).write_text(json.dumps({
            "run_id": tracker.run_id, "experiment_id": tracker.experiment_id, "uri": tcfg.uri}))

    def on_multirun_end(self, config, **kwargs) -> None:
        f = Path(str(config.hydra.sweep.dir)) / PARENT_FILE
        if not f.is_file():
            return
        info = json.loads(f.read_text())
        client = get_client(info["uri"])
        tracker = Tracker(client, info["run_id"], info["experiment_id"])
        results = Path(str(config.hydra.sweep.dir)) / "optimization_results.yaml"
        if results.is_file():  # written by the Optuna sweeper: best parameters and objective value
            tracker.log_artifact(results)
            try:
                best = yaml.safe_load(results.read_text()) or {}
            except yaml.YAMLError as e:
                _log.warning("cannot read %s: %s", results, e)
                best = {}
            if "best_value" in best:
                tracker.log_metrics({"best_objective": float(best["best_value"])})
            tracker.set_tags({f"best.{k}": v for k, v in (best.get("best_params") or {}).items()})
        tracker.end("FINISHED")

"""The MLflow store under parallel jobs: processes that open one fresh SQLite database at the same moment
all get a working client (MLflow builds the schema on first use; unguarded, all but one of them fail
with "duplicate column name" or "table ... already exists"). Real processes, a real SQLite store."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from mlflow.tracking import MlflowClient

ROOT = Path(__file__).resolve().parents[1]

CHILD = """
import sys, time
from pathlib import Path
from hmt_core.train.tracking import get_client, get_experiment_id
uri, ready, go, name = sys.argv[1:5]
Path(ready).touch()
while not Path(go).exists():
    time.sleep(0.005)
client = get_client(uri)
print(get_experiment_id(client, name, None))
"""


def test_processes_opening_a_fresh_store_at_once_all_get_a_client(tmp_path):
    db = tmp_path / "store" / "mlflow.db"
    uri = f"sqlite:///{db}"
    go = tmp_path / "go"
    n = 3
    procs = [subprocess.Popen([sys.executable, "-c", CHILD, uri, str(tmp_path / f"ready{i}"), str(go), "shared"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(n)]
    deadline = time.monotonic() + 300
    while not all((tmp_path / f"ready{i}").exists() for i in range(n)):  # all imported: release them together
        assert time.monotonic() < deadline and all(p.poll() is None for p in procs), "a child died before the start"
        time.sleep(0.01)
    go.touch()
    outs = [p.communicate(timeout=300) for p in procs]
    errors = [err.strip().splitlines()[-1] for p, (_, err) in zip(procs, outs) if p.returncode != 0]
    assert errors == []
    ids = {out.strip() for out, _ in outs}
    assert len(ids) == 1  # one experiment, created once
    exp = MlflowClient(tracking_uri=uri).get_experiment_by_name("shared")
    assert exp is not None and {exp.experiment_id} == ids

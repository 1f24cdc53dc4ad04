"""`hmt runs pareto=<sweep>`: a search's trials by live cost (MACs per live step) against the validation
figure they were chosen on, the Pareto front marked; on a real MLflow store (SQLite), through the CLI."""
import csv
import subprocess
import sys
from pathlib import Path

import pytest

from hmt_core.apps.runs import pareto_front

HMT = str(Path(sys.executable).with_name("hmt"))


def test_pareto_front_keeps_the_points_nothing_beats_on_both():
    pts = [(10, 5.0), (20, 4.0), (20, 6.0), (30, 4.0), (5, 9.0), (5, 9.0)]
    assert pareto_front(pts) == [True, True, False, False, True, True]


@pytest.fixture
def store(tmp_path):
    import mlflow
    from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID

    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    exp = client.create_experiment("hmt", artifact_location=str(tmp_path / "mlartifacts"))
    parent = client.create_run(exp, run_name="srn_zone2_lean", tags={"hmt.kind": "multirun"})
    trials = {"t0": (4e6, 7.5), "t1": (2e6, 9.1), "t2": (6e6, 7.9), "t3": (1e6, 12.0), "t4": (3e6, 7.2)}
    for name, (macs, val) in trials.items():
        r = client.create_run(exp, run_name=name, tags={MLFLOW_PARENT_RUN_ID: parent.info.run_id,
                                                        "hmt.model": "srn_zone2", "hmt.role": "servant"})
        for k, v in {"step_macs": macs, "n_params": macs / 10, "val_mse": val, "test_mse": 1.0}.items():
            client.log_metric(r.info.run_id, k, v)
        client.log_param(r.info.run_id, "model.layers.1.out", int(macs / 1e6))
        client.log_param(r.info.run_id, "model.layers.1.kernel", 5)
        client.set_terminated(r.info.run_id)
    failed = client.create_run(exp, run_name="crashed", tags={MLFLOW_PARENT_RUN_ID: parent.info.run_id})
    client.log_metric(failed.info.run_id, "step_macs", 1.0)
    client.set_terminated(failed.info.run_id, status="FAILED")
    return tmp_path, parent.info.run_id


def test_hmt_runs_pareto_marks_the_front_on_validation_figures(store):
    out, parent = store
    r = subprocess.run([HMT, "runs", f"pareto={parent}", f"paths.output_dir={out}", "format=csv"],
                       capture_output=True, text=True, cwd=out)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert lines[0] == "front,finalist,name,macs,params,val,objective,run_id"
    rows = list(csv.reader(lines[1:-2]))
    # cheapest first; t2 (6e6, 7.9) is beaten by t4 (3e6, 7.2), t0 (4e6, 7.5) too; the failed run is left out
    assert [(f, n) for f, _, n, *_ in rows] == [("*", "t3"), ("*", "t1"), ("*", "t4"), ("", "t0"), ("", "t2")]
    assert [n for _, f, n, *_ in rows if f] == ["t4"]  # no objective logged: the best validation figure
    assert all(row[5].startswith("val_mse=") for row in rows) and "test" not in r.stdout
    assert lines[-2].startswith("5 trials, 3 on the Pareto front")
    assert lines[-1].startswith("finalist (F, the search's best objective): t4 ") and lines[-1].endswith(
        ": model.layers.1.out=3")  # only the values the trials differ in


def test_hmt_runs_pareto_finalist_within_a_weight_budget(store):
    out, parent = store
    r = subprocess.run([HMT, "runs", f"pareto={parent}", f"paths.output_dir={out}", "max_params=250000"],
                       capture_output=True, text=True, cwd=out)
    assert r.returncode == 0, r.stderr
    # t4 (300,000 weights) and t0, t2 are over the budget: t1 (200,000, val 9.1) beats t3 (100,000, val 12.0)
    assert "finalist (F, the search's best objective within 250,000 weights): t1 " in r.stdout
    r = subprocess.run([HMT, "runs", f"pareto={parent}", f"paths.output_dir={out}", "max_params=10"],
                       capture_output=True, text=True, cwd=out)
    assert r.returncode == 2 and "max_params: no trial" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_hmt_runs_pareto_of_a_run_without_trials_is_one_line(store):
    out, _ = store
    r = subprocess.run([HMT, "runs", "pareto=no-such-run", f"paths.output_dir={out}"], capture_output=True,
                       text=True, cwd=out)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "no finished trial" in r.stderr

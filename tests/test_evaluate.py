"""`hmt_core.evaluate` on real simulated held-out laps with real (untrained) checkpoints: every number
in the report agrees with the dispatcher's own paths, and the report, plots, video and MLflow run exist."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from hmt_core.models.builder import build_model
from hmt_core.models.checkpoint import TASK_FILTER_FILE, load_checkpoint, load_fit, save_checkpoint
from hmt_core.config import compose
from hmt_core.drive import load_pilot
from hmt_core.errors import ConfigError
from hmt_core.models.dispatcher import TASK_FILTER_GRID, Dispatcher, SingleServant
from hmt_core.models.checkpoint import load_models
from hmt_core.evaluate import evaluate, format_summary, pooled_mse, quality_bar, val_laps
from hmt_core.evaluate.report import mcn_near_text
from hmt_core.evaluate.offline import (BOUNDARY_BINS, MCN_BOUNDARY_BINS, across_boundary, boundary_distance,
                                       lap_difference, mcn_by_boundary, near_boundary)
from hmt_core.data.frames import FramesFile
from hmt_core.tasks import get_tasks

from conftest import randomize_head


SMOOTHED = {"srn_zone1": 0.4, "srn_zone4": 0.3, "pilotnet": 0.2}


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    torch.manual_seed(0)
    ckpts = root / "checkpoints"
    ckpts.mkdir()
    names = ["mcn", *get_tasks().servants(), "pilotnet"]
    for i, n in enumerate(names):
        model = randomize_head(build_model(n), std=0.2, seed=i)
        if n in SMOOTHED:  # a steering low-pass, as trainer.smoothing=auto leaves in a checkpoint
            model.smoothing = model.cfg["smoothing"] = SMOOTHED[n]
        save_checkpoint(model, ckpts / f"{n}.safetensors")
    cfg = compose("evaluate", [f"checkpoints={ckpts}", f"out_dir={root / 'report'}", f"paths.data_dir={root / 'data'}",
                               f"paths.output_dir={root / 'runs'}", "+data.sim.frame_rate=5",
                               "data.train_laps_per_direction=1", "data.test_laps_per_direction=1",
                               "closed_loop.laps=1"])
    return root, cfg, evaluate(cfg)


def test_report_numbers_match_the_dispatcher(evaluated):
    root, cfg, res = evaluated
    models = load_models(cfg.checkpoints, ["mcn", *[t.servant for t in get_tasks()], "pilotnet"])
    d = Dispatcher.from_registry(models)
    pn = SingleServant(models["pilotnet"])
    tasks = get_tasks()
    assert set(res["directions"]) == {"cw", "ccw"}
    assert {n: v for n, v in res["smoothing"].items() if v} == SMOOTHED == {
        n: m.smoothing for n, m in models.items() if getattr(m, "smoothing", 0)}
    assert "Steering low-pass of each servant" in (root / "report" / "report.md").read_text()
    for r in res["directions"].values():
        (lap,) = [p for p in (root / "data").rglob("*.frames.h5") if p.name in r["laps"]]
        f = FramesFile(lap)
        x, gt, zones = f.x[:], f.steering[:], f.zone[:]
        lap_out = d.run_lap(x)
        assert r["hierarchical_mse"] == pytest.approx(float(np.mean((lap_out["steering"] - gt) ** 2)), rel=1e-4)
        assert r["pilotnet_mse"] == pytest.approx(float(np.mean((pn.run_lap(x)["steering"] - gt) ** 2)), rel=1e-4)
        cm = np.array(r["confusion"])
        assert cm.sum() == len(gt) and np.trace(cm) / cm.sum() == pytest.approx(r["mcn_accuracy"])
        pred = np.array([tasks.index_of(t) for t in lap_out["task_id"]])
        assert np.trace(cm) == int((pred == tasks.label_map()[zones]).sum())
        routed = lap_out["steering"].copy()  # ground-truth routing: each zone's frames from its own SRN
        for t in tasks:  # each SRN on the frames of its own zone
            own = np.flatnonzero(zones == t.id)
            mine = d.servant_lap(t.id, x, rows=own)
            routed[own] = mine
            if t.servant in SMOOTHED:  # filtered: not the servant's raw output
                assert np.abs(mine - d.servant_lap(t.id, x, rows=own, smooth=False)).max() > 1e-3
            assert r["srn_mse"][t.servant] == pytest.approx(float(np.mean((mine - gt[own]) ** 2)), rel=1e-4)
            assert r["srn_frames"][t.servant] == len(own)
        assert r["zone_routed_mse"] == pytest.approx(float(np.mean((routed - gt) ** 2)), rel=1e-4)
        pn_lap = pn.run_lap(x)["steering"]  # PilotNet on each SRN's frames: its whole-lap steering there
        for t in tasks:
            own = zones == t.id
            assert r["pilotnet_zone_mse"][t.servant] == pytest.approx(float(np.mean((pn_lap[own] - gt[own]) ** 2)),
                                                                      rel=1e-4)
        # the report's last column adds up to the ground-truth routing's gap to PilotNet
        shares = {t.servant: (r["srn_mse"][t.servant] - r["pilotnet_zone_mse"][t.servant]) * r["srn_frames"][t.servant]
                  / r["frames"] for t in tasks}
        assert sum(shares.values()) == pytest.approx(r["zone_routed_mse"] - r["pilotnet_mse"], rel=1e-4, abs=1e-6)
        report = (root / "report" / "report.md").read_text()
        for t in tasks:
            assert f"({t.servant}) | {r['srn_frames'][t.servant]} | {r['srn_mse'][t.servant]:.2f} | " \
                   f"{r['pilotnet_zone_mse'][t.servant]:.2f} | {shares[t.servant]:+.2f} |" in report
        # every simulated frame is labelled, so it is the SRN MSEs weighted by their zones' frames
        assert sum(r["srn_frames"].values()) == len(gt)
        assert r["zone_routed_mse"] == pytest.approx(
            sum(r["srn_mse"][k] * n for k, n in r["srn_frames"].items()) / len(gt), rel=1e-4)
        (one,) = r["per_lap"]  # one held-out lap per direction: its figures are the direction's
        assert one["lap"] == lap.name and one["frames"] == len(gt)
        assert one["hierarchical_mse"] == pytest.approx(r["hierarchical_mse"], rel=1e-6)
        assert one["pilotnet_mse"] == pytest.approx(r["pilotnet_mse"], rel=1e-6)
        assert one["zone_routed_mse"] == pytest.approx(r["zone_routed_mse"], rel=1e-6)
        assert one["mcn_accuracy"] == pytest.approx(r["mcn_accuracy"])
        assert one["srn_mse"] == pytest.approx(r["srn_mse"], rel=1e-6)
        assert f"| {lap.name} | {len(gt)} |" in (root / "report" / "report.md").read_text()
        # the whole lap by distance to a zone boundary: each band from the dispatcher's own steering
        dist = boundary_distance(zones)
        bands = r["by_boundary"]
        assert [b["from"] for b in bands] == list(BOUNDARY_BINS) and bands[-1]["to"] is None
        assert sum(b["frames"] for b in bands) == len(gt) and bands[0]["frames"] > 0
        for b in bands:
            sel = (dist >= b["from"]) & (dist < (b["to"] or len(gt) + 1))
            if sel.any():
                assert b["hierarchical_mse"] == pytest.approx(
                    float(np.mean((lap_out["steering"][sel] - gt[sel]) ** 2)), rel=1e-4)
        for k in ("hierarchical", "pilotnet", "zone_routed"):  # the shares add up to the whole lap
            assert sum(b[f"{k}_share"] for b in bands) == pytest.approx(r[f"{k}_mse"], rel=1e-5)
        # the MCN by distance to a zone boundary: its misses band by band, from the dispatcher's own decisions
        mb = r["mcn_by_boundary"]
        assert [b["from"] for b in mb] == list(MCN_BOUNDARY_BINS) and mb[-1]["to"] is None
        assert sum(b["frames"] for b in mb) == len(gt)
        wrong = pred != tasks.label_map()[zones]
        assert sum(b["misses"] for b in mb) == int(wrong.sum())
        for b in mb:
            sel = (dist >= b["from"]) & (dist < (b["to"] or len(gt) + 1))
            assert b["misses"] == int(wrong[sel].sum())
            assert b["across"] == int((wrong & sel & (pred == tasks.label_map()[across_boundary(zones)])).sum())
        assert f"| 0 | {mb[0]['frames']} | {mb[0]['misses']} |" in report
        near, far = near_boundary(r, "hierarchical")
        close = dist < 10
        assert near == pytest.approx(float(np.mean((lap_out["steering"][close] - gt[close]) ** 2)), rel=1e-4)
        assert far == pytest.approx(float(np.mean((lap_out["steering"][~close] - gt[~close]) ** 2)), rel=1e-4)


def test_boundary_distance():
    assert boundary_distance(np.array([1, 1, 1, 2, 2, 3, 3, 3, 3])).tolist() == [2, 1, 0, 0, 0, 0, 1, 2, 3]
    assert boundary_distance(np.array([4, 4, 4])).tolist() == [3, 3, 3]  # one zone: no boundary within the lap
    assert boundary_distance(np.array([5, 1])).tolist() == [0, 0]


def test_across_boundary_is_the_zone_on_the_other_side_of_the_nearest_change():
    z = np.array([1, 1, 1, 2, 2, 3, 3, 3, 3])
    assert across_boundary(z).tolist() == [2, 2, 2, 1, 3, 2, 2, 2, 2]  # 3: after the first change, 4: before the second
    assert across_boundary(np.array([4, 4, 4])).tolist() == [4, 4, 4]  # one zone: its own


def test_mcn_by_boundary_counts_the_misses_of_each_band_and_those_naming_the_task_across():
    z = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1])
    pred = z.copy()
    pred[3] = 1   # a frame early: the task across the boundary
    pred[4] = 0   # a frame late: the same
    pred[15] = 2  # far from the boundary, another task
    rows = mcn_by_boundary(boundary_distance(z), z, pred, across_boundary(z))
    assert [(b["from"], b["to"]) for b in rows] == [(0, 1), (1, 2), (2, 5), (5, 10), (10, None)]
    assert [b["frames"] for b in rows] == [2, 2, 5, 5, 2]
    assert [b["misses"] for b in rows] == [2, 0, 0, 0, 1] and [b["across"] for b in rows] == [2, 0, 0, 0, 0]
    assert rows[0]["accuracy"] == 0.0 and rows[0]["share"] == pytest.approx(2 / 3) and rows[-1]["accuracy"] == 0.5
    assert mcn_near_text("cw", rows) == ("cw: MCN misses within 2 frames of a zone boundary: 2 of 3 (67%; 2 of them "
                                         "name the task across it)")
    assert mcn_near_text("cw", mcn_by_boundary(boundary_distance(z), z, z, across_boundary(z))) is None  # no misses


def test_report_files_closed_loop_and_mlflow(evaluated):
    root, cfg, res = evaluated
    out = root / "report"
    for name in ("report.md", "metrics.json", "confusion_matrix.png", "confusion_matrix.json", "srn_predictions_cw.png",
                 "srn_predictions_ccw.png", "whole_lap_cw.png", "whole_lap_ccw.png"):
        assert (out / name).stat().st_size > 0, name
    report = (out / "report.md").read_text()
    assert "MCN confusion matrices" in report and "Closed loop on the simulator" in report
    cl = res["closed_loop"]
    assert set(cl) == {"hierarchical", "pilotnet"}
    for r in cl.values():  # untrained networks: they leave the track, and the criterion says so
        assert set(r["directions"]) == {"cw", "ccw"} and r["passed"] is False
    assert any(p.suffix == ".mp4" and p.stat().st_size > 0 for p in (out / "closed_loop_hierarchical").iterdir())
    assert json.loads((out / "metrics.json").read_text())["directions"]["cw"]["frames"] > 0
    client = MlflowClient(tracking_uri=f"sqlite:///{root / 'runs'}/mlflow.db")
    run = client.get_run(res["run_id"])
    assert "mcn_accuracy_cw" in run.data.metrics and "closed_loop_hierarchical_passed" in run.data.metrics
    assert run.data.metrics["zone_routed_mse_ccw"] == pytest.approx(res["directions"]["ccw"]["zone_routed_mse"])
    arts = {a.path for a in client.list_artifacts(res["run_id"])}
    assert {"report.md", "confusion_matrix.png"} <= arts
    assert run.data.metrics["hierarchical_mse_near_boundary_cw"] == pytest.approx(
        near_boundary(res["directions"]["cw"], "hierarchical")[0])
    assert "frames from a boundary" in report
    summary = format_summary(res)
    assert "closed loop hierarchical" in summary and "within 10 frames of a zone boundary" in summary
    ccw = res["directions"]["ccw"]
    assert run.data.metrics["laps_ahead_of_pilotnet_cw"] == res["directions"]["cw"]["lap_difference"]["ahead"]
    assert run.data.metrics["pilotnet_on_srn_zone3_mse_ccw"] == pytest.approx(ccw["pilotnet_zone_mse"]["srn_zone3"])
    assert run.data.metrics["handover_frames"] == res["handover"] == 0
    assert (f"ccw: each SRN against PilotNet on its zone: zone1 {ccw['srn_mse']['srn_zone1']:.1f} vs "
            f"{ccw['pilotnet_zone_mse']['srn_zone1']:.1f}, zone2") in summary


def test_lap_difference_is_the_whole_lap_difference_with_its_standard_error(evaluated):
    rng = np.random.default_rng(0)
    laps = [(rng.normal(size=n), rng.normal(size=n) * s, rng.normal(size=n)) for n, s in ((300, 1.0), (500, 0.5), (400, 2.0))]
    per_lap = [{"frames": len(gt), "hierarchical_mse": float(np.mean((h - gt) ** 2)),
                "pilotnet_mse": float(np.mean((p - gt) ** 2))} for gt, h, p in laps]
    ld = lap_difference(per_lap)
    gt, h, p = (np.concatenate(a) for a in zip(*laps))
    assert ld["mean"] == pytest.approx(np.mean((h - gt) ** 2) - np.mean((p - gt) ** 2))  # the pooled whole-lap gap
    d = [r["hierarchical_mse"] - r["pilotnet_mse"] for r in per_lap]
    assert ld["se"] == pytest.approx(np.std(d, ddof=1) / np.sqrt(3)) and ld["laps"] == 3
    assert ld["ahead"] == sum(x < 0 for x in d) and 0 < ld["ahead"] < 3  # laps 2 and 3 go opposite ways
    assert lap_difference([{"frames": 5, "hierarchical_mse": 1.0}]) is None  # no PilotNet
    _, _, res = evaluated  # one test lap a direction: the difference, no standard error
    for d, r in res["directions"].items():
        ld = r["lap_difference"]
        assert ld["mean"] == pytest.approx(r["hierarchical_mse"] - r["pilotnet_mse"]) and ld["se"] is None
        assert (f"{d}: whole lap, hierarchical minus PilotNet {ld['mean']:+.2f}; the hierarchical model ahead on "
                f"{ld['ahead']} of 1 lap") in format_summary(res)
    assert "Whole-lap MSE, hierarchical minus PilotNet" in Path(res["report"]).read_text()
    # both directions together: the pooled whole lap of every test lap, its difference over all laps
    both, dirs = res["both_directions"], res["directions"].values()
    assert both["frames"] == sum(r["frames"] for r in dirs) and both["laps"] == 2 == both["lap_difference"]["laps"]
    for k in ("hierarchical_mse", "pilotnet_mse"):
        per_frame = sum(x[k] * x["frames"] for r in dirs for x in r["per_lap"]) / both["frames"]
        assert both[k] == pytest.approx(per_frame)
    assert both["lap_difference"]["mean"] == pytest.approx(both["hierarchical_mse"] - both["pilotnet_mse"])
    assert both["lap_difference"]["se"] is not None  # two laps: a standard error
    assert (f"both directions: whole-lap MSE hierarchical {both['hierarchical_mse']:.2f} vs PilotNet "
            f"{both['pilotnet_mse']:.2f}") in format_summary(res)
    assert f"(both directions {both['hierarchical_mse']:.2f} vs {both['pilotnet_mse']:.2f})" in format_summary(res)


def test_pooled_mse_is_one_mse_over_every_frame_of_both_directions():
    """The both-directions whole-lap MSE (evaluate's ``both_directions``, the data-efficiency study's
    points): the directions weighted by their frames, not their plain mean."""
    rng = np.random.default_rng(1)
    err = {"cw": rng.normal(size=300) * 2.0, "ccw": rng.normal(size=100) * 5.0}  # steering errors, frame by frame
    dirs = {d: {"frames": len(e), "hierarchical_mse": float(np.mean(e ** 2)), "pilotnet_mse": 1.0} for d, e in err.items()}
    pooled = pooled_mse(dirs, "hierarchical_mse")
    assert pooled == pytest.approx(float(np.mean(np.concatenate(list(err.values())) ** 2)))
    assert pooled != pytest.approx(np.mean([r["hierarchical_mse"] for r in dirs.values()]), rel=0.05)
    assert pooled_mse(dirs, "pilotnet_mse") == pytest.approx(1.0)
    assert pooled_mse({"cw": dirs["cw"]}) == dirs["cw"]["hierarchical_mse"]  # one direction: its own figure


def test_missing_checkpoint_is_one_line(tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "hmt_core.evaluate", f"checkpoints={tmp_path}", "tracking.enabled=false"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "mcn.safetensors" in lines[0] and str(tmp_path) in lines[0]


def test_quality_bar_criteria():
    def res(acc=0.96, mse=10.0, hier=20.0, passed=True, laps=8):
        d = {"mcn_accuracy": acc, "srn_mse": {f"srn_zone{k}": mse for k in range(1, 6)},
             "hierarchical_mse": hier, "pilotnet_mse": 21.0}
        cl = {"passed": passed, "directions": {x: {"laps_completed": 3, "cones_moved": 0} for x in ("cw", "ccw")}}
        return {"directions": {"cw": d, "ccw": dict(d)}, "closed_loop": {"hierarchical": cl},
                "base_laps": {"mcn": 20, "srn_zone1": laps, "srn_zone2": 20, "srn_zone4": laps, "srn_zone5": laps}}

    def met(r):
        return [ok for _, ok, _ in quality_bar(r)]

    assert met(res()) == [True, True, True, True]
    assert met(res(acc=0.949)) == [False, True, True, True]
    assert met(res(mse=12.01)) == [True, False, True, True]
    assert met(res(hier=21.5)) == [True, True, False, True]
    assert met(res(passed=False)) == [True, True, True, False]
    assert met(res(laps=20)) == [True, True, True, False]  # SRNs 1, 4, 5 must make do with 8 base laps
    assert "base laps srn_zone1 20, srn_zone4 20, srn_zone5 20" in quality_bar(res(laps=20))[3][2]
    lean = res(laps=20)  # a zoo's servants (zoo=lean): the 8-lap rule follows the tasks, not the names
    lean["servants"] = {"straightaway": "lean_srn_zone1", "gradual_turn": "lean_srn_zone4", "chicane": "lean_srn_zone5"}
    lean["base_laps"] = {"lean_mcn": 20, "lean_srn_zone1": 8, "lean_srn_zone4": 8, "lean_srn_zone5": 8, "srn_zone1": 20}
    assert met(lean)[3] is True and "base laps lean_srn_zone1 8, lean_srn_zone4 8, lean_srn_zone5 8" in quality_bar(lean)[3][2]
    unknown = res()
    unknown["base_laps"] = {}
    assert met(unknown)[3] is False and quality_bar(unknown)[3][2].endswith("base laps unknown")


def test_evaluating_other_laps_than_training_tested_is_warned(evaluated, tmp_path, caplog):
    root, cfg, _ = evaluated
    ckpts = tmp_path / "checkpoints"
    ckpts.mkdir()
    for p in (root / "checkpoints").iterdir():
        (ckpts / p.name).write_bytes(p.read_bytes())
    model, _ = load_checkpoint(ckpts / "mcn.safetensors")
    save_checkpoint(model, ckpts / "mcn.safetensors", meta={"laps": {"train": ["a"], "test": ["elsewhere.frames.h5"]}})
    over = [f"checkpoints={ckpts}", f"out_dir={tmp_path / 'report'}", f"paths.data_dir={root / 'data'}",
            f"paths.output_dir={tmp_path}", "+data.sim.frame_rate=5", "data.train_laps_per_direction=1",
            "data.test_laps_per_direction=1", "closed_loop.enabled=false", "tracking.enabled=false",
            "smoothing=0", "handover=5", "task_filter=0.9"]  # no steering low-pass, a handover, a task filter
    with caplog.at_level("WARNING", logger="hmt_core.evaluate"):
        res = evaluate(compose("evaluate", over))
    assert set(res["smoothing"].values()) == {0.0} and res["handover"] == 5 and evaluated[2]["handover"] == 0
    assert res["task_filter"] == 0.9 and evaluated[2]["task_filter"] == 0.0
    report = (tmp_path / "report" / "report.md").read_text()
    assert "Handover (`handover`): for 5 frames" in report
    assert "Task filter (`task_filter`): the MCN's probabilities filtered over time, the task staying from one frame " \
           "to the next with probability 0.9." in report
    assert "task filter: the task stays with probability 0.9" in format_summary(res)
    srn1 = res["directions"]["cw"]["srn_mse"]["srn_zone1"]  # the same laps, unfiltered: another figure
    assert srn1 != pytest.approx(evaluated[2]["directions"]["cw"]["srn_mse"]["srn_zone1"])
    assert "held-out laps differ from those mcn was tested on" in caplog.text
    assert res["base_laps"]["mcn"] == 1  # from the metadata's training laps
    assert "Laps each model trained on: mcn 1" in (tmp_path / "report" / "report.md").read_text()


@pytest.mark.slow  # make test-slow (keeps make test under 15 minutes on 2 cores)
def test_handover_auto_is_fitted_on_the_validation_laps_saved_and_reused(evaluated, tmp_path):
    """``handover=auto``: the value of the grid that steers the validation laps best (never the test
    laps), saved beside the checkpoints for evaluations without a validation split and for drive; a
    checkpoint retrained since makes the saved fit stale."""
    from hmt_core.models.checkpoint import load_handover_fit
    from hmt_core.models.dispatcher import HANDOVER_GRID
    from hmt_core.drive import load_pilot
    from hmt_core.errors import ConfigError

    root, _, _ = evaluated
    ckpts = tmp_path / "checkpoints"
    ckpts.mkdir()
    for p in (root / "checkpoints").iterdir():
        (ckpts / p.name).write_bytes(p.read_bytes())
    base = [f"checkpoints={ckpts}", f"paths.data_dir={root / 'data'}", f"paths.output_dir={tmp_path}",
            "+data.sim.frame_rate=5", "data.train_laps_per_direction=1", "data.test_laps_per_direction=1",
            "closed_loop.enabled=false", "tracking.enabled=false", "handover=auto"]
    cfg = compose("evaluate", [*base, "data.val_laps_per_direction=1", f"out_dir={tmp_path / 'report'}"])
    res = evaluate(cfg)
    fit = res["handover_fit"]
    assert res["handover"] == fit["chosen"] and set(fit["mse"]) == set(HANDOVER_GRID)
    val = val_laps(cfg)
    assert sorted(fit["laps"]) == sorted(p.name for p in val) and not set(fit["laps"]) & set(
        n for r in res["directions"].values() for n in r["laps"])  # validation laps, not the test laps
    models = load_models(ckpts, ["mcn", *[t.servant for t in get_tasks()]])
    laps = []
    for p in val:
        with FramesFile(p) as f:
            laps.append((f.x[:], np.asarray(f.steering[:], dtype=np.float32)))
    best, mse = Dispatcher.from_registry(models).fit_handover(laps)
    assert best == fit["chosen"] and mse == pytest.approx(fit["mse"])
    assert "`auto`: fitted on the 2 validation laps" in (tmp_path / "report" / "report.md").read_text()
    assert f"handover at a task switch: {best} frames (auto: fitted on 2 validation laps)" in format_summary(res)
    assert load_handover_fit(ckpts, ["mcn"])["chosen"] == best
    # laps with no validation split (as another simulator seed's, all held out) reuse the saved fit
    res2 = evaluate(compose("evaluate", [*base, "data.val_laps_per_direction=0", f"out_dir={tmp_path / 'r2'}"]))
    assert res2["handover"] == best and res2["handover_fit"]["chosen"] == best
    assert load_pilot(ckpts, handover="auto").handover == best
    model, _ = load_checkpoint(ckpts / "srn_zone3.safetensors")  # retrained: the saved fit no longer holds
    save_checkpoint(randomize_head(model, seed=99), ckpts / "srn_zone3.safetensors")
    with pytest.raises(ConfigError, match="fitted for other checkpoints of srn_zone3"):
        evaluate(compose("evaluate", [*base, "data.val_laps_per_direction=0", f"out_dir={tmp_path / 'r3'}"]))
    (ckpts / "handover.json").unlink()
    with pytest.raises(ConfigError, match="no fitted handover here"):
        load_pilot(ckpts, handover="auto")


@pytest.mark.slow  # make test-slow (keeps make test under 15 minutes on 2 cores)
def test_task_filter_auto_is_fitted_on_the_validation_laps_saved_and_reused(evaluated, tmp_path):
    """``task_filter=auto``: the stay probability of the grid whose choices name the labelled task on the most
    validation frames (never the test laps), saved beside the checkpoints (task_filter.json) for evaluations
    without a validation split and for drive; a checkpoint retrained since makes the saved fit stale."""
    root, _, _ = evaluated
    ckpts = _copy_checkpoints(root, tmp_path)
    base = [f"checkpoints={ckpts}", f"paths.data_dir={root / 'data'}", f"paths.output_dir={tmp_path}",
            "+data.sim.frame_rate=5", "data.train_laps_per_direction=1", "data.test_laps_per_direction=1",
            "closed_loop.enabled=false", "tracking.enabled=false", "task_filter=auto"]
    cfg = compose("evaluate", [*base, "data.val_laps_per_direction=1", f"out_dir={tmp_path / 'report'}"])
    res = evaluate(cfg)
    fit = res["task_filter_fit"]
    assert res["task_filter"] == fit["chosen"] and set(fit["accuracy"]) == {f"{g:g}" for g in TASK_FILTER_GRID}
    val = val_laps(cfg)
    assert sorted(fit["laps"]) == sorted(p.name for p in val) and not set(fit["laps"]) & set(
        n for r in res["directions"].values() for n in r["laps"])  # validation laps, not the test laps
    models = load_models(ckpts, ["mcn", *[t.servant for t in get_tasks()]])
    laps = []
    for p in val:
        with FramesFile(p) as f:
            laps.append((f.x[:], get_tasks().labels(f.zone[:])))
    best, acc = Dispatcher.from_registry(models).fit_task_filter(laps)
    assert best == fit["chosen"] and {f"{k:g}": v for k, v in acc.items()} == pytest.approx(fit["accuracy"])
    assert load_fit(ckpts, ["mcn"], TASK_FILTER_FILE)["chosen"] == best
    res2 = evaluate(compose("evaluate", [*base, "data.val_laps_per_direction=0", f"out_dir={tmp_path / 'r2'}"]))
    assert res2["task_filter"] == best
    assert load_pilot(ckpts, task_filter="auto").task_filter == best
    model, _ = load_checkpoint(ckpts / "mcn.safetensors")  # retrained: the saved fit no longer holds
    save_checkpoint(randomize_head(model, seed=99), ckpts / "mcn.safetensors")
    with pytest.raises(ConfigError, match="task_filter=auto: fitted for other checkpoints of mcn"):
        load_pilot(ckpts, task_filter="auto")
    (ckpts / TASK_FILTER_FILE).unlink()
    with pytest.raises(ConfigError, match="no fitted task_filter here"):
        load_pilot(ckpts, task_filter="auto")


def _copy_checkpoints(root, tmp_path):
    """A copy of the evaluated fixture's checkpoints folder, for a test to rewrite its models' configs."""
    ckpts = tmp_path / "checkpoints"
    ckpts.mkdir()
    for p in (root / "checkpoints").iterdir():
        (ckpts / p.name).write_bytes(p.read_bytes())
    return ckpts


def test_handover_fit_scores_against_the_servants_label_lead(evaluated, tmp_path):
    """Servants trained with ``trainer.label_lead=k`` (recorded in their checkpoints' config): evaluate
    reports k, says in the report that the offline figures are against each frame's own steering, and
    ``handover=auto`` is fitted against the steering k frames later, the target they learned."""
    from hmt_core.data.datasets import lead_steering

    root, _, _ = evaluated
    ckpts = _copy_checkpoints(root, tmp_path)
    servants = get_tasks().servants()
    for n in servants:
        model, _ = load_checkpoint(ckpts / f"{n}.safetensors")
        save_checkpoint(model, ckpts / f"{n}.safetensors", cfg={"trainer": {"label_lead": 2}})
    cfg = compose("evaluate", [f"checkpoints={ckpts}", f"paths.data_dir={root / 'data'}", f"paths.output_dir={tmp_path}",
                               "+data.sim.frame_rate=5", "data.train_laps_per_direction=1",
                               "data.test_laps_per_direction=1", "data.val_laps_per_direction=1",
                               "closed_loop.enabled=false", "tracking.enabled=false", "handover=auto",
                               f"out_dir={tmp_path / 'report'}"])
    res = evaluate(cfg)
    assert res["label_lead"] == {**{n: 2 for n in servants}, "pilotnet": 0}
    assert res["handover_fit"]["label_lead"] == 2
    models = load_models(ckpts, ["mcn", *servants])
    laps = []
    for p in val_laps(cfg):
        with FramesFile(p) as f:
            laps.append((f.x[:], np.asarray(f.steering[:], dtype=np.float32)))
    d = Dispatcher.from_registry(models)
    _, led = d.fit_handover([(x, lead_steering(y, 2)) for x, y in laps])
    _, same = d.fit_handover(laps)
    assert res["handover_fit"]["mse"] == pytest.approx(led) and led != pytest.approx(same)
    report = (tmp_path / "report" / "report.md").read_text()
    assert "Trained with a label lead (`trainer.label_lead`, frames): " + ", ".join(f"{n} 2" for n in servants) in report
    # beside the fit, the same validation laps routed by their ground-truth zone, against the same (led) target
    d.handover = res["handover"]
    err, n = 0.0, 0
    for p, (x, y) in zip(val_laps(cfg), laps):
        with FramesFile(p) as f:
            zones = np.asarray(f.zone[:])
        routed = d.run_lap(x)["steering"].copy()
        for t in get_tasks():
            own = np.flatnonzero(zones == t.id)
            routed[own] = d.servant_lap(t.id, x, rows=own)
        err, n = err + float(np.sum((routed - lead_steering(y, 2)) ** 2)), n + len(y)
    assert res["handover_fit"]["zone_routed_mse"] == pytest.approx(err / n, rel=1e-5)
    assert res["handover_fit"]["zone_routed_mse"] != pytest.approx(res["handover_fit"]["mse"][res["handover"]])
    assert (f"every frame routed by its ground-truth zone (each servant on its own zone): "
            f"{res['handover_fit']['zone_routed_mse']:.3f}.") in report


def test_held_out_laps_are_scored_against_the_noise_free_expert_too(evaluated):
    """Simulated laps carry ``expert_steering``: each direction's figures are given against it as well, from
    the same steering the recorded-steering figures use, in the report and the summary."""
    root, cfg, res = evaluated
    models = load_models(cfg.checkpoints, ["mcn", *get_tasks().servants(), "pilotnet"])
    d, pn = Dispatcher.from_registry(models), SingleServant(models["pilotnet"])
    summary = format_summary(res)
    for direction, r in res["directions"].items():
        (lap,) = [p for p in (root / "data").rglob("*.frames.h5") if p.name in r["laps"]]
        f = FramesFile(lap)
        x, gt, e, zones = f.x[:], f.steering[:], np.asarray(f.expert_steering, dtype=np.float32), f.zone[:]
        assert np.isfinite(e).all() and not np.allclose(e, gt)  # the recording's noise is not in it
        v = r["vs_expert"]
        steer = d.run_lap(x)["steering"]
        assert v["hierarchical_mse"] == pytest.approx(float(np.mean((steer - e) ** 2)), rel=1e-4)
        assert v["pilotnet_mse"] == pytest.approx(float(np.mean((pn.run_lap(x)["steering"] - e) ** 2)), rel=1e-4)
        for t in get_tasks():
            own = np.flatnonzero(zones == t.id)
            assert v["srn_mse"][t.servant] == pytest.approx(
                float(np.mean((d.servant_lap(t.id, x, rows=own) - e[own]) ** 2)), rel=1e-4)
        assert f"{direction}: the held-out laps against the noise-free expert: whole lap hierarchical " \
               f"{v['hierarchical_mse']:.2f} vs PilotNet {v['pilotnet_mse']:.2f}" in summary
        assert f"| {direction} | {v['srn_mse']['srn_zone1']:.2f} ({v['pilotnet_zone_mse']['srn_zone1']:.2f}) |" \
            in (root / "report" / "report.md").read_text()


def test_handover_fit_scores_against_the_expert_when_every_servant_was_validated_on_it(evaluated, tmp_path):
    """Servants whose stored config says ``trainer.val_target=expert`` (or ``target=expert``): ``handover=auto``
    is fitted against the laps' noise-free expert steering; one servant validated on the recorded steering
    takes the fit back to it."""
    root, _, _ = evaluated
    ckpts = _copy_checkpoints(root, tmp_path)
    servants = get_tasks().servants()
    for i, n in enumerate(servants):
        model, _ = load_checkpoint(ckpts / f"{n}.safetensors")
        save_checkpoint(model, ckpts / f"{n}.safetensors",
                        cfg={"trainer": {"target": "expert"} if i % 2 else {"val_target": "expert"}})
    over = [f"checkpoints={ckpts}", f"paths.data_dir={root / 'data'}", f"paths.output_dir={tmp_path}",
            "+data.sim.frame_rate=5", "data.train_laps_per_direction=1", "data.test_laps_per_direction=1",
            "data.val_laps_per_direction=1", "closed_loop.enabled=false", "tracking.enabled=false", "handover=auto",
            "expert_reference.laps=0"]
    cfg = compose("evaluate", [*over, f"out_dir={tmp_path / 'report'}"])
    res = evaluate(cfg)
    laps = []
    for p in val_laps(cfg):
        with FramesFile(p) as f:
            laps.append((f.x[:], np.asarray(f.expert_steering, dtype=np.float32),
                         np.asarray(f.steering, dtype=np.float32)))
    d = Dispatcher.from_registry(load_models(ckpts, ["mcn", *servants]))
    _, expert = d.fit_handover([(x, e) for x, e, _ in laps])
    _, recorded = d.fit_handover([(x, s) for x, _, s in laps])
    assert res["handover_fit"]["target"] == "expert" and res["handover_fit"]["mse"] == pytest.approx(expert)
    assert expert != pytest.approx(recorded)
    model, _ = load_checkpoint(ckpts / f"{servants[0]}.safetensors")
    save_checkpoint(model, ckpts / f"{servants[0]}.safetensors", cfg={"trainer": {"val_target": "steering"}})
    (ckpts / "handover.json").unlink()
    res = evaluate(compose("evaluate", [*over, f"out_dir={tmp_path / 'report2'}"]))
    assert res["handover_fit"]["target"] == "steering" and res["handover_fit"]["mse"] == pytest.approx(recorded)

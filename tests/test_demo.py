"""The demo's configuration reaches every model's training config (exactly as the override strings of
before `hmt_core.train.compose` made it), and (slow) the demo runs end to end."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from omegaconf import DictConfig, OmegaConf

from hmt_core.apps import demo as demo_app
from hmt_core.apps import efficiency as efficiency_app
from hmt_core.apps.demo import evaluate_config, run_demo
from hmt_core.config import compose, forward_overrides
from hmt_core.config.schema import validate
from hmt_core.errors import ConfigError
from hmt_core.config.schema import handover_value
from hmt_core.tasks import get_tasks
from hmt_core.train.compose import compose_with, study_paths, train_config
from hmt_core.train.laps import choose_base_laps, choose_epochs, role_laps, schedule_entry
from hmt_core.train.laps import sim_tracks as laps_tracks


@pytest.mark.parametrize("experiment,expect,laps,mirror", [
    ("demo", {"mcn": (8, 10), "srn_zone1": (8, 12), "srn_zone4": (8, 8), "pilotnet": (8, 6)}, (4, 1, 2), 0.5),
    ("quality", {"mcn": (20, 20), "srn_zone1": (8, 30), "srn_zone2": (20, 40), "srn_zone4": (8, 50),
                 "srn_zone5": (8, 50), "pilotnet": (20, 20)}, (10, 2, 8), 0.5),
    ("paper", {"mcn": (20, 100), "srn_zone1": (8, 200), "srn_zone2": (20, 200), "srn_zone4": (8, 300)},
     (10, 0, 4), 0.0),
])
def test_experiment_schedule_reaches_each_models_training(experiment, expect, laps, mirror):
    demo = compose("demo", [f"experiment={experiment}", "++trainer.segment_len=24"])
    for model, (base, epochs) in expect.items():
        t = train_config(demo, model)
        assert schedule_entry(t, model) == (base, epochs)
        d = t.data
        assert (d.train_laps_per_direction, d.val_laps_per_direction, d.test_laps_per_direction) == laps
        assert t.trainer.segment_len == 24 and t.trainer.augment.mirror == mirror


def test_schedule_scale_from_the_demo_command_line():
    demo = compose("demo", ["schedule.scale=0.5", "data.test_laps_per_direction=1"])
    t = train_config(demo, "srn_zone1")
    assert schedule_entry(t, "srn_zone1") == (8, 6) and t.data.test_laps_per_direction == 1


def test_schedule_entry_trainer_keys_reach_that_model_alone():
    # experiment=quality warms PilotNet's learning rate up (schedule.models.pilotnet.trainer) and no other model's
    demo = compose("demo", ["experiment=quality", "++trainer.scheduler.warmup_epochs=3"])
    for model, warmup in [("pilotnet", 1), ("srn_zone1", 3), ("mcn", 3)]:
        t = train_config(demo, model).trainer
        assert t.scheduler.warmup_epochs == warmup and t.scheduler.name == "cosine" and t.grad_clip == 5
    demo = compose("demo", ["experiment=quality", "schedule.models.pilotnet.trainer.scheduler.warmup_epochs=0"])
    assert train_config(demo, "pilotnet").trainer.scheduler.warmup_epochs == 0
    bad = compose("train", ["model=pilotnet", "+schedule.models.pilotnet.trainer={scheduler: {warmup: 1}}"])
    with pytest.raises(ConfigError, match=r"^schedule\.models\.pilotnet\.trainer\.scheduler\.warmup: unknown key "
                                          r"\(did you mean 'warmup_epochs'\?"):
        validate(bad)


@pytest.mark.slow
@pytest.mark.parametrize("zoo", ["paper", "lean"])
def test_demo_end_to_end_small(tmp_path, zoo):
    cfg = compose("demo", [f"zoo={zoo}", f"paths.data_dir={tmp_path / 'data'}", f"paths.output_dir={tmp_path / 'runs'}",
                           f"out_dir={tmp_path / 'runs' / 'demo'}", "+data.sim.frame_rate=5",
                           "data.train_laps_per_direction=1", "data.test_laps_per_direction=1",
                           "schedule.scale=0.1", "schedule.models.srn_zone1.base_laps=2",
                           "schedule.models.srn_zone4.base_laps=2", "schedule.models.srn_zone5.base_laps=2",
                           "schedule.models.mcn.base_laps=2", "schedule.models.srn_zone2.base_laps=2",
                           "schedule.models.srn_zone3.base_laps=2", "schedule.models.pilotnet.base_laps=2",
                           "closed_loop.laps=1", "trainer.progress=false"])
    res = run_demo(cfg)
    pre = "" if zoo == "paper" else "lean_"  # zoo=lean: the lean models, on the paper servants' schedule entries
    assert set(res["train"]) == {f"{pre}{n}" for n in ("mcn", *[f"srn_zone{i}" for i in range(1, 6)])} | {"pilotnet"}
    assert all(r["n_params"] and len(r["train_laps"]) == 2 for r in res["train"].values())  # base_laps=2 each
    assert (tmp_path / "runs" / "demo" / "report" / "report.md").is_file()
    assert (tmp_path / "runs" / "demo" / "summary.md").read_text().count(f"| {pre}srn_zone") == 5
    assert set(res["evaluation"]["directions"]) == {"cw", "ccw"}


@pytest.mark.parametrize("app", ["demo", "efficiency"])
def test_any_trainer_key_on_the_command_line_reaches_training(app):
    # demo.yaml / efficiency.yaml hold only trainer.progress (and the bundle's keys): a plain
    # trainer.optimizer.lr=... used to be refused by Hydra; the apps forward it as ++trainer.optimizer.lr=...
    args = forward_overrides(["experiment=quality", "trainer.grad_clip=5", "trainer.optimizer.lr=0.002",
                              "data.val_laps_per_direction=1", "+trainer.ema_epochs=2", "closed_loop.laps=1"],
                             ("data", "trainer"))
    assert args[1:4] == ["++trainer.grad_clip=5", "++trainer.optimizer.lr=0.002", "++data.val_laps_per_direction=1"]
    assert args[4:] == ["+trainer.ema_epochs=2", "closed_loop.laps=1"]
    with pytest.raises(Exception, match="Could not override .trainer.optimizer"):  # Hydra alone: refused
        compose(app, ["experiment=quality", "trainer.optimizer.lr=0.002"])
    cfg = compose(app, args)
    t = train_config(cfg, "srn_zone4")
    assert t.trainer.grad_clip == 5 and t.trainer.optimizer.lr == 0.002 and t.trainer.ema_epochs == 2
    assert t.data.val_laps_per_direction == 1 and t.trainer.zone_margin == 10  # the bundle's keys stay


def test_the_demo_and_quality_bundles_clip_gradients_and_paper_does_not():
    for experiment, clip in (("quality", 5), ("demo", 5), ("paper", None)):
        t = train_config(compose("demo", [f"experiment={experiment}"]), "srn_zone4")
        assert t.trainer.grad_clip == clip


def test_an_unknown_forwarded_key_is_one_line_and_exit_2(tmp_path):
    for app in ("hmt_core.demo", "hmt_core.efficiency"):
        p = subprocess.run([sys.executable, "-m", app, "trainer.gard_clip=5"], capture_output=True, text=True,
                           cwd=tmp_path, env={**os.environ, "HMT_OUTPUT": str(tmp_path / "runs")})
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: trainer.gard_clip: unknown key (did you mean 'grad_clip'?")
    for app, arg, shown in (("hmt_core.demo", "trainer.optimizer.lr=0.0005", "lr: 0.0005"),
                            ("hmt_core.evaluate", "trainer.progress=false", "progress: false")):
        ok = subprocess.run([sys.executable, "-m", app, "experiment=quality", arg, "--cfg", "job"],
                            capture_output=True, text=True, cwd=tmp_path, env={**os.environ, "HMT_OUTPUT": str(tmp_path)})
        assert ok.returncode == 0, ok.stderr
        assert shown in ok.stdout
    assert not (tmp_path / "quality").exists()  # --cfg job composes only


def test_the_quality_bundle_fits_the_handover_and_the_others_switch_outright():
    """experiment=quality sets ``handover: auto`` for evaluate, the demo and the study; train composes the
    same bundle (the key is there for the bundle, training does not read it)."""
    for experiment, value in (("quality", "auto"), ("demo", 0), ("paper", 0)):
        for app in ("evaluate", "demo", "efficiency"):
            assert compose(app, [f"experiment={experiment}"]).handover == value, (app, experiment)
        assert validate(compose("train", ["model=srn_zone1", f"experiment={experiment}"])).handover == value
    # the demo's own evaluation gets the bundle's handover (and a command line's), with its laps
    e = evaluate_config(compose("demo", ["experiment=quality"]), Path("/x/quality"))
    assert e.handover == "auto" and e.checkpoints == "/x/quality/checkpoints"
    assert (e.data.val_laps_per_direction, e.data.test_laps_per_direction) == (2, 8)
    assert evaluate_config(compose("demo", ["experiment=quality", "handover=3"]), Path("/x")).handover == 3
    assert evaluate_config(compose("demo", []), Path("/x")).handover == 0


# --- the configs of the demo's and the study's steps, against the override strings they replaced -------
# The reference: demo.forwarded / _value / _flat and the override lists of demo.train_all,
# demo.evaluate_config, efficiency._train and efficiency.run as they were before hmt_core.train.compose.


def _old_value(v) -> str:
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}:{_old_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_old_value(x) for x in v) + "]"
    if v is None:
        return "null"
    if isinstance(v, str) and not v.replace("_", "").replace("-", "").replace(".", "").replace("/", "").isalnum():
        return "'" + v.replace("'", "\\'") + "'"
    return str(v)


def _old_flat(d, prefix=""):
    if d is None:
        return []
    d = OmegaConf.to_container(d, resolve=True) if not isinstance(d, dict) else d
    out: list = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out += _old_flat(v, key + ".")
        else:
            out.append((key, "null" if v is None else v))
    return out


def _old_forwarded(cfg: DictConfig) -> list[str]:
    out = [f"++data.{k}={_old_value(v)}" for k, v in _old_flat(cfg.data)]
    out += [f"++trainer.{k}={_old_value(v)}" for k, v in _old_flat(cfg.get("trainer"))]
    if cfg.get("schedule") is not None:
        out.append(f"schedule={_old_value(OmegaConf.to_container(cfg.schedule, resolve=True))}")
    return out


def _old_demo_train(cfg, name, out, parent_run_id):
    overrides = [f"model={name}", f"paths.run_dir={out / 'train' / name}", f"seed={cfg.seed}",
                 f"paths.data_dir={cfg.paths.data_dir}", f"paths.output_dir={cfg.paths.output_dir}",
                 f"tracking.enabled={cfg.tracking.enabled}", f"tracking.run_name={name}",
                 *_old_forwarded(cfg)]
    if parent_run_id:
        overrides.append(f"tracking.parent_run_id={parent_run_id}")
    return compose("train", overrides)


def _old_efficiency_train(cfg, name, out, base_laps):
    over = [f"model={name}", f"paths.run_dir={out}", f"seed={cfg.seed}", f"paths.data_dir={cfg.paths.data_dir}",
            f"paths.output_dir={cfg.paths.output_dir}", f"tracking.enabled={cfg.tracking.enabled}",
            f"tracking.run_name={name}@{base_laps or 'all'}", *_old_forwarded(cfg)]
    if base_laps is not None:
        over.append(f"data.base_laps={base_laps}")
    return compose("train", over)


def _old_demo_evaluate(cfg, out):
    return compose("evaluate", [f"checkpoints={out / 'checkpoints'}", f"out_dir={out / 'report'}",
                                f"paths.data_dir={cfg.paths.data_dir}", f"paths.output_dir={cfg.paths.output_dir}",
                                f"tracking.enabled={cfg.tracking.enabled}",
                                f"handover={handover_value(cfg.get('handover'), allow_auto=True)}",
                                *[f"++data.{k}={_old_value(v)}" for k, v in _old_flat(cfg.data)],
                                *[f"closed_loop.{k}={v}" for k, v in _old_flat(cfg.closed_loop)]])


def _plain(cfg):
    return OmegaConf.to_container(cfg, resolve=True)


STUDIES = [[], ["experiment=quality", "trainer.ema_epochs=2", "data.seed=[1,2]"],
           ["experiment=paper", "schedule.scale=0.5", "trainer.optimizer.lr=0.002", "data.val_laps_per_direction=1",
            "handover=3", "tracking.enabled=false"]]


class _Trained(Exception):
    pass


@pytest.mark.parametrize("args", [pytest.param(a, marks=[pytest.mark.slow] if i else []) for i, a in enumerate(STUDIES)],
                         ids=["demo", "quality", "paper"])  # quality and paper: make test-slow
def test_train_config_is_the_config_the_override_strings_made(args, tmp_path, monkeypatch):
    """Every model's training config of the demo (`demo.train_all`) and of the data-efficiency study
    (`efficiency._train`), and the evaluate configs of both, equal those the override strings composed
    (validated, as `train` validates them), so training, which is deterministic, gives the same figures."""
    cfg = compose("demo", forward_overrides(args, ("data", "trainer")))
    names = [cfg.classifier, *get_tasks().servants(), cfg.baseline]
    seen = {}

    def fake_train(tcfg):  # what train_all hands to training
        name = tcfg.model.name
        seen[name] = tcfg
        ck = tmp_path / f"{name}.safetensors"
        ck.write_bytes(b"")
        return {"checkpoint": str(ck), "role": tcfg.model.role, "metrics": {"test_accuracy": 1.0, "test_mse": 0.0},
                "n_params": 1}

    monkeypatch.setattr(demo_app, "train", fake_train)
    for parent in (None, "0123abcd"):
        seen.clear()
        demo_app.train_all(cfg, tmp_path, parent)
        assert sorted(seen) == sorted(names)
        for name in names:
            new = seen[name]
            assert _plain(new) == _plain(validate(_old_demo_train(cfg, name, tmp_path, parent))), name
            assert _plain(validate(new)) == _plain(new)  # train's own validation changes nothing
    assert _plain(evaluate_config(cfg, tmp_path)) == _plain(_old_demo_evaluate(cfg, tmp_path))

    study = compose("efficiency", forward_overrides([a for a in args if not a.startswith("handover")],
                                                    ("data", "trainer")))

    def fake_study_train(tcfg):
        seen[tcfg.model.name] = tcfg
        raise _Trained

    monkeypatch.setattr(efficiency_app, "train", fake_study_train)
    for name, base_laps in ((study.classifier, None), ("srn_zone1", 2), (study.baseline, 4)):
        with pytest.raises(_Trained):
            efficiency_app._train(study, name, tmp_path / name, base_laps)
        assert _plain(seen[name]) == _plain(validate(_old_efficiency_train(study, name, tmp_path / name, base_laps)))
    old_eval = compose("evaluate", [f"paths.data_dir={study.paths.data_dir}", f"paths.output_dir={study.paths.output_dir}",
                                    *[o for o in _old_forwarded(study) if o.startswith("++data.")]])
    assert _plain(compose_with("evaluate", paths=study_paths(study), data=study.data)) == _plain(old_eval)
    assert _plain(train_config(cfg, "mcn", Path("/x"))) != _plain(train_config(cfg, "mcn", Path("/y")))  # not vacuous


def test_quality_lead_is_quality_with_the_settings_its_record_trained_each_model_with():
    # docs/results.md (servant-variants-2026-12-22) trained each model with experiment=quality, trainer.label_lead=1
    # and, per model, the settings below on the command line; the bundle must give every model the same config
    lead = compose("demo", ["experiment=quality_lead"])
    assert lead.schedule.name == "quality-lead"
    given = {"srn_zone1": ["++data.base_laps=20"], "srn_zone3": ["++trainer.segment_len=16"],
             "srn_zone5": ["++data.base_laps=20"]}
    for model in ["mcn", *get_tasks().servants(), "pilotnet"]:
        ran = compose("demo", ["experiment=quality", "++trainer.label_lead=1", *given.get(model, [])])
        a, b = train_config(lead, model), train_config(ran, model)
        assert OmegaConf.to_container(a.trainer) == OmegaConf.to_container(b.trainer), model
        m = {"name": model}
        assert (choose_base_laps(a, m), choose_epochs(a, m)) == (choose_base_laps(b, m), choose_epochs(b, m)), model
        assert a.trainer.label_lead == 1
    assert choose_base_laps(train_config(lead, "srn_zone1"), {"name": "srn_zone1"}) == 20
    assert train_config(lead, "srn_zone3").trainer.segment_len == 16
    assert train_config(lead, "srn_zone2").trainer.segment_len == 48


def test_quality_trains_the_lean_zoo_as_its_record_did_and_the_paper_zoo_as_before():
    # docs/results.md (lean-epochs-2026-12-24) trained each lean servant with experiment=quality and its paper
    # counterpart's epochs on the command line (schedule.models.<counterpart>.epochs=N; SRN 4's 120 epochs, from
    # lean-mcn-erase-2026-12-24, as schedule.models.lean_srn_zone4.epochs=120); the schedule's lean
    # entries give each the same config, keep Table 1's base laps, and leave the paper zoo's schedule as it was
    bundle = compose("demo", ["experiment=quality", "zoo=lean"])
    ran = {1: 120, 2: 60, 3: 30, 4: 120, 5: 80}
    for k, epochs in ran.items():
        lean, paper = {"name": f"lean_srn_zone{k}", "schedule_as": f"srn_zone{k}"}, {"name": f"srn_zone{k}"}
        cli = compose("demo", ["experiment=quality", "zoo=lean", f"++schedule.models.srn_zone{k}.epochs={epochs}"])
        a, b = train_config(bundle, lean["name"]), train_config(cli, lean["name"])
        assert OmegaConf.to_container(a.trainer) == OmegaConf.to_container(b.trainer), k
        assert (choose_base_laps(a, lean), choose_epochs(a, lean)) == (choose_base_laps(b, lean), epochs), k
        assert choose_base_laps(a, lean) == choose_base_laps(a, paper)  # Table 1's laps: 8 for SRNs 1, 4, 5
        assert choose_epochs(a, paper) != epochs  # the paper servant keeps its own epochs
    # the lean MCN (lean-mcn-erase-2026-12-24) ran as the paper MCN's entry with random erasing at 0.35 on the
    # command line: the schedule's own entry for it gives that config and nothing else
    mcn, ran_mcn = train_config(bundle, "lean_mcn"), train_config(compose("demo", [
        "experiment=quality", "zoo=lean", "~schedule.models.lean_mcn", "++trainer.augment.erase=0.35"]), "lean_mcn")
    assert OmegaConf.to_container(mcn.trainer) == OmegaConf.to_container(ran_mcn.trainer)
    lean_mcn = {"name": "lean_mcn", "schedule_as": "mcn"}
    assert (choose_base_laps(mcn, lean_mcn), choose_epochs(mcn, lean_mcn)) == (20, 20)
    assert mcn.trainer.augment.erase == 0.35 and train_config(bundle, "mcn").trainer.augment.erase == 0
    assert [choose_base_laps(train_config(bundle, f"srn_zone{k}"), {"name": f"srn_zone{k}"}) for k in ran] == [8, 20, 20, 8, 8]


def test_quality_laps_is_quality_on_three_times_the_laps_as_its_runs_were():
    # docs/results.md (lean-more-laps-2026-12-25, lean-epochs-ema-2026-12-25, lean-srn2-seeds-2026-12-25)
    # trained each model with experiment=quality data.train_seeds=[21,22,23] schedule.models.<model>.base_laps=60
    # schedule.models.<model>.epochs=N on the command line (SRN 3 without the last two, SRNs 2 and 5 with
    # trainer.ema_epochs=2); the bundle gives every model that config, trainer keys included
    bundle = compose("demo", ["experiment=quality_laps", "zoo=lean"])
    quality = compose("demo", ["experiment=quality", "zoo=lean"])
    assert bundle.schedule.name == "quality-laps"
    assert list(bundle.data.train_seeds) == [21, 22, 23] and quality.data.get("train_seeds") is None
    ran = {"lean_mcn": 7, "lean_srn_zone1": 24, "lean_srn_zone2": 20, "lean_srn_zone4": 12, "lean_srn_zone5": 16,
           "pilotnet": 15}
    # the weights averaged on the command line (the demo config holds only its own trainer keys)
    extra = {m: ["++trainer.ema_epochs=2"] for m in ("lean_srn_zone2", "lean_srn_zone5")}
    specs = {"lean_mcn": {"name": "lean_mcn", "schedule_as": "mcn"}, "pilotnet": {"name": "pilotnet"},
             **{f"lean_srn_zone{k}": {"name": f"lean_srn_zone{k}", "schedule_as": f"srn_zone{k}"} for k in range(1, 6)}}
    for model, spec in specs.items():
        cli = compose("demo", ["experiment=quality", "zoo=lean", "data.train_seeds=[21,22,23]"] + ([
            f"schedule.models.{model}.base_laps=60", f"schedule.models.{model}.epochs={ran[model]}"]
            if model in ran else []) + extra.get(model, []))
        a, b, q = train_config(bundle, model), train_config(cli, model), train_config(quality, model)
        assert OmegaConf.to_container(a.trainer) == OmegaConf.to_container(b.trainer), model
        assert OmegaConf.to_container(a.data) == OmegaConf.to_container(b.data), model
        got = (choose_base_laps(a, spec), choose_epochs(a, spec))
        assert got == (choose_base_laps(b, spec), choose_epochs(b, spec)), model
        assert got == ((60, ran[model]) if model in ran else (choose_base_laps(q, spec), choose_epochs(q, spec))), model
        # quality's trainer but for the command line's own keys
        assert (OmegaConf.to_container(a.trainer) == OmegaConf.to_container(q.trainer)) == (model not in extra), model
    assert [train_config(bundle, m).trainer.ema_epochs for m in specs] == [2 if m in extra else 0 for m in specs]
    assert train_config(bundle, "lean_mcn").trainer.augment.erase == 0.35  # the MCN's random erasing stays


def test_quality_expert_is_quality_lead_trained_and_validated_on_the_expert_without_a_lead():
    # docs/results.md (expert-target-2026-12-22) trained each servant and PilotNet with experiment=quality_lead
    # trainer.target=expert trainer.label_lead=0 on the command line; the bundle gives every model that config
    # (SRN 4 also with data.base_laps=20 trainer.epochs=20, chosen on the seed-7 laps)
    bundle = compose("demo", ["experiment=quality_expert"])
    given = {"srn_zone4": ["++data.base_laps=20", "++trainer.epochs=20"]}
    assert bundle.schedule.name == "quality-expert"
    for model in ["mcn", *get_tasks().servants(), "pilotnet"]:
        ran = compose("demo", ["experiment=quality_lead", "++trainer.target=expert", "++trainer.label_lead=0",
                               *given.get(model, [])])
        a, b = train_config(bundle, model), train_config(ran, model)
        ta, tb = OmegaConf.to_container(a.trainer), OmegaConf.to_container(b.trainer)
        ta.pop("epochs"), tb.pop("epochs")  # the schedule's epochs against the command line's: compared below
        assert ta == tb, model
        m = {"name": model}
        assert (choose_base_laps(a, m), choose_epochs(a, m)) == (choose_base_laps(b, m), choose_epochs(b, m)), model
        assert (a.trainer.target, a.trainer.val_target, a.trainer.label_lead) == ("expert", None, 0)
    assert train_config(bundle, "srn_zone3").trainer.segment_len == 16  # quality_lead's own settings stay
    assert choose_base_laps(train_config(bundle, "srn_zone5"), {"name": "srn_zone5"}) == 20
    four = train_config(bundle, "srn_zone4")
    assert (choose_base_laps(four, {"name": "srn_zone4"}), choose_epochs(four, {"name": "srn_zone4"})) == (20, 20)


def test_quality_dagger_is_quality_expert_then_a_dagger_round_for_srns_2_and_5(tmp_path):
    # docs/results.md (dagger-quality-2026-12-22) trained quality_expert's seven models, then SRNs 2 and 5 with
    # data.pilot_laps.checkpoints=<round 0> data.pilot_laps.laps_per_direction=10 trainer.ema_epochs=2 on the
    # command line; the bundle's round 0 is quality_expert's and its DAgger round trains that config
    bundle, expert = compose("demo", ["experiment=quality_dagger"]), compose("demo", ["experiment=quality_expert"])
    assert bundle.schedule.name == "quality-dagger" and expert.dagger == 0
    for model in ["mcn", *get_tasks().servants(), "pilotnet"]:
        a, b = train_config(bundle, model), train_config(expert, model)
        assert OmegaConf.to_container(a.trainer) == OmegaConf.to_container(b.trainer), model
        m = {"name": model}
        assert (choose_base_laps(a, m), choose_epochs(a, m)) == (choose_base_laps(b, m), choose_epochs(b, m)), model
    assert bundle.dagger == 1 and list(bundle.data.pilot_laps.models) == ["srn_zone2", "srn_zone5"]
    round0 = tmp_path / "checkpoints-round0"
    for model in ["srn_zone2", "srn_zone5"]:
        rnd = train_config(bundle, model, trainer=OmegaConf.to_container(bundle.dagger_trainer),
                           data={"pilot_laps": {"checkpoints": [str(round0)]}})
        ran = validate(compose("train", ["experiment=quality_expert", f"model={model}",
                                         f"data.pilot_laps.checkpoints={round0}", "data.pilot_laps.laps_per_direction=10",
                                         "data.pilot_laps.models=[srn_zone2,srn_zone5]", "trainer.ema_epochs=2"]))
        assert rnd.trainer.ema_epochs == ran.trainer.ema_epochs == 2
        assert OmegaConf.to_container(rnd.trainer) == OmegaConf.to_container(ran.trainer), model
        pa, pb = rnd.data.pilot_laps, ran.data.pilot_laps
        assert [str(c) for c in pa.checkpoints] == [str(round0)] and str(pb.checkpoints) == str(round0)
        assert pa.laps_per_direction == 10 and list(pa.models) == list(pb.models)
        for key in ["laps_per_direction", "tracks", "seed", "takeover", "giveback", "classifier", "servants"]:
            assert pa[key] == pb[key], key  # the recorded laps are the same (their folder's tag: driver + takeover)


def test_generalize_trains_the_mcn_on_every_training_track_and_validates_on_unseen_tracks(tmp_path):
    cfg = validate(compose("train", ["experiment=generalize", "model=mcn", f"paths.data_dir={tmp_path}"]))
    train, val, test = laps_tracks(cfg.data, tmp_path)
    assert (len(train), len(val), len(test)) == (60, 3, 10)
    assert not {str(t) for t in train} & {str(t) for t in val + test}  # three disjoint sets of roads
    assert role_laps(cfg.data, "train") == (1, 0, 0)  # validation and test on tracks no model trained on
    assert role_laps(cfg.data, "val") == (0, 1, 0) and role_laps(cfg.data, "test") == (0, 0, 1)
    assert schedule_entry(cfg, "mcn")[0] == 2 * len(train)  # the MCN on every training lap
    for name in cfg.schedule.models:
        if name not in ("mcn", "srn_zone3"):  # the servants and PilotNet on the 24 laps of the first 12 tracks
            assert schedule_entry(cfg, name)[0] == 24, name
    # the tight-turn servant also on the next 12 tracks (seed 1200), whose U-turns are drawn near the car's limit
    assert schedule_entry(cfg, "srn_zone3")[0] == 48 and "_s1200_" in Path(train[12]).name
    radii = lambda ts: [s["arc"]["radius"] for t in ts for s in yaml.safe_load(Path(t).read_text())["segments"]
                        if s["zone"] == "tight_turn"]
    assert min(radii(train[12:24])) < 1.4 - 1e-3 <= min(radii(train[:12])) and max(radii(train[12:24])) <= 1.55 + 1e-3
    alone = compose("train", ["experiment=generalize", f"paths.data_dir={tmp_path / 'alone'}", "data.track=[{generated: 12, "
                              "seed: 1000, tasks: [straightaway, swerve, tight_turn, gradual_turn, chicane]}]"])
    assert [Path(t).read_bytes() for t in train[:12]] == [Path(t).read_bytes() for t in laps_tracks(
        alone.data, tmp_path / "alone")[0]]  # the first 12: the same roads as a run on those 12 alone
    assert cfg.classifier == "lean_mcn" and cfg.task_filter == "auto"
    assert cfg.trainer.target == "expert" and cfg.data.randomize == "auto"
    # the demo's DAgger round: the tight-turn servant again, with the laps the hierarchy drives on its 24 tracks
    demo = compose("demo", ["experiment=generalize"])
    assert demo.dagger == 1 and list(demo.data.pilot_laps.models) == ["srn_zone3"] and demo.dagger_trainer.ema_epochs == 2
    assert demo.data.pilot_laps.tracks == 24 and demo.data.pilot_laps.get("checkpoints") is None  # the demo: round 0
    assert compose("demo", []).dagger == 0


def test_a_teacher_named_by_its_model_is_trained_first_and_handed_to_the_student(tmp_path):
    """`schedule.models.<student>.trainer.distill.teacher: <model>`: the demo trains the teacher into its
    checkpoints once and the student learns from that file; hmt train with a bare name is one line."""
    sys.path.insert(0, str(Path(__file__).parent))
    from train_synth import make_frames_folder

    frames = make_frames_folder(tmp_path / "frames", laps_per_direction=7, n_frames=112)  # experiment=demo's 4 + 1 + 2
    cfg = compose("demo", ["data.source=frames", f"+data.frames_dir={frames}",
                           f"paths.output_dir={tmp_path / 'runs'}",
                           "tracking.enabled=false", "trainer.progress=false", "++trainer.epochs=1",
                           "+schedule.models.lean_mcn.trainer={distill: {teacher: mcn}}"])
    out = tmp_path / "runs" / "demo"
    res = demo_app.train_all(cfg, out, None, names=["lean_mcn"])
    assert list(res) == ["mcn", "lean_mcn"]  # the teacher first
    teacher = out / "checkpoints" / "mcn.safetensors"
    assert teacher.is_file()
    from hmt_core.models.checkpoint import read_checkpoint_meta

    meta = read_checkpoint_meta(out / "checkpoints" / "lean_mcn.safetensors")
    assert meta["config"]["trainer"]["distill"]["teacher"] == str(teacher)
    with pytest.raises(ConfigError, match="'mcn' is a model's name: hmt demo trains that model first"):
        demo_app.train(train_config(compose("demo", ["data.source=frames", f"+data.frames_dir={frames}",
                                                     f"paths.output_dir={tmp_path / 'runs2'}", "tracking.enabled=false",
                                                     "trainer.progress=false", "++trainer.epochs=1",
                                                     "++trainer.distill.teacher=mcn"]), "lean_mcn"))

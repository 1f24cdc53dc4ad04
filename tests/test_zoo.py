"""Zoos (conf/zoo/, issue 26): `zoo=paper` is the plugins' own servants, `zoo=lean` the lean hierarchy;
each app composes the same choice, and a lean model trains on its paper counterpart's schedule."""
import subprocess
import sys
from pathlib import Path

import pytest

from hmt_core.config.app import compose
from hmt_core.errors import ConfigError
from hmt_core.models.builder import build_model
from hmt_core.tasks import get_tasks
from hmt_core.train.compose import train_config
from hmt_core.train.laps import choose_base_laps, choose_epochs, schedule_entry

HMT = str(Path(sys.executable).with_name("hmt"))
APPS = ["demo", "evaluate", "drive", "export", "view", "efficiency"]


@pytest.mark.parametrize("app", APPS)
def test_every_app_composes_both_zoos(app):
    extra = {"export": ["checkpoints=x", "out=y"], "view": ["laps=x"]}.get(app, [])
    paper = compose(app, extra)
    assert paper.classifier == "mcn" and dict(paper.servants) == {}
    assert get_tasks().with_servants(paper.servants).servants() == get_tasks().servants()
    lean = compose(app, ["zoo=lean", *extra])
    assert lean.classifier == "lean_mcn"
    assert get_tasks().with_servants(lean.servants).servants() == [f"lean_srn_zone{i}" for i in range(1, 6)]


def test_the_lean_hierarchy_is_leaner_than_pilotnet_in_weights_and_every_model_than_its_paper_twin():
    lean = compose("evaluate", ["zoo=lean"])
    pairs = [(str(lean.classifier), "mcn"), *zip(get_tasks().with_servants(lean.servants).servants(),
                                                get_tasks().servants())]
    models = {a: build_model(a) for a, _ in pairs}
    for a, b in pairs:
        m, p = models[a], build_model(b)
        assert m.cfg["schedule_as"] == b and m.role == p.role and m.history == p.history
        assert m.step_macs() < p.step_macs() / 4
        assert m.cfg.get("task") == p.cfg.get("task")
    assert sum(m.n_params for m in models.values()) <= 2 * build_model("pilotnet").n_params  # the bound


def test_a_lean_model_trains_on_its_paper_twins_schedule_unless_the_schedule_names_it():
    assert Path(str(compose("demo", ["experiment=quality", "zoo=lean"]).out_dir)).name == "quality-lean"  # beside
    study = compose("demo", ["experiment=demo", "zoo=lean"])  # runs/quality, never over it; demo names no lean model
    for lean, paper in [("lean_mcn", "mcn"), ("lean_srn_zone4", "srn_zone4"), ("lean_srn_zone1", "srn_zone1")]:
        a, b = train_config(study, lean), train_config(study, paper)
        assert schedule_entry(a, lean, a.model.schedule_as) == schedule_entry(b, paper)
        assert choose_base_laps(a, a.model) == choose_base_laps(b, b.model) is not None
        assert choose_epochs(a, a.model) == choose_epochs(b, b.model)
    assert schedule_entry(train_config(study, "lean_mcn"), "lean_mcn") == (None, None)  # without schedule_as
    quality = compose("demo", ["experiment=quality", "zoo=lean"])  # names the lean models (the servants: their own epochs)
    a, b = train_config(quality, "lean_srn_zone4"), train_config(quality, "srn_zone4")
    assert schedule_entry(a, "lean_srn_zone4", "srn_zone4") == (8, 120) and schedule_entry(b, "srn_zone4") == (8, 50)
    assert schedule_entry(train_config(quality, "lean_mcn"), "lean_mcn", "mcn") == schedule_entry(quality, "mcn")  # laps, epochs


def test_an_unknown_task_in_a_zoo_is_one_line():
    with pytest.raises(ConfigError, match=r"servants: no driving task named 'hairpin' \(registered: "):
        get_tasks().with_servants({"hairpin": "srn_zone1"})
    r = subprocess.run([HMT, "evaluate", "+servants.hairpin=srn_zone1", "checkpoints=/nonexistent"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith("error: servants: no driving task named")

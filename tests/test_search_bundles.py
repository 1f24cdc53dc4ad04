"""The lean hierarchy's search bundles (conf/hparams_search/lean_*.yaml, issue 26): one per driving task
and one for the MCN, each composed by Hydra as `hmt train hparams_search=<name>` would; each scores
trials on a validation metric with the live cost (MACs per live step) and the issue's quality bound,
and every value of its search space addresses a layer key that exists: the smallest and the largest
choice of every parameter build a model."""
import re

import pytest
from omegaconf import OmegaConf

from hmt_core.config import to_plain
from hmt_core.config.app import compose
from hmt_core.models.builder import build_model
from hmt_core.tasks import get_tasks

BUNDLES = {"lean_mcn": "mcn", **{f"lean_{s}": s for s in get_tasks().servants() if s.startswith("srn_zone")}}
# bundle -> the paper model its lean model stands in for (and trains as: `schedule_as`)
SEARCHABLE = {"conv2d": {"out", "kernel", "stride"}, "maxpool": {"kernel"}, "dropout": {"p"},
              "rnn": {"hidden", "cell"}, "linear": {"out"}}
# op -> the keys a search may vary: a parameter is a list index, so a layer added to a lean model shifts the
# indices after it, and a key that lands on a layer of another kind (a width on a dropout, a pooling's kernel
# on a linear) means the bundle was not updated with the model


def _choices(spec: str) -> list:
    m = re.fullmatch(r"choice\((.*)\)", spec.strip())
    assert m, spec
    def value(v):
        for kind in (int, float):
            try:
                return kind(v)
            except ValueError:
                pass
        return v
    return [value(v.strip()) for v in m.group(1).split(",")]


@pytest.mark.parametrize("name", sorted(BUNDLES))
def test_a_lean_search_bundle_composes_and_its_whole_space_builds(name):
    cfg = compose("train", [f"hparams_search={name}"], return_hydra_config=True)
    assert cfg.model.name == f"lean_{BUNDLES[name]}" and cfg.model.schedule_as == BUNDLES[name]
    assert cfg.schedule.name == "quality" and BUNDLES[name] in cfg.schedule.models  # experiment=quality's laps
    assert cfg.objective == "shallow" and cfg.search.cost == "macs" and cfg.search.metric.startswith("val_")
    assert cfg.search.bound == (0.98 if cfg.model.role == "classifier" else 8.0)
    assert cfg.data.val_laps_per_direction >= 1
    params = {k: _choices(v) for k, v in cfg.hydra.sweeper.params.items()}
    assert len(params) >= 5 and cfg.hydra.sweeper.n_trials >= 4
    for key in params:
        _model, _layers, index, field = key.split(".")
        layer = cfg.model.layers[int(index)]
        assert field in SEARCHABLE.get(layer.op, ()), f"{key} lands on a {layer.op} layer"
        # the model as committed is a point of its own search space: this catches a key that lands on a layer of
        # the same kind in another place (a pooling's kernel on the convolution that took the pooling's index)
        if field in layer:
            assert layer[field] in params[key], f"{key}: the model's {layer[field]!r} is not a choice"
    base = build_model(to_plain(cfg.model))
    for pick in (min, max):
        m = OmegaConf.create(to_plain(cfg.model))
        for key, values in params.items():
            OmegaConf.update(m, key[len("model."):], pick(values, key=str) if isinstance(values[0], str) else pick(values))
        model = build_model(to_plain(m))
        assert model.history == base.history  # the paper's history lengths stay
        assert 0 < model.step_macs() < build_model(BUNDLES[name]).step_macs()  # every point is leaner than the paper's

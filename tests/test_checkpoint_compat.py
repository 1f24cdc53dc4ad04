"""A checkpoint written before the package was layered (by hmt at commit 82ffeee, when the checkpoint
module was hmt_core/checkpoint.py) loads after it: checkpoints carry their model config, not class paths.
The fixture is a tiny recurrent servant with deterministic non-zero weights; its steering on a seeded input
was recorded by the old code on an AMD EPYC, so it is compared within float tolerance, not exactly."""
import json
from pathlib import Path

import torch

from hmt_core.models.checkpoint import load_checkpoint, read_checkpoint_meta

FIXTURE = Path(__file__).parent / "fixtures" / "tiny_servant_82ffeee.safetensors"


def test_a_checkpoint_from_before_the_move_loads_and_steers_as_it_did():
    expected = json.loads(FIXTURE.with_suffix(".json").read_text())
    meta = read_checkpoint_meta(FIXTURE)
    assert meta["model_config"]["name"] == "tiny_rnn_servant" and "82ffeee" in meta["note"]
    model, meta2 = load_checkpoint(FIXTURE)
    assert meta2 == meta
    assert (model.role, model.history, model.n_params, model.smoothing) == ("servant", 3, 1237, 0.25)
    g = torch.Generator().manual_seed(expected["input_seed"])
    x = torch.randint(0, 256, tuple(expected["input_shape"]), generator=g, dtype=torch.uint8)
    with torch.no_grad():
        y = model(x)
    assert y.abs().min() > 1.0  # the weights are real: an untrained servant would steer 0
    torch.testing.assert_close(y, torch.tensor(expected["steering"]), rtol=1e-4, atol=1e-3)

"""Every registered model (as timm does): builds, runs forward and backward, right shapes, finite values,
and the summary's parameter count equals the module's."""
import pytest
import torch

from hmt_core.models.builder import build_model, find_model_file
from hmt_core.config import CONF_DIR
from hmt_core.interfaces import Classifier, Servant
from hmt_core.plugins import get_manager
from hmt_core.models.summary import summary_table
from hmt_core.tasks import get_tasks

from conftest import randomize_head


def all_model_names():
    dirs = [CONF_DIR, *get_manager().config_dirs()]
    return sorted({p.stem for d in dirs for p in (d / "model").glob("*.yaml")})


MODELS = all_model_names()


def test_zoo_is_registered():
    assert {"mcn", "srn_zone1", "srn_zone2", "srn_zone3", "srn_zone4", "srn_zone5", "pilotnet"} <= set(MODELS)


@pytest.mark.parametrize("name", MODELS)
def test_forward_backward(name):
    torch.manual_seed(0)
    m = randomize_head(build_model(name))
    x = torch.randint(0, 256, (2, m.history, *m.input_shape), dtype=torch.uint8)
    y = m(x)
    if m.role == "classifier":
        assert isinstance(m, Classifier)
        assert y.shape == (2, len(get_tasks()))
    else:
        assert isinstance(m, Servant)
        assert y.shape == (2,)
    assert torch.isfinite(y).all()
    y.float().pow(2).sum().backward()
    grads = [p.grad for p in m.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert all(g.abs().sum() > 0 for g in grads if g.dim() > 1)  # every weight matrix learns


@pytest.mark.parametrize("name", MODELS)
def test_summary_counts_match_module(name):
    m = build_model(name)
    assert sum(lay.params for lay in m.layers) == sum(p.numel() for p in m.parameters()) == m.n_params
    table = summary_table(m)
    assert f"total parameters: {m.n_params:,}" in table
    assert m.window_macs() >= m.step_macs() > 0


@pytest.mark.parametrize("name", MODELS)
def test_encode_decode_equals_forward(name):
    m = randomize_head(build_model(name)).eval()
    x = torch.randint(0, 256, (3, m.history, *m.input_shape), dtype=torch.uint8)
    with torch.no_grad():
        feats = m.encode(x.flatten(0, 1))
        y2 = m.decode({k: v.reshape(3, m.history, *v.shape[1:]) for k, v in feats.items()})
        assert torch.allclose(m(x), y2, atol=1e-5)


def test_pilotnet_matches_published_parameter_count():
    # Bojarski et al. 2016: 5 conv + FC 100-50-10-1 on 3x66x200 = 252,219 parameters (~27M connections).
    m = build_model("pilotnet", input_shape=[3, 66, 200])
    assert m.n_params == 252_219
    assert [lay.info.shape for lay in m.layers if lay.op_name == "conv2d"] == [
        (24, 31, 98), (36, 14, 47), (48, 5, 22), (64, 3, 20), (64, 1, 18)]
    assert 26e6 < m.step_macs() < 28e6


def test_paper_architecture_facts():
    h = {n: build_model(n).history for n in ("srn_zone1", "srn_zone2", "srn_zone3", "srn_zone5")}
    assert h == {"srn_zone1": 1, "srn_zone2": 20, "srn_zone3": 30, "srn_zone5": 40}
    z2, z4 = build_model("srn_zone2"), build_model("srn_zone4")
    convs = {n: [lay.op.out for lay in m.layers if lay.op_name == "conv2d"] for n, m in (("z2", z2), ("z4", z4))}
    # Zone 4: Zone 2's network with a very deep initial convolution in front, and a longer RNN
    assert z4.history >= 30 and convs["z4"][1:] == convs["z2"] and convs["z4"][0] > convs["z2"][0]
    z5 = build_model("srn_zone5")
    by = {lay.name: lay for lay in z5.layers}
    assert by["conv1"].op.out == 24 and by["conv2"].op.out == 36 and by["conv2"].inputs == ["conv1"]
    assert by["memory"].inputs == ["rnn_a", "rnn_b"] and by["fc"].info.shape == (100,)
    assert sorted(z5.handoff) == ["rnn_a:in", "rnn_b:in"]
    # the RNN servants: only Zone 5 has a fully connected layer besides the output ("used in
    # conjunction with fully-connected layers only in one SRN model"); Zone 1 (no RNN) has one hidden
    linears = {n: [lay.info.shape for lay in build_model(n).layers if lay.op_name == "linear"]
               for n in ("srn_zone1", "srn_zone2", "srn_zone3", "srn_zone4", "srn_zone5")}
    assert linears == {"srn_zone1": [(50,), (1,)], "srn_zone2": [(1,)], "srn_zone3": [(1,)], "srn_zone4": [(1,)],
                       "srn_zone5": [(100,), (1,)]}


def test_output_layer_starts_at_zero():
    m = build_model("srn_zone5")
    with torch.no_grad():
        assert float(m(torch.randint(0, 256, (2, 40, 6, 94, 168), dtype=torch.uint8)).abs().max()) == 0.0


def test_input_shape_override_and_file_lookup():
    m = build_model("mcn", input_shape=[6, 47, 84])
    assert m.input_shape == (6, 47, 84)
    assert m(torch.zeros(1, 1, 6, 47, 84, dtype=torch.uint8)).shape == (1, len(get_tasks()))
    assert find_model_file("srn_zone5").name == "srn_zone5.yaml"


def test_readme_zoo_table_is_generated():
    from pathlib import Path

    from hmt_core.models.summary import BEGIN, END, zoo_table

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    zoo = [n for n in MODELS if n != "srn_hairpin"]  # the README lists the bundled zoo
    assert text.split(BEGIN, 1)[1].split(END, 1)[0].strip() == zoo_table(zoo).strip()

"""Builder errors: one line naming the file, the layer and the problem."""
import subprocess
import sys

import pytest
import torch
from conftest import randomize_head

from hmt_core.models.builder import build_model
from hmt_core.errors import ConfigError

BASE = "name: t\nrole: servant\ninput: [6, 94, 168]\nlayers:\n"


def write(tmp_path, layers, head=BASE):
    p = tmp_path / "bad.yaml"
    p.write_text(head + layers)
    return p


@pytest.mark.parametrize("layers,needle", [
    ("  - {op: conv3d, out: 4, kernel: 3}\n  - {op: flatten}\n  - {op: linear, out: 1}\n",
     "layer 0 (conv3d0): unknown op 'conv3d'"),
    ("  - {op: conv2d, out: 4, kernal: 3}\n", "layer 0 (conv2d0), op conv2d: unknown key 'kernal'"),
    ("  - {op: conv2d, out: 4}\n", "layer 0 (conv2d0), op conv2d: missing required key 'kernel'"),
    ("  - {op: conv2d, out: four, kernel: 3}\n", "op conv2d: key 'out' must be int"),
    ("  - {op: conv2d, out: 4, kernel: 3}\n  - {op: linear, out: 1}\n",
     "layer 1 (linear1), op linear: linear needs a flat input, got 4x92x166"),
    ("  - {op: conv2d, out: 4, kernel: 200}\n", "kernel 200x200 does not fit input 6x94x168"),
    ("  - {op: flatten}\n  - {op: linear, out: 8, name: a}\n  - {op: conv2d, out: 4, kernel: 3, from: a}\n",
     "layer 2 (conv2d2), op conv2d: conv2d needs an image input"),
    ("  - {op: flatten}\n  - {op: linear, out: 1, from: nowhere}\n", "'from' names 'nowhere'"),
    ("  - {op: flatten}\n  - {op: rnn, hidden: 4, frames: 3}\n  - {op: rnn, hidden: 4, frames: 3}\n",
     "rnn needs a per-frame input"),
    ("  - {op: flatten, name: a}\n  - {op: rnn, name: r, hidden: 4, frames: 3}\n"
     "  - {op: concat, from: [a, r]}\n  - {op: linear, out: 1}\n", "concat inputs mix per-frame and per-sample"),
    ("  - {op: flatten}\n  - {op: linear, out: 3}\n", "a servant must output 1 value(s) per sample, this one outputs 3"),
    ("  - {op: flatten}\n  - {op: linear, out: 1, act: tanh}\n", "key 'act' must be one of"),
    ("  - {op: flatten}\n  - {op: rnn, hidden: 4, frames: 3, cell: transformer}\n  - {op: linear, out: 1}\n",
     "op rnn: key 'cell' must be one of ('elman', 'gru', 'lstm'), got 'transformer'"),
])
def test_builder_errors_name_file_layer_and_problem(tmp_path, layers, needle):
    p = write(tmp_path, layers)
    with pytest.raises(ConfigError) as e:
        build_model(p)
    msg = str(e.value)
    assert str(p) in msg and needle in msg and "\n" not in msg


def test_model_level_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown model key"):
        build_model(write(tmp_path, "  - {op: flatten}\n", head=BASE.replace("layers:", "layer: 1\nlayers:")))
    with pytest.raises(ConfigError, match="missing model key 'role'"):
        build_model(write(tmp_path, "  - {op: flatten}\n", head="name: t\ninput: [6, 9, 9]\nlayers:\n"))
    with pytest.raises(ConfigError, match="'input' must be"):
        build_model(write(tmp_path, "  - {op: flatten}\n", head="name: t\nrole: servant\ninput: [6, 9]\nlayers:\n"))
    with pytest.raises(ConfigError, match="no model config named 'nope'"):
        build_model("nope")


def test_default_input_and_split_graph(tmp_path):
    p = write(tmp_path, "  - {op: conv2d, name: c, out: 4, kernel: 5, stride: 4}\n  - {op: flatten, name: f}\n"
                        "  - {op: rnn, name: r1, hidden: 8, frames: 5}\n  - {op: maxpool, from: c, kernel: 2}\n"
                        "  - {op: flatten, name: g}\n  - {op: rnn, name: r2, hidden: 8, frames: 3}\n"
                        "  - {op: concat, from: [r1, r2]}\n  - {op: linear, out: 1}\n")
    m = build_model(p)
    # the frame stage hands each rnn its input already projected by the rnn's input weights
    assert m.history == 5 and m.handoff == ["r1:in", "r2:in"]
    feats = m.encode(torch.zeros(7, 6, 94, 168))
    assert feats["r1:in"].shape == feats["r2:in"].shape == (7, 8)
    assert m.layers[-1].op.spec["act"] == "none" and m.layers[0].op.spec["act"] == "relu"


@pytest.mark.parametrize("cell,gates", [("elman", 1), ("gru", 3), ("lstm", 4)])
def test_rnn_cells_read_only_their_window(tmp_path, cell, gates):
    """Each rnn cell has its torch parameter count (and MACs to match) and reads only its last `frames`
    frames of the window: frames older than that do not change the output."""
    cell_key = "" if cell == "elman" else f", cell: {cell}"
    p = write(tmp_path, "  - {op: conv2d, out: 2, kernel: 5, stride: 4}\n  - {op: flatten, name: f}\n"
                        f"  - {{op: rnn, name: r, hidden: 6, frames: 3{cell_key}}}\n  - {{op: linear, out: 1}}\n")
    m = build_model(p)
    rnn = m.mods["r"]
    in_f = 2 * 23 * 41
    assert sum(q.numel() for q in rnn.parameters()) == gates * (in_f * 6 + 6 * 6 + 2 * 6)
    # a live step projects the newest frame only; from scratch every frame of the window
    assert m.layers[2].macs == gates * (in_f * 6 + 3 * 6 * 6)
    assert m.window_macs() - m.step_macs() == gates * 2 * in_f * 6 + 2 * m.layers[0].macs
    randomize_head(m)
    g = torch.Generator().manual_seed(0)
    x = torch.randint(0, 256, (2, 5, 6, 94, 168), generator=g).float()
    y = m(x)
    x2 = x.clone()
    x2[:, :2] = torch.randint(0, 256, (2, 2, 6, 94, 168), generator=g).float()  # outside the 3-frame window
    x3 = x.clone()
    x3[:, 3] = torch.randint(0, 256, (6, 94, 168), generator=g).float()  # inside it
    assert torch.equal(m(x2), y) and not torch.allclose(m(x3), y)
    w_ih = rnn.rnn.weight_ih_l0.abs().max().item()
    if cell == "elman":  # torch's own init, as the paper's layer has always been trained
        assert w_ih > in_f ** -0.5
    else:  # gated cells: nn.Linear's fan-in bound on the input weights, or the gates saturate
        assert w_ih <= in_f ** -0.5


@pytest.mark.parametrize("cell", ["elman", "gru", "lstm"])
def test_rnn_split_computes_torchs_cell(cell):
    """project (per frame) + recur (per window) is torch.nn.RNN / GRU / LSTM on the window's last frames."""
    from hmt_core.models.ops import WindowRNN

    torch.manual_seed(0)
    m = WindowRNN(50, 8, 5, cell).double()
    x = torch.randn(3, 7, 50, dtype=torch.double)
    _, h = m.rnn(x[:, -5:])
    want = (h[0] if isinstance(h, tuple) else h)[-1]
    assert torch.allclose(m(x), want, atol=1e-12)
    p = m.project(x.flatten(0, 1)).unflatten(0, (3, 7))
    assert torch.allclose(m.recur(p), want, atol=1e-12)


def test_summary_cli_bad_model_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hmt_core.summary", "model=srn_zone5", "model.layers.1.kernal=3"],
                       capture_output=True, text=True)
    assert r.returncode != 0
    r = subprocess.run([sys.executable, "-m", "hmt_core.summary", "model=srn_zone5", "+model.layers.1.kernal=3"],
                       capture_output=True, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "srn_zone5.yaml" in lines[0] and "unknown key 'kernal'" in lines[0]


def test_summary_cli_prints_table():
    r = subprocess.run([sys.executable, "-m", "hmt_core.summary", "model=srn_zone5"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "rnn_a" in r.stdout and "total parameters: 2,390,645" in r.stdout
    r = subprocess.run([sys.executable, "-m", "hmt_core.summary", "model=pilotnet", "model.input=[3,66,200]"],
                       capture_output=True, text=True)
    assert "total parameters: 252,219" in r.stdout


def test_train_step_benchmark_compares_the_same_function():
    """benchmarks/train_step.py's baseline (raw features, torch's fused rnn in every window) computes
    what the model computes, so its ratio is the split's speed alone."""
    from benchmarks.train_step import per_window

    m = randomize_head(build_model("srn_zone2"))
    base = per_window(m)
    assert base.handoff == ["flatten3"] and m.handoff == ["rnn4:in"]
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (24, 6, 94, 168), generator=g).float()
    rows = torch.arange(19, 24)
    with torch.no_grad():
        want, got = base.decode_windows(base.encode(frames), rows=rows), m.decode_windows(m.encode(frames), rows=rows)
    assert got.abs().max() > 0 and torch.allclose(got, want, atol=1e-3)

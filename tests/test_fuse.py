"""The fused stem (hmt_core/models/fuse.py, issue 26): the first layers the models share run in one call,
and the live step steers as without it and as `run_lap` does, for the lean zoo and the paper's."""
import numpy as np
import pytest
import torch

from hmt_core.config.app import compose
from hmt_core.models.builder import build_model
from hmt_core.models.dispatcher import Dispatcher
from hmt_core.models.fuse import FusedStem, chain
from hmt_core.tasks import get_tasks

from conftest import randomize_head
from test_dispatcher import Schedule

SHAPE = [6, 47, 84]  # half-size frames keep the test quick; the models are the zoos' own YAML
SEQ = [0] * 6 + [1] * 8 + [4] * 8 + [2] * 6 + [3] * 6 + [0] * 4  # a switch into every servant


def zoo(name: str) -> tuple[dict, object]:
    """{model name: model} of a zoo (conf/zoo/) with random heads, and its task registry."""
    z = compose("evaluate", [f"zoo={name}"])
    tasks = get_tasks().with_servants(z.servants)
    names = [str(z.classifier), *tasks.servants()]
    torch.manual_seed(0)
    models = {n: randomize_head(build_model(n, input_shape=SHAPE), seed=i).eval() for i, n in enumerate(names)}
    return models, tasks, str(z.classifier)


def test_the_zoos_first_layers_fuse_into_one_call_and_alike_second_ones_into_a_grouped_one():
    models, tasks, classifier = zoo("lean")
    stem = FusedStem(list(models.values()))
    (norm, root), = stem._plan(tuple(sorted(id(m) for m in models.values())))
    assert norm == ("normalize", -1.0, 1.0 / 127.5)
    members, stage, children, level = root
    assert len(members) == 6 and level == 1 and stage.conv.groups == 1  # one convolution for the six
    assert stage.splits == [m.mods[chain(m)[1][0].name][0].out_channels for m in members]  # 8-16 kernels each
    assert children == []  # the searches gave every second convolution its own widths: nothing alike to group
    # the paper's zoo: the MCN and SRNs 1 and 3 go on with the same 24 -> 36 convolution, one grouped call
    models, tasks, classifier = zoo("paper")
    (_, root), = FusedStem(list(models.values()))._plan(tuple(sorted(id(m) for m in models.values())))
    assert len(root[0]) == 6
    groups = {frozenset(m.name for m in c[0]): c[1] for c in root[2]}
    assert groups[frozenset({"mcn", "srn_zone1", "srn_zone3"})].conv.groups == 3
    assert groups[frozenset({"srn_zone2", "srn_zone5"})].conv is None  # both pool 4x4 first: one pooling


def test_fused_outputs_are_the_models_own_layers():
    models, _, _ = zoo("lean")
    x = torch.as_tensor(np.random.default_rng(3).integers(0, 256, (1, *SHAPE), dtype=np.uint8))
    stem = FusedStem(list(models.values()))
    with torch.inference_mode():
        given = stem(x, list(models.values()), {})
        for m in models.values():
            plain = m.encode(x)
            fused = m.encode(x, live=True, given=given[id(m)])
            assert len(given[id(m)]) >= 2  # the normalization and at least the first convolution came from the stem
            for k in plain:
                torch.testing.assert_close(fused[k], plain[k], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("name,eager,warm", [("lean", True, None), ("lean", False, 0.15), ("paper", True, None)])
def test_fused_step_steers_as_the_plain_step_and_run_lap(name, eager, warm):
    models, tasks, classifier = zoo(name)
    frames = np.random.default_rng(5).integers(0, 256, (len(SEQ), *SHAPE), dtype=np.uint8)
    kw = dict(classifier=classifier, tasks=tasks, eager=eager, warm=warm, handover=2)
    plain = Dispatcher.from_registry(models, decide=Schedule(SEQ), **kw)
    fused = Dispatcher.from_registry(models, decide=Schedule(SEQ), fuse=True, **kw)
    a, b = [plain.step(f) for f in frames], [fused.step(f) for f in frames]
    assert [x.task_id for x in a] == [x.task_id for x in b]
    np.testing.assert_allclose([x.steering for x in b], [x.steering for x in a], atol=1e-3)
    np.testing.assert_allclose(np.stack([x.probs for x in b]), np.stack([x.probs for x in a]), atol=1e-5)
    assert np.ptp([x.steering for x in a]) > 1.0  # the servants steer (random heads): the check can fail
    plain.decide = Schedule(SEQ)
    lap = plain.run_lap(frames, chunk=16)
    np.testing.assert_allclose([x.steering for x in b], lap["steering"], atol=1e-3)
    assert fused.stem is not None and plain.stem is None


def test_models_without_a_shared_start_run_unfused():
    """A model whose first layer is not the normalization of its input, or the only one of its kind,
    gets no stem: it runs its own layers."""
    odd = build_model({"name": "odd", "role": "servant", "input": SHAPE, "layers": [
        {"op": "conv2d", "out": 4, "kernel": 3, "stride": 2}, {"op": "flatten"}, {"op": "linear", "out": 1}]})
    lone = build_model({"name": "lone", "role": "servant", "input": SHAPE, "layers": [
        {"op": "normalize"}, {"op": "conv2d", "out": 4, "kernel": 7, "stride": 5}, {"op": "flatten"},
        {"op": "linear", "out": 1}]})
    assert chain(odd) == (None, [])
    stem = FusedStem([odd, lone])
    assert stem(torch.zeros((1, *SHAPE), dtype=torch.uint8), [odd, lone], {}) == {}


def _servant(name: str, layers: list) -> dict:
    return {"name": name, "role": "servant", "input": SHAPE, "output_scale": 100,
            "layers": [{"op": "normalize", "name": "norm"}, *layers, {"op": "linear", "name": "out", "out": 1}]}


@pytest.mark.parametrize("padding", [0, 1])
def test_the_normalization_folds_into_the_first_convolution_unless_it_pads(padding):
    """Without padding the stem folds x * scale + offset into the fused kernels and bias (the raw frame goes
    in); a model that also reads the normalized frame elsewhere still gets it; with padding (zeros of the
    normalized frame, not of the raw one) nothing folds. Either way the models' outputs are their own."""
    conv = {"op": "conv2d", "name": "c1", "kernel": 4, "stride": 4, "padding": padding}
    plain = build_model(_servant("plain", [{**conv, "out": 8}, {"op": "flatten", "name": "f"}]))
    branch = build_model(_servant("branch", [
        {**conv, "out": 4}, {"op": "conv2d", "name": "side", "from": "norm", "out": 4, "kernel": 5, "stride": 5},
        {"op": "flatten", "name": "f1", "from": "c1"}, {"op": "flatten", "name": "f2", "from": "side"},
        {"op": "concat", "name": "cat", "from": ["f1", "f2"]}]))
    models = [randomize_head(plain.eval(), seed=1), randomize_head(branch.eval(), seed=2)]
    stem = FusedStem(models)
    (_, root), = stem._plan(tuple(sorted(id(m) for m in models)))
    assert root[1].folds is (padding == 0)
    assert stem.reads_norm == {id(models[0]): False, id(models[1]): True}
    x = torch.as_tensor(np.random.default_rng(5).integers(0, 256, (1, *SHAPE), dtype=np.uint8))
    twin = randomize_head(build_model(_servant("twin", [{**conv, "out": 4}, {"op": "flatten", "name": "f"}])).eval(), 3)
    alone = FusedStem([models[0], twin])  # no model of this pair reads the normalized frame after the stem
    with torch.inference_mode():
        given = stem(x, models, {})
        assert all(given[id(m)]["norm"] is not None for m in models)  # the branch model reads it: computed once
        given_pair = alone(x, [models[0], twin], {})
        assert (given_pair[id(twin)]["norm"] is None) is (padding == 0)  # folded and read by nobody: not computed
        for m, g in [(m, given[id(m)]) for m in models] + [(m, given_pair[id(m)]) for m in (models[0], twin)]:
            want, got = m.encode(x), m.encode(x, live=True, given=g)
            for k in want:
                torch.testing.assert_close(got[k], want[k], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("name", ["lean", "paper"])
def test_staggered_folds_give_every_servants_window_fold_at_every_frame(name):
    """Eager and fused, each rnn takes one batched cell step per frame (models/folds.py): at every frame of
    two laps (a reset between them: the folds start again from the lap's first frame) every rnn's last
    hidden state from its folds is the fold of its window, and the steering is the plain step's and
    `run_lap`'s. The hidden weights are scaled up so that a window's state remembers its first frames
    (untrained, the cells forget within a window: a fold started from the wrong state would not show)."""
    models, tasks, classifier = zoo(name)
    with torch.no_grad():
        for m in models.values():
            for rnn in m.projected:
                m.mods[rnn].rnn.weight_hh_l0.mul_(2.0 if m.mods[rnn].cell == "elman" else 6.0)
    seq = ([0] * 9 + [1] * 9 + [4] * 9 + [2] * 9 + [3] * 9) * 2  # 90 frames: switches after every window filled
    kw = dict(classifier=classifier, tasks=tasks, eager=True, handover=2)
    plain = Dispatcher.from_registry(models, decide=Schedule(seq), **kw)
    fused = Dispatcher.from_registry(models, decide=Schedule(seq), fuse=True, **kw)
    cells = sorted((g.cell, g.T, len(g.members)) for g in fused.folds.groups)
    # the lean zoo's three LSTMs (SRN 4, SRN 5's two) are one group; every servant with an rnn folds
    assert cells == ([("elman", 30, 1), ("gru", 20, 1), ("lstm", 40, 3)] if name == "lean" else
                     [("elman", 30, 1), ("gru", 20, 1), ("gru", 40, 3)])
    assert sum(s in fused.folds for s in fused.servants.values()) == 4
    for lap, n in enumerate((len(seq), 47)):
        frames = np.random.default_rng(lap).integers(0, 256, (n, *SHAPE), dtype=np.uint8)
        plain.reset(), fused.reset()
        plain.decide, fused.decide = Schedule(seq), Schedule(seq)
        a, b = [], []
        for t, f in enumerate(frames):
            a.append(plain.step(f).steering)
            b.append(fused.step(f).steering)
            for tid, s in fused.servants.items():
                if s not in fused.folds:
                    continue
                got, window = fused.folds.final(s, t), fused.states[tid].window(t)
                with torch.inference_mode():
                    for rnn, (key, _) in s.projected.items():
                        torch.testing.assert_close(got[rnn], s.mods[rnn].recur(window[key]), rtol=2e-3, atol=1e-4)
        np.testing.assert_allclose(b, a, atol=1e-3)
        assert np.ptp(a) > 1.0  # the servants steer (random heads): the check can fail
        plain.decide = Schedule(seq)
        np.testing.assert_allclose(b, plain.run_lap(frames, chunk=16)["steering"], atol=1e-3)

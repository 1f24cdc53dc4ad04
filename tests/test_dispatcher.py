"""Dispatcher: live `step` equals the batched lap path, across task switches, with feature caching."""
import numpy as np
import pytest
import torch

from hmt_core.models.builder import build_model
from hmt_core.config.schema import task_filter_value
from hmt_core.interfaces import filter_step, task_belief
from hmt_core.models.dispatcher import TASK_FILTER_GRID, Dispatcher, SingleServant
from hmt_core.errors import ConfigError
from hmt_core.tasks import get_tasks

from conftest import randomize_head

SHAPE = [6, 47, 84]  # half-size frames keep the test quick; the models are the zoo's own YAML


@pytest.fixture(scope="module")
def models():
    torch.manual_seed(0)
    names = ["mcn"] + [t.servant for t in get_tasks()]
    return {n: randomize_head(build_model(n, input_shape=SHAPE), seed=i) for i, n in enumerate(names)}


class Schedule:
    """A decision rule that walks through tasks in a fixed order (forces switches)."""

    def __init__(self, seq):
        self.seq, self.i = seq, 0

    def __call__(self, probs):
        v = self.seq[self.i % len(self.seq)]
        self.i += 1
        return v


SEQ = [0] * 8 + [1] * 12 + [4] * 20 + [2] * 6 + [3] * 9 + [1] * 3 + [0] * 4 + [4] * 8


def test_step_equals_batched_across_task_switches(models):
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (len(SEQ), *SHAPE), dtype=np.uint8)
    d = Dispatcher.from_registry(models, decide=Schedule(SEQ))
    live = [d.step(f) for f in frames]
    d.decide = Schedule(SEQ)
    lap = d.run_lap(frames, chunk=16)
    assert [x.task_id for x in live] == list(lap["task_id"]) == [get_tasks()[i].id for i in SEQ]
    np.testing.assert_allclose([x.steering for x in live], lap["steering"], atol=1e-3)
    np.testing.assert_allclose(np.stack([x.probs for x in live]), lap["probs"], atol=1e-5)
    np.testing.assert_allclose([x.throttle for x in live], lap["throttle"])
    # every frame is encoded at most once per servant: when zone 5 (40 frames) takes over at frame 20,
    # it encodes frames 0..20 once (21), then one frame per step
    enc = [x.extra["encoded"] for x in live]
    assert enc[20] == 21 and set(enc[21:40]) == {1}
    assert all(-100 <= x.steering <= 100 for x in live)


def test_eager_mode_same_steering_constant_work(models):
    rng = np.random.default_rng(2)
    frames = rng.integers(0, 256, (len(SEQ), *SHAPE), dtype=np.uint8)
    lazy = Dispatcher.from_registry(models, decide=Schedule(SEQ))
    eager = Dispatcher.from_registry(models, decide=Schedule(SEQ), eager=True)
    a, b = [lazy.step(f) for f in frames], [eager.step(f) for f in frames]
    np.testing.assert_allclose([x.steering for x in a], [x.steering for x in b], atol=1e-3)
    # eager: every servant encodes exactly the new frame at every step, so no catch-up at a switch
    assert {x.extra["encoded"] for x in b} == {len(models) - 1}


def test_warm_servants_encode_ahead_and_steer_as_lazy(models):
    """``warm=p``: every servant whose task the MCN gives at least p has the frame in its cache after
    the step (so a switch to it finds it warm), the servants of implausible tasks encode nothing, and
    the steering is the lazy path's."""
    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (len(SEQ), *SHAPE), dtype=np.uint8)
    lazy = Dispatcher.from_registry(models, decide=Schedule(SEQ))
    warm = Dispatcher.from_registry(models, decide=Schedule(SEQ), warm=0.2)
    a, b = [lazy.step(f) for f in frames[:1]], []
    tasks = get_tasks()
    for t, f in enumerate(frames):
        if t:
            a.append(lazy.step(f))
        d = warm.step(f)
        b.append(d)
        plausible = {tasks[i].id for i, p in enumerate(d.probs) if p >= 0.2} | {d.task_id}
        assert {tid for tid, st in warm.states.items() if t in st} == plausible
    np.testing.assert_allclose([x.steering for x in a], [x.steering for x in b], atol=1e-3)
    assert sum(x.extra["encoded"] for x in b) < len(frames) * (len(models) - 1)  # less than eager
    with pytest.raises(ConfigError, match="warm must be null or a probability"):
        Dispatcher.from_registry(models, warm=1.5)


def test_argmax_default_and_throttle_of_task(models):
    d = Dispatcher.from_registry(models)
    frame = np.zeros(SHAPE, dtype=np.uint8)
    dec = d.step(frame)
    tasks = get_tasks()
    assert dec.task_id == tasks[int(np.argmax(dec.probs))].id
    assert dec.throttle == tasks.by_id(dec.task_id).throttle
    assert dec.probs.shape == (len(tasks),) and abs(dec.probs.sum() - 1) < 1e-5


def test_steering_is_clamped(models):
    s = build_model("srn_zone1", input_shape=SHAPE)
    with torch.no_grad():
        s.mods[s.output].bias.fill_(1000.0)
    d = Dispatcher.from_registry({**models, "srn_zone1": s}, decide=lambda p: 0)
    assert d.step(np.zeros(SHAPE, dtype=np.uint8)).steering == 100.0


def test_composition_errors(models):
    with pytest.raises(ConfigError, match="not a classifier"):
        Dispatcher.from_registry(models, classifier="srn_zone1")
    m = dict(models)
    del m["srn_zone3"]
    with pytest.raises(ConfigError, match="tight_turn.*srn_zone3"):
        Dispatcher.from_registry(m)


def test_single_servant_pilotnet(models):
    p = SingleServant(randomize_head(build_model("pilotnet")), throttle=0.5)
    frames = np.random.default_rng(1).integers(0, 256, (5, 6, 94, 168), dtype=np.uint8)
    live = [p.step(f).steering for f in frames]
    np.testing.assert_allclose(live, p.run_lap(frames)["steering"], atol=1e-3)


def test_low_pass_and_fit_smoothing():
    from hmt_core.models.dispatcher import fit_smoothing, low_pass, run_starts

    np.testing.assert_allclose(low_pass([10, 0, 0, 8], 0.5), [10, 5, 2.5, 5.25])
    np.testing.assert_allclose(low_pass([10, 0, 0, 8], 0.5, starts=[0, 0, 1, 0]), [10, 5, 0, 4])
    np.testing.assert_allclose(low_pass([10, 0, 4], [0.0, 0.5, 0.0]), [10, 5, 4])  # per-frame values
    np.testing.assert_array_equal(low_pass([3, 4], 0.0), [3, 4])
    assert list(run_starts([3, 4, 5, 9, 10, 20])) == [True, False, False, True, False, True]
    rng = np.random.default_rng(0)
    target = [30 * np.sin(np.linspace(0, 3, 200)) for _ in range(3)]
    noisy = [t + rng.normal(0, 6, len(t)) for t in target]  # white noise on a slow curve: filtering helps
    best, table = fit_smoothing(noisy, target)
    assert best >= 0.5 and table[best] < 0.3 * table[0.0] and len(table) == 9
    best_exact, table_exact = fit_smoothing(target, target)  # already right: no filter
    assert best_exact == 0.0 and table_exact[0.0] < 1e-9


def test_smoothing_same_in_step_and_batched_and_carries_across_switches(models):
    from hmt_core.models.dispatcher import low_pass, run_starts

    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (len(SEQ), *SHAPE), dtype=np.uint8)
    tasks = get_tasks()
    values = {t.servant: s for t, s in zip(tasks, (0.5, 0.0, 0.3, 0.7, 0.2))}
    try:
        for name, s in values.items():
            models[name].smoothing = s
        d = Dispatcher.from_registry(models, decide=Schedule(SEQ))
        live = [d.step(f) for f in frames]
        d.decide = Schedule(SEQ)
        lap = d.run_lap(frames, chunk=16)
        np.testing.assert_allclose([x.steering for x in live], lap["steering"], atol=1e-3)
        np.testing.assert_allclose([x.extra["raw"] for x in live], lap["raw_steering"], atol=1e-3)
        per_frame = [values[tasks[i].servant] for i in SEQ]
        np.testing.assert_allclose(lap["steering"], low_pass(lap["raw_steering"], per_frame), atol=1e-4)
        assert np.abs(lap["steering"] - lap["raw_steering"]).max() > 1e-3
        # one servant over chosen rows: each contiguous run restarts the filter
        rows = np.array([0, 1, 2, 3, 10, 11, 12, 30])
        raw = d.servant_lap(4, frames, rows=rows, smooth=False)
        np.testing.assert_allclose(d.servant_lap(4, frames, rows=rows), low_pass(raw, 0.7, run_starts(rows)), atol=1e-5)
        d.reset()
        assert d.steering is None
        first = d.step(frames[5])  # after a reset the filter starts from the servant's own output
        assert first.steering == pytest.approx(first.extra["raw"])
    finally:
        for name in values:
            models[name].smoothing = 0.0


def test_handover_shares_the_first_frames_after_a_switch_same_in_step_and_batched(models):
    from hmt_core.models.dispatcher import handover_servants

    tasks = get_tasks()
    ids = np.array([tasks[i].id for i in SEQ])
    out = handover_servants(ids, 4)
    # SEQ switches at frames 8, 20, 40, ...: the outgoing task for 4 frames from each switch on
    assert list(out[:8]) == [-1] * 8 and list(out[8:12]) == [ids[0]] * 4 and out[12] == -1
    assert list(out[20:24]) == [ids[8]] * 4 and out[24] == -1
    # frames 55-57 are a 3-frame run: its handover from task 3 is cut by the switch at 58, which starts
    # a new one from the task that was steering (the 3-frame run's)
    assert list(out[55:58]) == [ids[54]] * 3 and list(out[58:62]) == [ids[55]] * 4
    assert list(out[62:66]) == [ids[58]] * 4 and list(out[66:]) == [-1] * 4
    assert (handover_servants(ids, 0) == -1).all()
    rng = np.random.default_rng(4)
    frames = rng.integers(0, 256, (len(SEQ), *SHAPE), dtype=np.uint8)
    values = {t.servant: s for t, s in zip(tasks, (0.5, 0.0, 0.3, 0.7, 0.2))}
    try:
        for name, s in values.items():
            models[name].smoothing = s
        plain = Dispatcher.from_registry(models, decide=Schedule(SEQ)).run_lap(frames, chunk=16)
        for eager in (False, True):
            d = Dispatcher.from_registry(models, decide=Schedule(SEQ), handover=4, eager=eager)
            live = [d.step(f) for f in frames]
            d.decide = Schedule(SEQ)
            lap = d.run_lap(frames, chunk=16)
            np.testing.assert_allclose([x.steering for x in live], lap["steering"], atol=1e-3)
            np.testing.assert_allclose([x.extra["raw"] for x in live], lap["raw_steering"], atol=1e-3)
        shared = np.flatnonzero(out >= 0)
        own = np.flatnonzero(out < 0)
        np.testing.assert_allclose(lap["raw_steering"][own], plain["raw_steering"][own], atol=1e-5)
        for i in shared:  # the mean of the two servants, each on its own window
            both = [d.servant_lap(int(t), frames, rows=[i], smooth=False)[0] for t in (ids[i], out[i])]
            assert lap["raw_steering"][i] == pytest.approx(np.mean(both), abs=1e-4)
        assert np.abs(lap["raw_steering"][shared] - plain["raw_steering"][shared]).max() > 1e-3
        per_frame = [np.mean([values[tasks.by_id(int(t)).servant] for t in ((ids[i], out[i]) if out[i] >= 0 else (ids[i],))])
                     for i in range(len(SEQ))]
        from hmt_core.models.dispatcher import low_pass

        np.testing.assert_allclose(lap["steering"], low_pass(lap["raw_steering"], per_frame), atol=1e-4)
    finally:
        for name in values:
            models[name].smoothing = 0.0
    with pytest.raises(ConfigError, match="handover must be a number of frames >= 0"):
        Dispatcher.from_registry(models, handover=-1)


def test_fit_handover_scores_each_value_as_run_lap_steers_it(models):
    """``handover=auto``'s fit: each candidate's MSE is that of `run_lap` with that handover; the
    lowest wins, ties go to the smaller value."""
    rng = np.random.default_rng(7)
    frames = rng.integers(0, 256, (len(SEQ), *SHAPE), dtype=np.uint8)
    values = {t.servant: s for t, s in zip(get_tasks(), (0.5, 0.0, 0.3, 0.7, 0.2))}
    try:
        for name, s in values.items():
            models[name].smoothing = s
        runs = {w: Dispatcher.from_registry(models, decide=Schedule(SEQ), handover=w).run_lap(frames, chunk=16)["steering"]
                for w in (0, 2, 4, 8)}
        for target in (0, 4):  # a ground truth that one handover steers exactly
            gt = runs[target].copy()
            d = Dispatcher.from_registry(models, decide=Schedule(SEQ))
            best, mse = d.fit_handover([(frames, gt), (frames, gt)], grid=(0, 2, 4, 8), chunk=16)
            assert best == target and mse[target] == pytest.approx(0.0, abs=1e-6)
            for w, y in runs.items():
                assert mse[w] == pytest.approx(float(np.mean((y - gt) ** 2)), rel=1e-4, abs=1e-6)
            assert d.handover == 0  # the fit does not set it; evaluate does
        # one task all lap: no switch, so every handover steers the same, and the smallest wins
        best, mse = Dispatcher.from_registry(models, decide=lambda p: 2).fit_handover(
            [(frames, rng.normal(0, 30, len(SEQ)))], grid=(8, 3, 2), chunk=16)
        assert best == 2 and sorted(mse) == [2, 3, 8] and len({round(v, 6) for v in mse.values()}) == 1
    finally:
        for name in values:
            models[name].smoothing = 0.0
    with pytest.raises(ConfigError, match="no validation frames"):
        Dispatcher.from_registry(models).fit_handover([])


def test_handover_value_refuses_what_is_not_a_number_of_frames():
    from hmt_core.config.schema import handover_value

    assert handover_value(None) == 0 and handover_value(6) == 6 and handover_value("4") == 4
    assert handover_value("auto", allow_auto=True) == "auto" and handover_value(" AUTO ", allow_auto=True) == "auto"
    with pytest.raises(ConfigError, match="fitted on validation laps by evaluate"):
        handover_value("auto")
    for bad in (-1, "x", 2.5, [3]):
        with pytest.raises(ConfigError, match="handover must be a number of frames >= 0"):
            handover_value(bad, allow_auto=True)


def _reference_steps(models, frames, seq, eager, handover):
    """What `Dispatcher.step` computed before its live path was trimmed (issue 26), written out with the
    plain module calls (the MCN's forward, each servant's default `encode` on the same batches of
    frames, its `decode` on the stacked window): [(task id, probs, steering, raw)] per frame."""
    tasks = get_tasks()
    cls, servants = models["mcn"], {t.id: models[t.servant] for t in tasks}
    xs = [torch.as_tensor(np.ascontiguousarray(f)) for f in frames]
    caches = {tid: {} for tid in servants}
    out, steering, current, outgoing, switched = [], None, None, None, 0

    def window(tid, t):
        s = servants[tid]
        idx = [max(i, 0) for i in range(t - s.history + 1, t + 1)]
        feats = {k: torch.stack([caches[tid][i][k] for i in idx])[None] for k in s.handoff}
        return float(s.decode(feats)[0].clamp(-100.0, 100.0))

    with torch.no_grad():
        for t, x in enumerate(xs):
            probs = torch.softmax(cls(x[None, None]), dim=1)[0].numpy()
            task = tasks[seq[t]]
            if current is not None and task.id != current:
                outgoing, switched = current, t
            current = task.id
            sharing = outgoing is not None and t - switched < handover
            for tid in (servants if eager else (task.id, outgoing) if sharing else (task.id,)):
                s = servants[tid]
                todo = sorted({max(i, 0) for i in range(t - s.history + 1, t + 1)} - set(caches[tid]))
                if todo:
                    feats = s.encode(torch.stack([xs[i] for i in todo]))
                    for j, i in enumerate(todo):
                        caches[tid][i] = {k: v[j] for k, v in feats.items()}
            raw, sm = window(task.id, t), servants[task.id].smoothing
            if sharing:
                raw = 0.5 * (raw + window(outgoing, t))
                sm = 0.5 * (sm + servants[outgoing].smoothing)
            steering = raw if steering is None else (1.0 - sm) * raw + sm * steering
            out.append((task.id, probs, steering, raw))
    return out


@pytest.mark.parametrize("eager,handover", [(False, 4), (True, 0)])
def test_step_is_bit_for_bit_the_plain_module_calls(models, eager, handover):
    """The live path's trimmings (inference mode, direct layer calls, in-place ReLU, one normalization
    per frame shared by the MCN and the servants) change no number: task, probabilities, steering and
    raw output are exactly those of the plain module calls, across task switches into every servant,
    with smoothing and handover; the tasks are exactly `run_lap`'s."""
    rng = np.random.default_rng(11)
    frames = rng.integers(0, 256, (len(SEQ), *SHAPE), dtype=np.uint8)
    values = {t.servant: s for t, s in zip(get_tasks(), (0.5, 0.0, 0.3, 0.7, 0.2))}
    try:
        for name, s in values.items():
            models[name].smoothing = s
        ref = _reference_steps(models, frames, SEQ, eager, handover)
        d = Dispatcher.from_registry(models, decide=Schedule(SEQ), eager=eager, handover=handover)
        live = [d.step(f) for f in frames]
        assert [x.task_id for x in live] == [r[0] for r in ref]
        assert np.array_equal(np.stack([x.probs for x in live]), np.stack([r[1] for r in ref]))
        assert [x.steering for x in live] == [r[2] for r in ref]
        assert [x.extra["raw"] for x in live] == [r[3] for r in ref]
        d.decide = Schedule(SEQ)
        assert np.array_equal([x.task_id for x in live], d.run_lap(frames, chunk=16)["task_id"])
    finally:
        for name in values:
            models[name].smoothing = 0.0


def test_live_encode_equals_plain_encode_and_shares_the_normalization(models):
    x = torch.as_tensor(np.random.default_rng(12).integers(0, 256, (3, *SHAPE), dtype=np.uint8))
    shared: dict = {}
    with torch.inference_mode():
        for m in models.values():
            plain, live = m.encode(x), m.encode(x, shared=shared, live=True)
            assert sorted(live) == sorted(plain) and all(torch.equal(live[k], plain[k]) for k in plain)
            idx = torch.arange(m.history) % len(x)  # a window of the batch's frames over and over
            window = {k: v[idx][None] for k, v in plain.items()}
            assert torch.equal(m.decode(window, live=True), m.decode(window))
    assert list(shared) == [("normalize", -1.0, 1.0 / 127.5)]  # computed once for all six models


def test_set_smoothing_takes_one_number_or_a_value_per_servant():
    from omegaconf import OmegaConf

    from hmt_core.models.dispatcher import set_smoothing

    ms = {n: build_model(n) for n in ("mcn", "srn_zone1", "srn_zone5", "pilotnet")}
    own = {n: m.smoothing for n, m in ms.items()}
    set_smoothing(ms, None)
    assert {n: m.smoothing for n, m in ms.items()} == own
    set_smoothing(ms, 0.3)
    assert [ms[n].smoothing for n in ("srn_zone1", "srn_zone5", "pilotnet")] == [0.3] * 3
    # a mapping, as Hydra gives it (smoothing={srn_zone5: 0.2, pilotnet: 0}): those servants, the others kept
    set_smoothing(ms, OmegaConf.create({"srn_zone5": 0.2, "pilotnet": 0}))
    assert (ms["srn_zone1"].smoothing, ms["srn_zone5"].smoothing, ms["pilotnet"].smoothing) == (0.3, 0.2, 0.0)
    with pytest.raises(ConfigError, match=r"smoothing: no servant 'mcn' among the models \(servants: pilotnet, srn_zone1"):
        set_smoothing(ms, {"mcn": 0.1})
    with pytest.raises(ConfigError, match=r"smoothing.srn_zone1 must be a number in \[0, 1\), got 1.5"):
        set_smoothing(ms, {"srn_zone1": 1.5})


def test_task_filter_keeps_a_task_through_a_lone_frame_and_follows_a_lasting_change():
    """The filter's arithmetic: off (0) it passes the MCN's probabilities through; at stay 0.9 a single frame
    that favours another task does not switch, three in a row do; the lap path is the live step frame by frame."""
    a, b = [0.7, 0.2, 0.1], [0.25, 0.65, 0.1]
    probs = np.array([a] * 5 + [b] + [a] * 5 + [b] * 6, dtype=np.float32)
    np.testing.assert_array_equal(task_belief(probs, 0.0), probs)
    np.testing.assert_array_equal(filter_step(None, probs[0], 0.0), probs[0])
    plain = task_belief(probs, 0.0).argmax(1)
    kept = task_belief(probs, 0.9).argmax(1)
    assert plain[5] == 1 and kept[5] == 0  # the lone frame: switched without the filter, kept with it
    assert (kept[11:13] == 0).all() and (kept[14:] == 1).all()  # the lasting change wins after a few frames
    live, b_ = [], None
    for p in probs:
        b_ = filter_step(b_, p, 0.9)
        live.append(b_)
    np.testing.assert_array_equal(np.stack(live), task_belief(probs, 0.9))
    np.testing.assert_allclose(task_belief(probs, 0.9).sum(1), 1.0, rtol=1e-6)


def test_task_filter_same_in_step_and_batched_and_fewer_switches(models):
    """``task_filter``: the live step and `run_lap` choose the same task at every frame from the same filtered
    probabilities; on frames whose MCN choice jumps about, the filter switches less often."""
    rng = np.random.default_rng(5)
    frames = rng.integers(0, 256, (60, *SHAPE), dtype=np.uint8)
    plain = Dispatcher.from_registry(models).run_lap(frames, chunk=16)
    d = Dispatcher.from_registry(models, task_filter=0.95)
    live = [d.step(f) for f in frames]
    lap = d.run_lap(frames, chunk=16)
    assert [x.task_id for x in live] == list(lap["task_id"])
    np.testing.assert_allclose([x.steering for x in live], lap["steering"], atol=1e-3)
    np.testing.assert_allclose(np.stack([x.probs for x in live]), task_belief(lap["probs"], 0.95), atol=1e-5)
    switches = {k: int(np.sum(np.diff(r["task_id"]) != 0)) for k, r in (("plain", plain), ("filtered", lap))}
    assert switches["plain"] >= 3 and switches["filtered"] < switches["plain"], switches
    d.reset()  # a new run starts from the uniform prior again
    assert d.step(frames[0]).task_id == live[0].task_id and d.belief is not None


def test_fit_task_filter_chooses_on_the_labels_it_is_given(models):
    """``task_filter=auto``'s fit: each candidate scores the share of labelled frames (-1: no task) its
    choices name; labels that the unfiltered MCN names give 0 (ties go to the smaller value), labels that
    a filter of 0.95 names give a filter."""
    rng = np.random.default_rng(6)
    frames = rng.integers(0, 256, (60, *SHAPE), dtype=np.uint8)
    d = Dispatcher.from_registry(models)
    probs = d.classify_lap(frames, chunk=16)
    raw, filt = d.decisions(probs, 0.0), d.decisions(probs, 0.95)
    assert (raw != filt).any()
    best, acc = d.fit_task_filter([(frames, raw)], chunk=16)
    assert best == 0.0 and acc[0.0] == 1.0 and set(acc) == set(TASK_FILTER_GRID)
    labels = filt.copy()
    labels[:5] = -1  # unlabelled frames count for no candidate
    best, acc = d.fit_task_filter([(frames, labels)], chunk=16)
    assert acc[0.95] == 1.0 and acc[best] == 1.0 and best > 0 and acc[0.0] < 1.0
    assert d.task_filter == 0.0  # the fit does not set it; evaluate does
    with pytest.raises(ConfigError, match="no labelled validation frames"):
        d.fit_task_filter([(frames, np.full(len(frames), -1))], chunk=16)


def test_task_filter_value_refuses_what_is_not_a_stay_probability(models):
    assert task_filter_value(None) == 0.0 and task_filter_value(0.97) == 0.97 and task_filter_value("0.5") == 0.5
    assert task_filter_value("auto", allow_auto=True) == "auto"
    for bad in (1.0, -0.1, "often", True):
        with pytest.raises(ConfigError, match=r"task_filter must be a probability in \[0, 1\)"):
            task_filter_value(bad)
    with pytest.raises(ConfigError, match="task_filter=auto is fitted on validation laps by evaluate"):
        task_filter_value("auto")
    with pytest.raises(ConfigError, match="task_filter must be"):
        Dispatcher.from_registry(models, task_filter=2)

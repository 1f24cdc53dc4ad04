"""The hierarchical model at drive time: the MCN picks the task, only that task's servant steers.

`Dispatcher(classifier, servants, tasks)` composes one classifier and one servant per registered task
(which servant serves which task is the task registry's `servant` field, not a zone number here).

Two paths that give the same steering on the same lap (tests/test_dispatcher.py):
- `step(frame)`, live: one frame in, one `Decision` out. Each servant's per-frame features
  (`encode`) are computed at most once per frame and cached for as long as its window needs them;
  frames are kept raw until then, so when the MCN switches task the new servant encodes only the
  frames of its window it has not seen yet, never the whole window again. With ``eager=True`` every
  servant encodes every new frame at once instead: more work per frame, but a constant latency with
  no catch-up spike at a task switch (what the car wants; see conf/deploy/car.yaml); with ``fuse=True``
  the first layers the models share then run in one call (models/fuse.py) and each servant's rnns take
  one batched cell step per frame instead of folding the window again (models/folds.py). Between the two,
  ``warm=p``: the steering servant and every servant whose task the MCN gives a probability of at
  least p encode the new frame, so that a servant is usually warm before the MCN switches to it
  (a switch rarely comes without its task's probability rising first) while the servants of
  implausible tasks cost nothing; a switch to a cold servant catches up as in the lazy path. Every
  path gives the same steering: the cache only decides when a frame is encoded, never what.
- `run_lap(frames)`, batched: a whole lap (N, 6, 94, 168) at once: the MCN on every frame, each servant
  that is chosen somewhere encodes the lap once and decodes all windows in one call.
At a lap's (or run's) start, a window reaching before the first frame repeats the first frame, as
the datasets do in training.

Steering is low-passed on its way out: ``steering_t = (1 - s) * servant_output_t + s * steering_(t-1)``
with ``s`` the `smoothing` of the servant that steers at frame t (a model config key, 0 = none;
``trainer.smoothing=auto`` fits it on the validation laps, see `fit_smoothing`). The filter's state is
the steering command itself, so it carries across a task switch. The paper's car did the same by
accident of timing (inference ran faster than the steering update cycle); here it is explicit, per
servant, and the same in `step`, `run_lap` and closed loop.

``handover=w`` (0, the paper's, by default): for the w frames from a task switch on, the steering is
the mean of the outgoing and the incoming servant's outputs (and the low-pass uses the mean of their
`smoothing`), so that the servant that drove the last frames shares the first frames of the next
zone, where each servant has seen the fewest examples; a second switch within them starts a new
handover from the servant that was steering. The same in `step`, `run_lap` and closed loop.
`fit_handover` scores each value of a grid on validation laps (``handover=auto`` in evaluate, which
saves the fit beside the checkpoints: `hmt_core.models.checkpoint.save_handover_fit`).

``task_filter=s`` (0, the paper's per-frame choice, by default): the MCN's probabilities are filtered over
time before the decision, as a hidden Markov model in which the driving task stays from one frame to the
next with probability s and otherwise changes to any other task alike: ``belief_t ~ probs_t * (T' belief_(t-1))``
(`task_belief`). A task then changes only when the frames' evidence outweighs the road's persistence, which
removes the one- and two-frame misroutings an MCN makes where two tasks look alike (a swerve and the first
arcs of a chicane). `fit_task_filter` chooses s on validation laps (``task_filter=auto`` in evaluate, saved
beside the checkpoints: `hmt_core.models.checkpoint.save_fit`). The same in `step`, `run_lap` and closed loop.

A `decide` hook (probabilities -> class index) is where the paper's decision engine, weighing the MCN's
option set against a queue of user intents (its Figure 2), plugs in; the default is argmax. With a task
filter it is given the filtered probabilities.
"""
from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Mapping

import numpy as np
import torch

from hmt_core.config.schema import handover_value, smoothing_value, task_filter_value, warm_value
from hmt_core.errors import ConfigError
from hmt_core.interfaces import Decision, Pilot, filter_step, live_servants, task_belief
from hmt_core.tasks import DrivingTask, TaskRegistry, get_tasks

from .builder import GraphModel
from .folds import StaggeredFolds
from .fuse import FusedStem



def low_pass(pred, smoothing, starts=None) -> np.ndarray:
    """The steering filter: ``y_t = (1 - s_t) * pred_t + s_t * y_(t-1)``, restarting (``y_t = pred_t``) at
    index 0 and wherever `starts` is True. `smoothing`: one number or one per frame, each in [0, 1)."""
    pred = np.asarray(pred, dtype=np.float32)
    s = np.broadcast_to(np.asarray(smoothing, dtype=np.float32), pred.shape)
    if len(pred) == 0 or not s.any():
        return pred.copy()
    y = np.empty_like(pred)
    restart = np.zeros(len(pred), dtype=bool) if starts is None else np.asarray(starts, dtype=bool)
    prev = 0.0
    for i in range(len(pred)):
        prev = float(pred[i]) if i == 0 or restart[i] else float((1.0 - s[i]) * pred[i] + s[i] * prev)
        y[i] = prev
    return y


def set_smoothing(models: dict, value) -> None:
    """Override the steering low-pass of the servants among `models` (a drive or evaluate option): None
    leaves each checkpoint's own value; a number sets every servant's (0 turns the filter off); a mapping
    {model name: number} sets those servants' and leaves the others' (``smoothing={srn_zone5: 0.2}``)."""
    if value is None:
        return
    if isinstance(value, Mapping):
        servants = sorted(n for n, m in models.items() if m.role == "servant")
        for name, v in value.items():
            if str(name) not in servants:
                raise ConfigError(f"smoothing: no servant {name!r} among the models (servants: {', '.join(servants)})")
            models[str(name)].smoothing = smoothing_value(v, f"smoothing.{name}")
        return
    v = smoothing_value(value, "smoothing (null keeps the checkpoints')")
    for m in models.values():
        if m.role == "servant":
            m.smoothing = v


def run_starts(rows) -> np.ndarray:
    """True where a sorted array of frame indices starts a new contiguous run."""
    rows = np.asarray(rows)
    return np.concatenate([[True], np.diff(rows) != 1]) if len(rows) else np.zeros(0, dtype=bool)


def fit_smoothing(pred: list[np.ndarray], target: list[np.ndarray],
                  grid=tuple(np.round(np.arange(0.0, 0.85, 0.1), 2))) -> tuple[float, dict[float, float]]:
    """(the smoothing in `grid` with the lowest MSE, {smoothing: MSE}) for a servant's raw outputs on
    contiguous runs of frames (`pred[i]`, one run each) against the ground-truth steering; ties go to
    the smaller value, so no gain means no smoothing."""
    t = np.concatenate(target) if target else np.zeros(0)
    mse = {float(g): float(np.mean((np.concatenate([low_pass(p, g) for p in pred]) - t) ** 2)) if len(t) else 0.0
           for g in grid}
    best = min(mse, key=lambda g: (round(mse[g], 6), g))
    return best, mse


@torch.no_grad()
def servant_outputs(servant, frames, rows, device="cpu", chunk: int = 256) -> np.ndarray:
    """A servant's raw steering (clamped, not low-passed) at the sorted frame indices `rows` of a lap
    (`frames`: (N, 6, H, W), an array or an h5py dataset), each from its own window; only the frames
    those windows reach are encoded."""
    n, rows = len(frames), np.asarray(rows, dtype=np.int64)
    if len(rows) == 0:
        return np.zeros(0, dtype=np.float32)
    need = np.zeros(n, dtype=bool)
    for r in rows:  # each selected frame's window [r - h + 1, r] (clamped at the lap's start)
        need[max(0, r - servant.history + 1): r + 1] = True
    need_idx = np.flatnonzero(need)
    parts = [servant.encode(torch.as_tensor(np.asarray(frames[need_idx[a:a + chunk]]), device=device))
             for a in range(0, len(need_idx), chunk)]  # (increasing indices: h5py datasets work too)
    feats = {}
    for k in servant.handoff:
        enc = torch.cat([p[k] for p in parts])
        full = enc.new_zeros((n, *enc.shape[1:]))
        full[torch.as_tensor(need_idx)] = enc
        feats[k] = full
    return servant.decode_windows(feats, rows=torch.as_tensor(rows)).clamp(-100.0, 100.0).cpu().numpy()


HANDOVER_GRID = (0, 2, 4, 6, 8, 10, 12, 15, 20)  # the frames ``handover=auto`` chooses from
TASK_FILTER_GRID = (0.0, 0.5, 0.8, 0.9, 0.95, 0.97, 0.98, 0.99, 0.995)  # the stay probabilities ``task_filter=auto`` tries


def handover_servants(task_ids: np.ndarray, frames: int) -> np.ndarray:
    """For each frame, the task whose servant shares the steering in a handover (`Dispatcher`'s
    ``handover``): the task that was steering before the latest switch, for `frames` frames from the
    switch on; -1 elsewhere."""
    out = np.full(len(task_ids), -1, dtype=np.int64)
    current, outgoing, switched = None, None, 0
    for i, tid in enumerate(task_ids):
        if current is not None and tid != current:
            outgoing, switched = current, i
        current = tid
        if outgoing is not None and i - switched < frames:
            out[i] = outgoing
    return out


class _ServantState:
    """A servant's per-frame features for live stepping, in a ring of `history` slots: frame i's
    features {handoff name: tensor} sit in slot i % history until frame i + history takes the slot,
    when no window needs frame i any more (a window before the lap's first frame repeats frame 0,
    which keeps slot 0 until frame `history`). Storing a frame is one copy per handoff tensor, and a
    window is one `index_select` of each: no per-frame dicts, no stacking of `history` tensors."""

    def __init__(self, model: GraphModel):
        self.h = int(model.history)
        self.held = [-1] * self.h  # the frame index in each slot (-1: none yet)
        self.last = -1  # the step whose whole window was stored last (`todo`); -1: none yet
        self.buf: dict[str, torch.Tensor] | None = None
        self._phase: dict[int, torch.Tensor] = {}  # t % h -> the slots of a full window at t, oldest first

    def __contains__(self, i: int) -> bool:
        return self.held[i % self.h] == i

    def todo(self, t: int) -> list[int]:
        """The frames of the window at step t (t - history + 1 .. t, from 0) not stored yet. The dispatcher
        stores every missing frame of a window at once (`Dispatcher._update_cache`), so what is held is the
        window of the last step stored (`last`): what is missing is the frames after it, as far back as
        the window reaches."""
        return list(range(max(self.last + 1, t - self.h + 1, 0), t + 1))

    def store(self, frames: list[int], feats: dict[str, torch.Tensor]) -> None:
        """Keep the features of `frames` (row j of each tensor of `feats` is frame frames[j]'s)."""
        if self.buf is None:
            self.buf = {k: v.new_empty((self.h, *v.shape[1:])) for k, v in feats.items()}
        slots = [i % self.h for i in frames]
        if len(frames) == 1:
            for k, v in feats.items():
                self.buf[k][slots[0]].copy_(v[0])
        else:
            idx = torch.as_tensor(slots, device=next(iter(feats.values())).device)
            for k, v in feats.items():
                self.buf[k].index_copy_(0, idx, v)
        for i, slot in zip(frames, slots, strict=True):
            self.held[slot] = i
        self.last = max(self.last, frames[-1])

    def window(self, t: int) -> dict[str, torch.Tensor]:
        """{handoff name: (1, history, ...)}: frames t - history + 1 .. t, oldest first, frame 0 repeated
        before the lap's start."""
        h = self.h
        if t >= h - 1:
            idx = self._phase.get(t % h)
            if idx is None:
                idx = self._phase[t % h] = torch.tensor([i % h for i in range(t - h + 1, t + 1)])
        else:
            idx = torch.tensor([max(i, 0) for i in range(t - h + 1, t + 1)])
        return {k: v.index_select(0, idx.to(v.device))[None] for k, v in self.buf.items()}


class Dispatcher(Pilot):
    def __init__(self, classifier: GraphModel, servants: dict[int, GraphModel], tasks: TaskRegistry,
                 device: str = "cpu", decide: Callable[[np.ndarray], int] | None = None, eager: bool = False,
                 handover: int = 0, warm: float | None = None, fuse: bool = False, task_filter: float = 0.0):
        if classifier.role != "classifier":
            raise ConfigError(f"model {classifier.name!r} is a {classifier.role}, not a classifier")
        if classifier.n_tasks != len(tasks):
            raise ConfigError(f"classifier {classifier.name!r} has {classifier.n_tasks} outputs but "
                              f"{len(tasks)} driving tasks are registered ({[t.name for t in tasks]})")
        missing = [t.name for t in tasks if t.id not in servants]
        if missing:
            raise ConfigError(f"no servant for driving task(s) {missing}")
        for tid, s in servants.items():
            if s.role != "servant":
                raise ConfigError(f"model {s.name!r} serving task {tid} is a {s.role}, not a servant")
        self.device = torch.device(device)
        self.classifier = classifier.to(self.device).eval()
        self.servants = {tid: s.to(self.device).eval() for tid, s in servants.items()}
        self.tasks = tasks
        self.decide = decide or (lambda p: int(np.argmax(p)))
        self.eager = eager
        self.warm = warm_value(warm)
        self.handover = handover_value(handover)
        self.task_filter = task_filter_value(task_filter)
        self.max_history = max(s.history for s in self.servants.values())
        # fuse: the live step runs the first layers that models share (same kernels and strides) in one call
        # for all the models that encode a frame (models/fuse.py); the same steering to within float rounding
        unique = list({id(m): m for m in [self.classifier, *self.servants.values()]}.values())
        self.stem = FusedStem(unique) if fuse else None
        # ... and, eager, each servant's rnns take one batched cell step per frame instead of folding the
        # window again at every step (models/folds.py): the same steering to within float rounding
        self.folds = StaggeredFolds(list(self.servants.values())) if fuse and eager else None
        self.reset()

    @classmethod
    def from_registry(cls, models: dict[str, GraphModel], classifier: str = "mcn", tasks: TaskRegistry | None = None,
                      **kw) -> Dispatcher:
        """Compose from models by config name: the classifier, and each task's `servant` model."""

        tasks = tasks or get_tasks()
        if classifier not in models:
            raise ConfigError(f"no model {classifier!r} among {sorted(models)}")
        servants = {}
        for t in tasks:
            if t.servant not in models:
                raise ConfigError(f"driving task {t.name!r} is served by {t.servant!r}, which is not among {sorted(models)}")
            servants[t.id] = models[t.servant]
        return cls(models[classifier], servants, tasks, **kw)

    # --- live path -----------------------------------------------------------------------------
    def reset(self) -> None:
        self.t = -1
        self.first: torch.Tensor | None = None
        self.raw: OrderedDict[int, torch.Tensor] = OrderedDict()
        self.states = {tid: _ServantState(s) for tid, s in self.servants.items()}
        self._state_of = {id(self.servants[tid]): st for tid, st in self.states.items()}
        if self.folds is not None:
            self.folds.reset()
        self.steering: float | None = None  # the last steering command (the low-pass's state)
        self.belief: np.ndarray | None = None  # the task filter's state (its belief over the tasks)
        self.current: int | None = None  # the task steering, the one it took over from, and when
        self.outgoing: int | None = None
        self.switched = 0

    def _frame(self, i: int) -> torch.Tensor:
        return self.first if i <= 0 else self.raw[i]

    @torch.inference_mode()
    def step(self, frame: np.ndarray, **telemetry) -> Decision:
        """One live frame -> one `Decision`. The same numbers as the plain module calls, bit for bit
        (tests/test_dispatcher.py), without their overhead: no autograd (inference mode), each layer's
        forward called directly (`GraphModel.encode(live=True)`), and the frame's input normalization
        computed once per batch of frames for the MCN and every servant that encodes that batch."""
        x = torch.as_tensor(np.ascontiguousarray(frame), device=self.device)
        self.t += 1
        t = self.t
        if t == 0:
            self.first = x
        self.raw[t] = x
        while next(iter(self.raw)) <= t - self.max_history:  # keep the longest window's frames only
            self.raw.popitem(last=False)
        shared: dict[tuple, dict] = {}  # frame indices -> what the models share on that batch
        fused: dict[int, dict] = {}  # id(model) -> its first layers' outputs on this frame, from the fused stem
        if self.stem is not None and self.eager:  # every model encodes this frame: one stem for all of them
            fused = self.stem(x[None], [self.classifier, *self.servants.values()], shared.setdefault((t,), {}))
        feats = self.classifier.encode(x[None], shared=shared.setdefault((t,), {}), live=True,
                                       given=fused.get(id(self.classifier)))
        logits = self.classifier.decode({k: v[:, None] for k, v in feats.items()}, live=True)
        probs = self.classifier.probabilities(logits)[0].cpu().numpy()
        if self.task_filter:
            probs = self.belief = filter_step(self.belief, probs, self.task_filter)
        task = self.tasks[self.decide(probs)]
        if self.current is not None and task.id != self.current:
            self.outgoing, self.switched = self.current, t
        self.current = task.id
        sharing = self.outgoing is not None and t - self.switched < self.handover
        encoded = 0
        live = live_servants(self.servants, self.tasks.ids, probs, task.id, self.outgoing if sharing else None,
                             self.eager, self.warm)
        if self.stem is not None and not self.eager:  # the servants that encode only this frame share a stem
            fresh = [self.servants[tid] for tid in live if self._todo(tid, t) == [t]]
            fused = self.stem(x[None], fresh, shared.setdefault((t,), {})) if len(fresh) > 1 else {}
        for tid in live:
            encoded += self._update_cache(tid, t, shared, fused)
        if self.folds is not None:  # eager: every servant stored frame t
            self.folds.advance(t, self._state_of)
        raw, sm = self._decode(task.id, t), self.servants[task.id].smoothing
        if sharing:  # the handover: the outgoing servant's output and low-pass averaged in
            raw = 0.5 * (raw + self._decode(self.outgoing, t))
            sm = 0.5 * (sm + self.servants[self.outgoing].smoothing)
        steering = raw if self.steering is None else (1.0 - sm) * raw + sm * self.steering
        self.steering = steering
        return Decision(task.id, task.name, probs, steering, float(task.throttle), {"encoded": encoded, "raw": raw})

    def _decode(self, tid: int, t: int) -> float:
        """Servant `tid`'s steering at step t from its cached window."""
        servant = self.servants[tid]
        if self.folds is not None and servant in self.folds:  # its rnns' last hidden states, already folded
            return float(servant.decode(self.folds.final(servant, t), live=True)[0].clamp(-100.0, 100.0))
        return float(servant.decode(self.states[tid].window(t), live=True)[0].clamp(-100.0, 100.0))

    def _todo(self, tid: int, t: int) -> list[int]:
        """The frames of servant `tid`'s window at step t that it has not encoded yet."""
        return self.states[tid].todo(t)

    def _update_cache(self, tid: int, t: int, shared: dict[tuple, dict] | None = None,
                      fused: dict[int, dict] | None = None) -> int:
        """Encode the frames of servant `tid`'s window at step t that it has not encoded yet; forget
        the ones that left the window. Returns how many frames were encoded. `shared`: frame indices
        -> the dict the models encoding that same batch share (`GraphModel.encode`); `fused`: id(model)
        -> its first layers' outputs on frame t alone (the fused stem), used when t is all it encodes."""
        servant, st = self.servants[tid], self.states[tid]
        todo = self._todo(tid, t)
        if todo:
            memo = None if shared is None else shared.setdefault(tuple(todo), {})
            given = (fused or {}).get(id(servant)) if todo == [t] else None
            x = self._frame(t)[None] if todo == [t] else torch.stack([self._frame(i) for i in todo])
            st.store(todo, servant.encode(x, shared=memo, live=True, given=given))
        return len(todo)

    # --- batched path --------------------------------------------------------------------------
    @torch.no_grad()
    def classify_lap(self, frames, chunk: int = 256) -> np.ndarray:
        """MCN probabilities for every frame of a lap: (N, n_tasks)."""
        n = len(frames)
        out = [self.classifier.probabilities(self.classifier.decode({k: v[:, None] for k, v in self._encode(
            self.classifier, frames, a, min(a + chunk, n)).items()})).cpu().numpy() for a in range(0, n, chunk)]
        return np.concatenate(out) if out else np.zeros((0, len(self.tasks)), dtype=np.float32)

    @torch.no_grad()
    def servant_lap(self, task_id: int, frames, rows=None, chunk: int = 256, smooth: bool = True) -> np.ndarray:
        """What the servant of `task_id` steers at every frame of a lap (or at the sorted frame indices
        `rows`), each from its own window; `smooth`: low-passed with its `smoothing` over each contiguous
        run of `rows` (a run restarts the filter). Only the frames those windows reach are encoded."""
        s = self.servants[int(task_id)]
        rows = np.arange(len(frames)) if rows is None else np.asarray(rows, dtype=np.int64)
        out = servant_outputs(s, frames, rows, self.device, chunk)
        return low_pass(out, s.smoothing, run_starts(rows)) if smooth and s.smoothing else out

    def _encode(self, model, frames, a, b):
        return model.encode(torch.as_tensor(np.asarray(frames[a:b]), device=self.device))

    def run_lap(self, frames, chunk: int = 256) -> dict[str, np.ndarray]:
        """Every frame of a lap in order -> task ids, probabilities, steering (low-passed as `step` does),
        the servants' raw steering, throttle (arrays)."""
        probs = self.classify_lap(frames, chunk)
        task_ids = self.task_ids(probs)
        raw, steering = self.blend(task_ids, lambda tid, rows: self.servant_lap(tid, frames, rows=rows, chunk=chunk,
                                                                                smooth=False), self.handover)
        throttle = np.array([self.tasks.by_id(int(t)).throttle for t in task_ids], dtype=np.float32)
        return {"task_id": task_ids, "probs": probs, "steering": steering, "raw_steering": raw, "throttle": throttle}

    def decisions(self, probs: np.ndarray, stay: float | None = None) -> np.ndarray:
        """The class index `decide` picks at each frame of a lap, in order, from the MCN's probabilities
        (N, n_tasks), after the task filter (`stay`: None: the dispatcher's `task_filter`)."""
        belief = task_belief(probs, self.task_filter if stay is None else stay)
        return np.array([self.decide(p) for p in belief], dtype=np.int64)

    def task_ids(self, probs: np.ndarray) -> np.ndarray:
        """The task id chosen at each frame of a lap from the MCN's probabilities (N, n_tasks) (`decisions`)."""
        return np.asarray(self.tasks.ids, dtype=np.int64)[self.decisions(probs)]

    def blend(self, task_ids: np.ndarray, raw_of: Callable[[int, np.ndarray], np.ndarray],
              handover: int) -> tuple[np.ndarray, np.ndarray]:
        """(raw steering, low-passed steering) of a lap whose frames go to `task_ids`, with a `handover`
        of that many frames at each switch; ``raw_of(task_id, rows)`` gives that task's servant's raw
        output at the sorted frame indices `rows`. `run_lap` and `fit_handover` both steer through it."""
        raw = np.zeros(len(task_ids), dtype=np.float32)
        for tid in np.unique(task_ids):
            sel = np.flatnonzero(task_ids == tid)
            raw[sel] = raw_of(int(tid), sel)
        sm = np.array([self.servants[int(t)].smoothing for t in task_ids], dtype=np.float32)
        outgoing = handover_servants(task_ids, handover)
        for tid in np.unique(outgoing[outgoing >= 0]):
            sel = np.flatnonzero(outgoing == tid)
            raw[sel] = 0.5 * (raw[sel] + raw_of(int(tid), sel))
            sm[sel] = 0.5 * (sm[sel] + self.servants[int(tid)].smoothing)
        return raw, low_pass(raw, sm)

    def fit_handover(self, laps, grid=HANDOVER_GRID, chunk: int = 256) -> tuple[int, dict[int, float]]:
        """(the handover in `grid` with the lowest whole-lap steering MSE, {handover: MSE}) over `laps`,
        pairs (frames (N, 6, H, W), ground-truth steering (N,)), the validation laps (``handover=auto``
        in evaluate). Every servant the MCN picks on a lap runs once on all its frames; each candidate
        then only re-blends. Ties go to the smaller value, so no gain means the paper's hard switch."""
        err = {int(w): 0.0 for w in grid}
        n = 0
        for frames, gt in laps:
            task_ids = self.task_ids(self.classify_lap(frames, chunk))
            full = {int(t): self.servant_lap(int(t), frames, chunk=chunk, smooth=False) for t in np.unique(task_ids)}
            gt = np.asarray(gt, dtype=np.float32)
            for w in err:
                err[w] += float(np.sum((self.blend(task_ids, lambda tid, rows, full=full: full[tid][rows], w)[1] - gt) ** 2))
            n += len(gt)
        if not n:
            raise ConfigError("handover=auto: no validation frames to fit the handover on")
        mse = {w: e / n for w, e in err.items()}
        return min(mse, key=lambda w: (round(mse[w], 6), w)), mse


    def fit_task_filter(self, laps, grid=TASK_FILTER_GRID, chunk: int = 256) -> tuple[float, dict[float, float]]:
        """(the stay probability in `grid` whose decisions name the labelled task on the most frames, {stay:
        accuracy}) over `laps`, pairs (frames (N, 6, H, W), class index per frame, -1 where the zone is no
        task), the validation laps (``task_filter=auto`` in evaluate). The MCN runs once per lap; each
        candidate only re-filters. Ties go to the smaller value, so no gain means no filter."""
        right = {float(s): 0 for s in grid}
        n = 0
        for frames, labels in laps:
            probs = self.classify_lap(frames, chunk)
            labels = np.asarray(labels, dtype=np.int64)
            known = labels >= 0
            for s in right:
                right[s] += int(np.sum(self.decisions(probs, s)[known] == labels[known]))
            n += int(known.sum())
        if not n:
            raise ConfigError("task_filter=auto: no labelled validation frames to fit the task filter on")
        acc = {s: r / n for s, r in right.items()}
        return max(acc, key=lambda s: (round(acc[s], 6), -s)), acc


class SingleServant(Pilot):
    """A servant used alone (PilotNet, the baseline) behind the same Pilot interface."""

    def __init__(self, servant: GraphModel, throttle: float = 0.5, device: str = "cpu"):
        task = DrivingTask(id=1, name=servant.name, throttle=throttle, color="black", servant=servant.name)
        self.inner = _SingleDispatch(servant, TaskRegistry([task]), device)

    def reset(self):
        self.inner.reset()

    def step(self, frame, **telemetry) -> Decision:
        return self.inner.step(frame)

    def run_lap(self, frames, chunk: int = 256):
        return self.inner.run_lap(frames, chunk)


class _ConstantClassifier(torch.nn.Module):
    role, n_tasks, history, handoff = "classifier", 1, 1, ["input"]

    def encode(self, x, shared=None, live=False, given=None):
        return {"input": x.new_zeros((x.shape[0], 1), dtype=torch.float32)}

    def decode(self, feats, live=False):
        return feats["input"][:, -1]

    def forward(self, x):
        return x.new_zeros((x.shape[0], 1), dtype=torch.float32)

    def probabilities(self, logits):
        return torch.softmax(logits, dim=1)


class _SingleDispatch(Dispatcher):
    def __init__(self, servant, tasks, device):
        Dispatcher.__init__(self, _ConstantClassifier(), {tasks[0].id: servant}, tasks, device=device)

"""The two network roles of the paper and what the dispatcher returns.

- A `Classifier` maps a batch of frames to task logits (one per registered driving task, in the task
  registry's order). The paper's Master Classifier Network (MCN) is one.
- A `Servant` maps a window of frames (the current frame and its `history - 1` predecessors) to a
  steering command in [-100, 100]. The paper's Servant Regression Networks (SRNs) are servants; so is
  PilotNet, used alone as the baseline. A recurrent servant declares `history` > 1 (20, 30, 40 frames).

Both are `torch.nn.Module`s built from YAML by `hmt_core.models.builder`. Inputs are uint8 or float tensors of
shape (B, T, C, H, W) with T = history (1 for a classifier); normalization is a layer of the model.
For live driving a model also exposes `encode(frames)` (the per-frame part, run once per frame) and
`decode(features)` (the part over the window), see `hmt_core.models.builder.GraphModel`.

What both live steps (`hmt_core.models.dispatcher.Dispatcher`, the bundle's `hmt_core.export.runtime.BundlePilot`)
share without torch: which servants encode a frame (`live_servants`) and the task filter of the MCN's
probabilities over time (`filter_step`, `task_belief`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class Classifier:
    """Marker interface of a task classifier. Attributes: `input_shape` (C, H, W), `n_tasks`,
    `history` (1), `head` (``softmax``: the one task, the paper's MCN; ``options``: a sigmoid per task, the
    option set of issue 30). Call: (B, 1, C, H, W) -> logits (B, n_tasks), in the task registry's order;
    `probabilities(logits)` -> what the decision engine weighs."""

    role = "classifier"
    head = "softmax"


class Servant:
    """Marker interface of a steering regressor. Attributes: `input_shape`, `history` (frames of the
    window it needs: the current frame and history - 1 before it), `smoothing` (the steering low-pass
    the dispatcher applies, 0: none). Call: (B, history, C, H, W) -> steering (B,) (not yet clamped; the
    dispatcher clamps to [-100, 100])."""

    role = "servant"
    smoothing = 0.0


@dataclass
class Decision:
    """One step of the hierarchical model: which task, how sure, what to do."""

    task_id: int  # zone id of the chosen task
    task_name: str
    probs: np.ndarray  # MCN probabilities over registered tasks (registry order; `Classifier.probabilities`)
    steering: float  # servant output clamped to [-100, 100], then low-passed (extra["raw"]: before the filter)
    throttle: float  # the chosen task's throttle, in [0, 1]
    extra: dict = field(default_factory=dict)


class Pilot:
    """Anything the drive loop can ask for a command: the dispatcher, PilotNet alone, the expert.

    `step(frame)` takes one network input frame (6, 94, 168) uint8 and returns a `Decision`.
    `reset()` forgets history (start of a new run).
    """

    def step(self, frame: np.ndarray, **telemetry) -> Decision:  # pragma: no cover - interface
        raise NotImplementedError

    def reset(self) -> None:  # pragma: no cover - interface
        pass


def live_servants(servants, task_ids: list[int], probs, task_id: int, outgoing: int | None, eager: bool,
                  warm: float | None) -> list[int]:
    """The task ids whose servant encodes this frame in a live step (`Dispatcher.step`, the bundle
    runtime's `BundlePilot.step`): every one of `servants` when `eager`; else the steering task's, the
    outgoing one's during a handover, and (`warm`) those of every task the MCN gives a probability of at
    least `warm` (`task_ids` in the order of `probs`)."""
    if eager:
        return list(servants)
    ids = [task_id] + ([outgoing] if outgoing is not None else [])
    if warm is not None:
        ids += [tid for tid, p in zip(task_ids, probs) if p >= warm]
    return list(dict.fromkeys(ids))


def filter_step(belief: np.ndarray | None, probs: np.ndarray, stay: float) -> np.ndarray:
    """One frame of the task filter: the belief over tasks after the MCN's probabilities `probs` at this frame,
    from the previous frame's `belief` (None: the lap's first frame, a uniform prior) with the task staying
    with probability `stay` and otherwise moving to any other task alike. ``stay=0`` returns `probs`."""
    p = np.asarray(probs, dtype=np.float64)
    k = len(p)
    if stay <= 0.0 or k < 2:
        return np.asarray(probs, dtype=np.float32)
    prior = np.full(k, 1.0 / k) if belief is None else stay * belief + (1.0 - stay) * (1.0 - belief) / (k - 1)
    b = prior * np.maximum(p, 1e-12)
    return (b / b.sum()).astype(np.float32)


def task_belief(probs: np.ndarray, stay: float) -> np.ndarray:
    """The task filter over a lap's frames in order: (N, n_tasks) MCN probabilities -> (N, n_tasks) beliefs
    (`filter_step` frame by frame, the same numbers as the live step)."""
    probs = np.asarray(probs, dtype=np.float32)
    if stay <= 0.0:
        return probs
    out, b = np.empty_like(probs), None
    for i, p in enumerate(probs):
        b = out[i] = filter_step(b, p, stay)
    return out

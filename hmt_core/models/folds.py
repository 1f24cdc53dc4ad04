"""The eager live step's recurrences, one batched cell step per frame (issue 26, "a faster live step").

A servant's rnn folds the last T frames from a zero state (`ops.WindowRNN`): the window slides, so the
state of one step is no start for the next, and the live step folds T frames again at every step, T
small sequential cell steps of a single sample each. When every frame reaches the servant (the eager
step: every servant encodes every frame), the same numbers come from T folds kept in flight, staggered
by one frame: the fold of the window ending at frame e starts (from zero) at frame e - T + 1, and at each
frame every fold in flight takes that frame's cell step, all T of them in one batched step. The fold
started T frames ago is then complete: it is the window's last hidden state. Per frame that is one cell
step over a batch of T instead of T steps over a batch of one; the multiply-adds are the same.

`StaggeredFolds(models)` holds the folds of the rnns of every servant whose window stage reads only
its rnns' inputs (`GraphModel.projected`); the rnns of one cell and one window length are one group,
a single recurrence whose hidden state is theirs side by side (its hidden weights block-diagonal, each
gate's block of every member in turn), so that all the lean zoo's LSTMs step in one call:

- `advance(t, states)` after the dispatcher stored frame t's features (`states`: id(model) -> its
  `_ServantState`): each group takes frame t's step; when frame t - 1 was not the last one advanced (the
  first frame, or a gap), the group replays the window of frame t from the stored features instead (the
  lap's first frame repeated before it, as everywhere else);
- `final(model, t)`: {rnn layer name: (1, hidden)}, the last hidden states of the windows ending at
  frame t, for ``model.decode`` (which then runs only the layers after the rnns).

The equations are torch's (nn.RNN with ReLU, nn.GRU, nn.LSTM), evaluated in another order than torch's
fused kernels, so the steering agrees to float rounding: tests/test_fuse.py checks the step against
`Dispatcher.run_lap` to the parity tests' tolerance. The dispatcher uses it with ``fuse=True`` in the
eager step (the car's default), where a fused step already agrees to rounding, not bit for bit. As the
fused stem's, the grouped hidden weights are copies taken when the folds are built (by the dispatcher,
from the loaded models).
"""
from __future__ import annotations

import torch

from .builder import GraphModel
from .ops import RNN_GATES, WindowRNN


def foldable(model: GraphModel) -> bool:
    """Whether the window stage of `model` reads nothing but its rnns' projected inputs."""
    keys = {key for key, _ in model.projected.values()}
    return model.role == "servant" and bool(keys) and set(model.handoff) == keys


class _Group:
    """The rnns of one cell and one window length T, as one recurrence over their concatenated hidden
    states: ``members`` [(model, rnn layer name, its input key, hidden size)]."""

    def __init__(self, cell: str, frames: int, members: list[tuple[GraphModel, str, str, int]]):
        self.cell, self.T, self.members = cell, frames, members
        k = RNN_GATES[cell]
        sizes = [h for *_, h in members]
        self.H = H = sum(sizes)
        self.offsets = [sum(sizes[:i]) for i in range(len(sizes))]
        ref = members[0][0].mods[members[0][1]].rnn.weight_hh_l0
        w = ref.new_zeros((k * H, H))  # rows: the fused gates (gate j of member m at j * H + its offset)
        b = ref.new_zeros(k * H)
        perm = []  # the fused gate vector's columns, as indices into the members' projections side by side
        base = [k * sum(sizes[:i]) for i in range(len(sizes))]
        for j in range(k):
            for (model, name, _, h), off, start in zip(members, self.offsets, base, strict=True):
                rnn = model.mods[name].rnn
                w[j * H + off: j * H + off + h, off: off + h] = rnn.weight_hh_l0.detach()[j * h:(j + 1) * h]
                b[j * H + off: j * H + off + h] = rnn.bias_hh_l0.detach()[j * h:(j + 1) * h]
                perm += range(start + j * h, start + (j + 1) * h)
        self.w_t = w.t().contiguous()  # (H, k H): h @ w_t is every member's hidden-to-hidden term at once
        self.b = b
        self.perm = torch.tensor(perm, device=ref.device)
        self.single = len(members) == 1  # one member: its projection is already in the fused order
        self.reset()

    def reset(self) -> None:
        self.h = self.w_t.new_zeros((self.T, self.H))
        self.c = self.w_t.new_zeros((self.T, self.H)) if self.cell == "lstm" else None
        self.last = -1

    def _inputs(self, parts: list[torch.Tensor]) -> torch.Tensor:
        """The members' projected frames (rows: frames) -> the fused gate order (rows: frames)."""
        return parts[0] if self.single else torch.cat(parts, dim=1).index_select(1, self.perm)

    def _step(self, p: torch.Tensor) -> None:
        """Every fold in flight takes one cell step on the projected frame `p` (1, k H)."""
        H, h = self.H, self.h
        if self.cell == "lstm":
            g = torch.addmm(p + self.b, h, self.w_t)
            s = torch.sigmoid(g)
            self.c.mul_(s[:, H:2 * H]).addcmul_(s[:, :H], torch.tanh(g[:, 2 * H:3 * H]))
            torch.mul(s[:, 3 * H:], torch.tanh(self.c), out=h)
        elif self.cell == "gru":
            hh = torch.addmm(self.b, h, self.w_t)
            rz = torch.sigmoid(hh[:, :2 * H].add_(p[:, :2 * H]))
            n = torch.tanh(torch.addcmul(p[:, 2 * H:], rz[:, :H], hh[:, 2 * H:]))
            h.sub_(n).mul_(rz[:, H:]).add_(n)  # h' = (1 - z) n + z h
        else:
            self.h = torch.relu_(torch.addmm(p + self.b, h, self.w_t))

    def _restart(self, slot: int) -> None:
        """The fold in `slot` is complete: it starts again from zero (a window T frames later)."""
        self.h[slot].zero_()
        if self.c is not None:
            self.c[slot].zero_()

    def advance(self, t: int, states: dict) -> None:
        T = self.T
        if self.last == t - 1 and t > 0:
            parts = [states[id(m)].buf[key][t % states[id(m)].h][None] for m, _, key, _ in self.members]
            self._restart((t - 1) % T)
            self._step(self._inputs(parts))
        else:  # replay frame t's window: the fold of the window ending at u + T - 1 starts at frame u
            win = self._inputs([states[id(m)].window(t)[key][0, -T:] for m, _, key, _ in self.members])
            self.h.zero_()
            if self.c is not None:
                self.c.zero_()
            for v in range(T):
                self._step(win[v:v + 1])
                if v < T - 1:
                    self._restart((t - T + 1 + v) % T)  # the slot of the fold that starts at the next frame
        self.last = t

    def final(self, i: int, t: int) -> torch.Tensor:
        off, h = self.offsets[i], self.members[i][3]
        return self.h[t % self.T, off:off + h][None]


class StaggeredFolds:
    """The staggered folds of every foldable servant among `models` (see the module's docstring)."""

    def __init__(self, models: list[GraphModel]):
        groups: dict[tuple, list] = {}
        for m in {id(m): m for m in models}.values():
            if not foldable(m):
                continue
            for name, (key, _) in m.projected.items():
                mod: WindowRNN = m.mods[name]
                groups.setdefault((mod.cell, mod.frames, mod.rnn.weight_hh_l0.device),
                                  []).append((m, name, key, mod.rnn.hidden_size))
        self.groups = [_Group(cell, frames, members) for (cell, frames, _), members in groups.items()]
        self.where = {}  # id(model) -> [(rnn name, group, index in it)]
        for g in self.groups:
            for i, (m, name, _, _) in enumerate(g.members):
                self.where.setdefault(id(m), []).append((name, g, i))

    def __contains__(self, model: GraphModel) -> bool:
        return id(model) in self.where

    def reset(self) -> None:
        for g in self.groups:
            g.reset()

    def advance(self, t: int, states: dict) -> None:
        for g in self.groups:
            g.advance(t, states)

    def final(self, model: GraphModel, t: int) -> dict[str, torch.Tensor]:
        return {name: g.final(i, t) for name, g, i in self.where[id(model)]}

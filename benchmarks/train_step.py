"""Training-step benchmark of the recurrent servants: one segment forward + backward, with each rnn's
input projection shared by the segment's windows, against every window re-projecting its frames.

    python benchmarks/train_step.py [--segment 48] [--repeats 5] [--threads 1]

A training item of a recurrent SRN is a segment: `segment` consecutive windows of its zone, whose
`segment + history - 1` frames go through the frame stage once (`GraphModel.encode`) and whose
windows are decoded in one call (`decode_windows`), as in hmt_core.train. The baseline (1.0x) is the
same segment with the rnn layers fed their raw per-frame features and run by torch's fused
nn.RNN / nn.GRU module on every window, which multiplies each frame's features by the input
weights once per window it is in; the project's path (ops.WindowRNN) projects each frame once in
the frame stage and folds only the hidden-to-hidden recurrence per window. Untrained zoo models.
"""
from __future__ import annotations

import argparse
import copy
import sys
import time
import types
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _fused_forward(self, x):  # ops.WindowRNN before the split: torch's module on the raw window
    _, h = self.rnn(x[:, -self.frames:])
    return (h[0] if isinstance(h, tuple) else h)[-1]


def per_window(model):
    """A copy of `model` whose rnns take raw per-frame features and re-project them in every window."""
    m = copy.deepcopy(model)
    raw = sorted({src for _, src in m.projected.values()})
    for name in m.projected:
        m.mods[name].forward = types.MethodType(_fused_forward, m.mods[name])
    m.projected = {}
    m.handoff = sorted(set(raw) | {k for k in m.handoff if not k.endswith(":in")})
    return m


def seconds_per_step(model, frames, rows, repeats: int) -> float:
    def step():
        model.zero_grad(set_to_none=True)
        out = model.decode_windows(model.encode(frames), rows=rows)
        out.square().mean().backward()

    step()  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        step()
    return (time.perf_counter() - t0) / repeats


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--segment", type=int, default=48)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    from benchmarks.common import machine
    from hmt_core.models.builder import build_model
    from hmt_core.tasks import get_tasks

    rows_out = []
    for t in get_tasks():
        model = build_model(t.servant).train()
        if not model.projected:
            continue  # no rnn: nothing to compare
        n = a.segment + model.history - 1
        g = torch.Generator().manual_seed(0)
        frames = torch.randint(0, 256, (n, 6, 94, 168), generator=g).float()
        rows = torch.arange(model.history - 1, n)
        base = seconds_per_step(per_window(model), frames, rows, a.repeats)
        ours = seconds_per_step(model, frames, rows, a.repeats)
        cells = "/".join(sorted({model.mods[k].cell for k in model.projected}))
        rows_out.append((f"{t.servant} ({cells}, {model.history} frames)", base, ours))
    print(f"training step, one segment of {a.segment} windows, forward + backward, {a.threads} torch thread(s); "
          f"{machine()}, {time.strftime('%Y-%m-%d')}\n")
    print("| servant | every window re-projects (baseline) ms | projection shared (hmt) ms | ratio |\n"
          "|---|---:|---:|---:|")
    for name, base, ours in rows_out:
        print(f"| {name} | {1e3 * base:.0f} | {1e3 * ours:.0f} | {base / ours:.1f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

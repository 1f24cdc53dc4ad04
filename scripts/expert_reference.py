"""Trained servants against the simulator's noise-free expert, offline, on fresh laps at a seed of your choice.

The same table as `hmt evaluate ... expert_reference.laps=N` (`hmt_core.evaluate.reference`), without the rest of
an evaluation, and at another seed than the report's 101: laps to choose a setting on (a servant's training
variant, a low-pass) while the report's laps stay a figure nobody chose on. docs/results.md, "why closed loop
is worse than offline".

    python scripts/expert_reference.py runs/quality-lead/checkpoints            # seed 5, 2 laps each way
    python scripts/expert_reference.py runs/quality-lead/checkpoints 7 3        # seed 7, 3 laps each way
"""
from __future__ import annotations

import sys
from pathlib import Path

from hmt_core.evaluate.reference import fresh_laps, reference_lines, reference_report
from hmt_core.models.checkpoint import load_models
from hmt_core.tasks import get_tasks


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: python scripts/expert_reference.py CHECKPOINTS [seed (5)] [laps each way (2)]")
        return 2
    ckpts = Path(argv[0])
    seed = int(argv[1]) if len(argv) > 1 else 5
    laps = int(argv[2]) if len(argv) > 2 else 2
    tasks = get_tasks()
    models = load_models(ckpts, [*tasks.servants(), "pilotnet"])
    res = reference_report(models, tasks, fresh_laps("five_zone", seed=seed, laps=laps, tasks=tasks))
    print(f"{ckpts}: {laps} fresh laps each way on five_zone, simulator seed {seed}")
    print("\n".join(reference_lines(res)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

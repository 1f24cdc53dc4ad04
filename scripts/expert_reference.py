"""Trained servants against the simulator's noise-free expert, offline, on fresh laps at a seed of your choice.

The same table as `hmt evaluate ... expert_reference.laps=N` (`hmt_core.evaluate.reference`), without the rest of
an evaluation, and at another seed than the report's 101: laps to choose a setting on (a servant's training
variant, a low-pass) while the report's laps stay a figure nobody chose on. docs/results.md, "why closed loop
is worse than offline". With the folder's MCN the table starts with the whole lap: the hierarchy (the MCN's
routing, each servant's low-pass, the paper's hard switch) against PilotNet.

`NAME=FILE` arguments put another checkpoint in a model's place (a servant trained with another setting),
so that variants are compared on the same fresh laps without copying checkpoint folders:

    python scripts/expert_reference.py runs/quality-lead/checkpoints                  # seed 7, 6 laps each way
    python scripts/expert_reference.py runs/quality-lead/checkpoints 5 2              # seed 5, 2 laps each way
    python scripts/expert_reference.py runs/quality-lead/checkpoints 7 6 srn_zone3=runs/srn3/srn_zone3.safetensors
"""
from __future__ import annotations

import sys
from pathlib import Path

from hmt_core.errors import HmtError
from hmt_core.evaluate.reference import fresh_laps, reference_lines, reference_report
from hmt_core.models.checkpoint import load_checkpoint, load_models
from hmt_core.models.dispatcher import Dispatcher
from hmt_core.tasks import get_tasks

USAGE = "usage: python scripts/expert_reference.py CHECKPOINTS [seed (7)] [laps each way (6)] [NAME=FILE ...]"


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 2
    swaps = dict(a.split("=", 1) for a in argv[1:] if "=" in a)
    rest = [a for a in argv[1:] if "=" not in a]
    ckpts = Path(argv[0])
    try:
        seed = int(rest[0]) if rest else 7
        laps = int(rest[1]) if len(rest) > 1 else 6
    except ValueError:
        print(f"error: seed and laps must be whole numbers, got {' '.join(rest)}\n{USAGE}", file=sys.stderr)
        return 2
    tasks = get_tasks()
    # the MCN, where there is one, routes the whole lap
    wanted = [*tasks.servants(), "pilotnet", *(["mcn"] if (ckpts / "mcn.safetensors").is_file() else [])]
    try:
        models = load_models(ckpts, [n for n in wanted if n not in swaps])
        for name, path in swaps.items():
            model, _meta = load_checkpoint(path)
            if model.name != name:
                raise HmtError(f"holds model {model.name!r}, not {name!r}", path=path)
            models[name] = model
        dispatcher = Dispatcher.from_registry(models, classifier="mcn", tasks=tasks) if "mcn" in models else None
    except HmtError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    res = reference_report(models, tasks, fresh_laps("five_zone", seed=seed, laps=laps, tasks=tasks),
                           dispatcher=dispatcher)
    swapped = "".join(f", {n} from {p}" for n, p in swaps.items())
    print(f"{ckpts}{swapped}: {laps} fresh laps each way on five_zone, simulator seed {seed}")
    print("\n".join(reference_lines(res)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

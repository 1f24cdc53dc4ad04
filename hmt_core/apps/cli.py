"""`hmt <verb> [key=value ...]`: one command for every hmt app. Each verb is a Hydra app taking
``key=value`` overrides (``hmt <verb> --help`` shows its config); ``python -m hmt_core.<verb>`` runs the
same app."""
from __future__ import annotations

import importlib
import sys

# verb -> (app module under hmt_core.apps, one line for `hmt --help`)
VERBS: dict[str, tuple[str, str]] = {
    "demo": ("demo", "record, train, evaluate and drive the whole hierarchy on the simulator"),
    "sim": ("sim", "record expert laps on the simulated track into hmt-lap files; `hmt sim generate`: procedural tracks"),
    "edit": ("edit", "lap logs -> hmt-frames files: steering in [-100, 100], 6x94x168 frames, zones"),
    "train": ("train", "train one network: hmt train model=srn_zone5 (-m for sweeps)"),
    "evaluate": ("evaluate", "score a hierarchy and PilotNet on held-out laps, closed loop, report"),
    "drive": ("drive", "run the drive loop on the simulator or the car (manual / recording / autonomous)"),
    "summary": ("summary", "a model's layers, shapes, parameters and MACs (all=true: the zoo table)"),
    "runs": ("runs", "list the MLflow runs of the local tracking store"),
    "efficiency": ("efficiency", "the data-efficiency study: hierarchy vs PilotNet over training-set sizes"),
    "laplog": ("laplog", "laplog check files=[...]: validate lap logs, repair those whose writer died"),
    "export": ("export", "checkpoints -> a deploy bundle: ONNX models, bundle.json, parity against torch"),
    "view": ("view", "the lap browser: laps, frames, steering, zones, labelling, checkpoints overlaid (a local web app)"),
}


def usage() -> str:
    width = max(map(len, VERBS))
    lines = ["usage: hmt <verb> [key=value ...]   (hmt <verb> --help: the verb's config and options)", "",
             "verbs:"]
    lines += [f"  {v:<{width}}  {help_}" for v, (_, help_) in VERBS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return
    verb = args[0]
    if verb not in VERBS:
        print(f"error: unknown verb {verb!r} (verbs: {', '.join(VERBS)}; hmt --help)", file=sys.stderr)
        sys.exit(2)
    sys.argv = [f"hmt {verb}", *args[1:]]
    importlib.import_module(f"hmt_core.apps.{VERBS[verb][0]}").main()


if __name__ == "__main__":
    main()

"""`python -m benchmarks` (or `make bench`): every benchmark of the project, one after another.

Each prints a markdown table with the machine, the date and ratios against a baseline measured in the
same run; the README's Performance section is their output.
"""
import sys

from benchmarks import dispatch, loader, sim, train_step

for name, mod in (("dispatcher", dispatch), ("simulator", sim), ("data loader", loader),
                  ("training step", train_step)):
    print(f"\n## {name}\n", flush=True)
    rc = mod.main([])
    if rc:
        sys.exit(rc)

"""`python -m benchmarks` (or `make bench`): every benchmark of the project, one after another.

    python -m benchmarks [--no-write-docs] [--docs docs/performance.md]

Each prints a markdown table with the machine, the date and ratios against a baseline measured in the
same run. When all of them succeed, their output (headed by the CPU model, core count, torch version,
date and wall time) replaces the block between the ``<!-- bench: python -m benchmarks -->`` and
``<!-- /bench -->`` lines of docs/performance.md; ``--no-write-docs`` only prints. A failing benchmark
ends the run with its exit status and leaves the docs as they were.
"""
from __future__ import annotations

import argparse
import io
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import common  # noqa: E402

BENCHMARKS = (("dispatcher", "dispatch"), ("deploy bundle", "bundle"), ("simulator", "sim"), ("data loader", "loader"),
              ("training step", "train_step"), ("live monitor", "monitor"))


class Tee(io.TextIOBase):
    """Writes to the terminal and keeps a copy."""

    def __init__(self, out):
        self.out, self.copy = out, io.StringIO()

    def write(self, s: str) -> int:
        self.copy.write(s)
        return self.out.write(s)

    def flush(self) -> None:
        self.out.flush()


def run_all(benchmarks=BENCHMARKS) -> tuple[int, list[tuple[str, str]]]:
    """Run each benchmark's main([]), printing as it goes; (exit status, [(name, its output)])."""
    import contextlib
    import importlib

    outputs = []
    for name, module in benchmarks:
        print(f"\n## {name}\n", flush=True)
        mod = importlib.import_module(f"benchmarks.{module}")
        tee = Tee(sys.stdout)
        with contextlib.redirect_stdout(tee):
            rc = mod.main([])
        outputs.append((name, tee.copy.getvalue()))
        if rc:
            return rc, outputs
    return 0, outputs


def _demote(text: str) -> str:
    """A benchmark's own markdown headings become level-4 headings under its ### section."""
    return "\n".join("#### " + line.lstrip("#").strip() if line.startswith("#") else line
                     for line in text.strip().splitlines())


def docs_block(outputs: list[tuple[str, str]], minutes: float, info: dict | None = None) -> str:
    parts = [common.bench_header(minutes, info)]
    parts += [f"### {name}\n\n{_demote(text)}" for name, text in outputs]
    return "\n\n".join(parts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    ap.add_argument("--write-docs", action=argparse.BooleanOptionalAction, default=True,
                    help="rewrite the bench block of --docs with this run's tables (default: yes)")
    ap.add_argument("--docs", default=str(common.DOCS), help="the markdown file holding the bench markers")
    args = ap.parse_args(argv)
    if args.write_docs:  # fail before the slow part if the file or its markers are missing
        try:
            common.replace_block(Path(args.docs).read_text(encoding="utf-8"), "", where=args.docs)
        except (OSError, ValueError) as e:
            print(f"error: {e} (--no-write-docs only prints)", file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    rc, outputs = run_all()
    if rc:
        return rc
    if args.write_docs:
        path = common.write_block(docs_block(outputs, (time.perf_counter() - t0) / 60), args.docs)
        print(f"\nwrote the bench block of {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

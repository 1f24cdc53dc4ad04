"""What every benchmark prints about the machine it ran on, and the writer of docs/performance.md's block."""
from __future__ import annotations

import os
import platform
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "performance.md"
# `python -m benchmarks` rewrites the text between these two lines of docs/performance.md.
BEGIN, END = "<!-- bench: python -m benchmarks -->", "<!-- /bench -->"


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux), else what `platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def cpu_cores() -> int:
    """The cores this process may run on (its affinity mask), else the machine's count."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def machine_info() -> dict[str, str | int]:
    import torch

    return {"cpu": cpu_model(), "cores": cpu_cores(), "torch": torch.__version__,
            "threads": torch.get_num_threads(), "python": platform.python_version(),
            "date": time.strftime("%Y-%m-%d")}


def machine() -> str:
    m = machine_info()
    return (f"{m['cpu']}, {m['cores']} CPUs, torch {m['torch']} ({m['threads']} threads), "
            f"Python {m['python']}")


def bench_header(minutes: float, info: dict | None = None) -> str:
    """The first lines of the docs block: when, on what, how long."""
    m = info or machine_info()
    return (f"Measured with `make bench` (`python -m benchmarks`, {minutes:.1f} minutes) on {m['date']}: "
            f"{m['cpu']}, {m['cores']} CPU cores, torch {m['torch']}, Python {m['python']}.")


def replace_block(text: str, body: str, where: str = "docs/performance.md") -> str:
    """`text` with everything between the BEGIN and END marker lines replaced by `body`."""
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise ValueError(f"{where}: expected one {BEGIN!r} line followed by one {END!r} line")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{body.strip()}\n{END}{tail}"


def write_block(body: str, path: str | Path = DOCS) -> Path:
    """Rewrite the bench block of `path` (docs/performance.md) with `body`; atomic (temp file + rename)."""
    path = Path(path)
    new = replace_block(path.read_text(encoding="utf-8"), body, where=str(path))
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(new, encoding="utf-8")
    os.replace(tmp, path)
    return path

"""Per-part timing of the drive loop, reported like Donkey Car's profiler (milliseconds per call)."""
from __future__ import annotations

from collections import defaultdict

import numpy as np


class Profiler:
    def __init__(self):
        self.times: dict[str, list[float]] = defaultdict(list)

    def add(self, name: str, seconds: float) -> None:
        self.times[name].append(seconds)

    def stats(self) -> dict[str, dict[str, float]]:
        """name -> calls, avg, p50, p90, p99, max (milliseconds)."""
        out = {}
        for name, ts in self.times.items():
            a = np.asarray(ts) * 1e3
            out[name] = {"calls": int(a.size), "avg": float(a.mean()), "p50": float(np.percentile(a, 50)),
                         "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}
        return out

    def report(self, title: str = "drive loop timing (ms per call)") -> str:
        st = self.stats()
        if not st:
            return f"{title}: no loops ran"
        rows = [("part", "calls", "avg", "p50", "p90", "p99", "max")]
        names = [n for n in st if n != "loop"] + (["loop"] if "loop" in st else [])
        for n in names:
            s = st[n]
            rows.append((n, str(s["calls"]), *(f"{s[k]:.2f}" for k in ("avg", "p50", "p90", "p99", "max"))))
        w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
        sep = "+" + "+".join("-" * (x + 2) for x in w) + "+"
        lines = [title, sep]
        for j, r in enumerate(rows):
            lines.append("| " + " | ".join(c.ljust(w[i]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(r)) + " |")
            if j == 0:
                lines.append(sep)
        lines.append(sep)
        if "loop" in st:
            lines.append(f"loop rate: {1e3 / st['loop']['avg']:.1f} Hz (p50 {1e3 / st['loop']['p50']:.1f} Hz)")
        return "\n".join(lines)

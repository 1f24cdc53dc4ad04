"""Live-monitor benchmark: what serving the drive loop's page costs the loop (`hmt drive monitor=true`).

    python benchmarks/monitor.py [--frames 300] [--rounds 3]

The simulator's drive loop (render, network input, the expert as the pilot, the simulator step, as
`hmt drive` builds it) is stepped `--frames` loops per condition, the conditions interleaved over
`--rounds` rounds (the machine's drift hits each alike); the loop step's p50 and p90 (the Vehicle's own
``loop`` timing) are the medians over the rounds, and the ratio is against the monitor-off baseline of
the same run:

- **off**: no monitor part, no server;
- **on, no client**: the server thread listening, the loop publishing each snapshot;
- **on, page client**: a client doing what the page does (state + both JPEG frames, 10 times a second);
- **on, slow client**: a client that asks for frames back to back and reads each response 1 KB every
  5 ms (a slow link), with a second one that requests frames and never reads (a stalled tab).

Each client is a process of its own, as a browser is (standard library only), so what is measured is
what serving costs the loop's process (the server thread), not the client's own work.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import machine  # noqa: E402
from hmt_core.drive.monitor import Monitor  # noqa: E402
from hmt_core.drive.parts import CommandMap  # noqa: E402
from hmt_core.drive.simulator import SimActuator, SimCamera  # noqa: E402
from hmt_core.drive.vehicle import build_vehicle  # noqa: E402
from hmt_core.sim.expert import ExpertPilot  # noqa: E402
from hmt_core.sim.setup import SimSetup  # noqa: E402


def make_loop(setup, monitor: Monitor | None):
    run = setup.run("ccw")
    part = monitor.mode_part(("manual", "autonomous"), apply_modes=True) if monitor is not None else None
    loop = build_vehicle(SimCamera(run.world, run.renderer), SimActuator(run.world), mode="autonomous",
                         pilot=ExpertPilot(run.expert), user=ExpertPilot(run.expert),
                         commands=CommandMap.of(setup.vehicle), extra=[part] if part is not None else None)
    if part is not None:
        part.profiler = loop.profiler
    return loop


# The clients run as processes of their own (as a browser is) with only the standard library, so what is
# measured is what serving costs the loop's process (the server thread), not the clients' own work.
CLIENTS = r"""
import socket, sys, time, urllib.request
kind, url = sys.argv[1], sys.argv[2]
host, port = url.rsplit("/", 1)[-1].rsplit(":", 1)
if kind == "page":  # what the page does: the state and both frames, 10 times a second
    while True:
        for path in ("/api/state", "/api/frame/left.jpg", "/api/frame/right.jpg"):
            with urllib.request.urlopen(url + path, timeout=5) as r:
                r.read()
        time.sleep(0.1)
elif kind == "slow":  # frames back to back, each read 1 KB every 5 ms
    while True:
        with socket.create_connection((host, int(port)), timeout=5) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            s.sendall(b"GET /api/frame/left.jpg HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
            while s.recv(1024):
                time.sleep(0.005)
else:  # stalled: requests frames and never reads a byte
    socks = []
    for _ in range(8):
        s = socket.create_connection((host, int(port)), timeout=5)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.sendall(b"GET /api/frame/right.jpg HTTP/1.1\r\nHost: x\r\n\r\n" * 4)
        socks.append(s)
        time.sleep(0.2)
    time.sleep(3600)
"""


def client(kind: str, url: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", CLIENTS, kind, url])


def step_ms(loop, frames: int) -> tuple[float, float]:
    loop.run(max_loops=10)  # warm-up
    loop.profiler.times.clear()
    loop.record["stop"] = False
    loop.run(max_loops=frames)
    a = np.asarray(loop.profiler.times["loop"]) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 90))


def measure(setup, condition: str, frames: int) -> tuple[float, float, int]:
    if condition == "off":
        return (*step_ms(make_loop(setup, None), frames), 0)
    mon = Monitor(port=0).start()
    procs = []
    try:
        loop = make_loop(setup, mon)
        loop.step()  # a first snapshot for the clients
        if condition == "page":
            procs = [client("page", mon.url)]
        elif condition == "slow":
            procs = [client("slow", mon.url), client("stalled", mon.url)]
        time.sleep(0.5)  # the clients' start-up is not measured
        p50, p90 = step_ms(loop, frames)
        return p50, p90, len(procs)
    finally:
        for p in procs:
            p.kill()
            p.wait()
        mon.shutdown()


CONDITIONS = (("off", "monitor off (baseline)"), ("idle", "monitor on, no client"),
              ("page", "monitor on, page client (10 Hz: state + 2 JPEGs)"),
              ("slow", "monitor on, slow client (1 KB / 5 ms) + a stalled one"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    setup = SimSetup.create()
    res: dict[str, list] = {k: [] for k, _ in CONDITIONS}
    for _ in range(args.rounds):
        for k, _ in CONDITIONS:
            res[k].append(measure(setup, k, args.frames))
    med = {k: (statistics.median(r[0] for r in v), statistics.median(r[1] for r in v), sum(r[2] for r in v))
           for k, v in res.items()}
    base50, base90 = med["off"][0], med["off"][1]
    print(f"Monitor benchmark, {time.strftime('%Y-%m-%d %H:%M')} on {machine()}; "
          f"{args.frames} loops x {args.rounds} rounds per condition (the simulator's loop, the expert driving)\n")
    print("| condition | loop step p50 (ms) | p90 (ms) | p50 / off | p90 / off |\n"
          "|---|---:|---:|---:|---:|")
    for k, label in CONDITIONS:
        p50, p90, _ = med[k]
        print(f"| {label} | {p50:.2f} | {p90:.2f} | {p50 / base50:.2f} | {p90 / base90:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The board's firmware (firmware/), the real ELF in simavr, against the real host code.

firmware/sim/harness.c runs the ELF on a simulated ATmega2560, feeds receiver pulses into its input
pins, bridges its UART to a pty that `BoardLink` opens with pyserial, and reports the servo and ESC
pulses, the fail-safe LED and the arrival of each host frame in simulated time (a line protocol on its
stdout). Simulated time is paced to the wall clock, so the host runs at its real speed; every timing
assertion here is on simulated time. The firmware and the harness are built once per session with
firmware/Makefile; without avr-gcc or simavr's headers the tests skip with one line.
"""
from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from hmt_core.data.calibration import PwmCalibration
from hmt_core.data.laplog import LapReader
from hmt_core.drive import protocol as P
from hmt_core.decision import IntentEngine
from hmt_core.drive.hardware import BoardLink, FixedRequest, IntentSwitch
from hmt_core.drive.parts import CommandMap
from hmt_core.drive.vehicle import Vehicle
from hmt_core.errors import HmtError

ROOT = Path(__file__).resolve().parents[1]
FIRMWARE = ROOT / "firmware"
CAL = PwmCalibration(1100.0, 1520.0, 1940.0)
CM = CommandMap(CAL, 1500.0, 2000.0)
INSTALL = "apt-get install gcc-avr avr-libc simavr libsimavr-dev"
TOL = 2.0  # us: commands -> pulse widths
FW = "1.1.0"  # FW_MAJOR.FW_MINOR.FW_PATCH in firmware/src/protocol.h
ISLAND = [{"name": "island", "routes": {"straight": {"task": 1, "side": "right"}, "swerve": {"task": 2, "side": "left"}}}]


def _missing() -> str | None:
    for tool in ("avr-gcc", "avr-objcopy", "make", "cc"):
        if shutil.which(tool) is None:
            return tool
    for header in ("/usr/include/simavr/sim_avr.h", "/usr/lib/avr/include/avr/io.h"):
        if not os.path.exists(header):
            return header
    return None


_MISSING = _missing()
if _MISSING:  # one line for the whole module
    pytest.skip(f"firmware tests need the AVR toolchain and simavr ({_MISSING} missing): {INSTALL}",
                allow_module_level=True)


@pytest.fixture(scope="session")
def fw(tmp_path_factory):
    """The firmware ELF, one built for protocol version 99, and the harness (built here, once)."""
    out = tmp_path_factory.mktemp("firmware")
    builds = {"main": (out / "main", ["all", "sim"], ""), "v99": (out / "v99", ["all"], "-DPROTOCOL_VERSION=99")}
    for build, targets, defs in builds.values():
        r = subprocess.run(["make", "-s", "-C", str(FIRMWARE), f"BUILD={build}", f"DEFS={defs}", *targets],
                           capture_output=True, text=True)
        if r.returncode:
            if "simavr" in r.stderr and "cannot find" in r.stderr:
                pytest.skip(f"firmware tests need libsimavr ({r.stderr.strip().splitlines()[-1]}): {INSTALL}")
            pytest.fail(f"building the firmware failed:\n{r.stdout}\n{r.stderr}")
    return {"elf": out / "main" / "hmt_board.elf", "elf99": out / "v99" / "hmt_board.elf",
            "sim": out / "main" / "hmt_sim"}


class Sim:
    """The harness as a subprocess; its events collected by a thread."""

    def __init__(self, fw, elf=None):
        self.p = subprocess.Popen([str(fw["sim"]), str(elf or fw["elf"])], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
        self.pulses = {"steer": [], "thr": []}  # (start_us, width_us)
        self.led: list[tuple[float, int]] = []
        self.rxend: list[float] = []
        self.marks: dict[str, float] = {}
        self.resets: list[float] = []
        self.port = None
        self.ready = threading.Event()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()
        assert self.ready.wait(10), self.p.stderr.read() if self.p.poll() is not None else "no PTY line"
        self._n = 0

    def _read(self):
        for line in self.p.stdout:
            w = line.split()
            if not w:
                continue
            if w[0] == "PULSE":
                self.pulses[w[1]].append((float(w[2]), float(w[3])))
            elif w[0] == "LED":
                self.led.append((float(w[1]), int(w[2])))
            elif w[0] == "RXEND":
                self.rxend.append(float(w[1]))
            elif w[0] == "MARK":
                self.marks[w[1]] = float(w[2])
            elif w[0] == "RESET":
                self.resets.append(float(w[1]))
            elif w[0] == "PTY":
                self.port = w[1]
                self.ready.set()

    def cmd(self, line: str) -> None:
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()

    def rc(self, steer: int, thr: int, aux: int = 1000, intent: int | None = None) -> None:
        """The receiver's pulse widths (0: no pulses); `intent` None: the intent channel as it was (a
        3-value command, as before the intent channel existed)."""
        self.cmd(f"RC {steer} {thr} {aux}" if intent is None else f"RC {steer} {thr} {aux} {intent}")

    def mark(self, before: str = "") -> float:
        """The simulated time now (us); `before`: a command the harness runs at the same simulated time."""
        self._n += 1
        key = f"m{self._n}"
        self.cmd(f"{before}\nMARK {key}" if before else f"MARK {key}")
        end = time.monotonic() + 10
        while key not in self.marks and time.monotonic() < end:
            time.sleep(0.002)
        return self.marks[key]

    def widths(self, ch: str, t0: float, t1: float = float("inf")) -> list[float]:
        return [w for s, w in list(self.pulses[ch]) if t0 <= s < t1]

    def close(self):
        if self.p.poll() is None:
            with_timeout = time.monotonic() + 5
            try:
                self.cmd("QUIT")
            except (BrokenPipeError, OSError):
                pass
            while self.p.poll() is None and time.monotonic() < with_timeout:
                time.sleep(0.01)
            if self.p.poll() is None:
                self.p.kill()
        self.p.wait(5)
        self.thread.join(5)


@pytest.fixture
def sim(fw):
    s = Sim(fw)
    yield s
    s.close()


def wait_status(link: BoardLink, cond, timeout=5.0) -> P.Packet:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        link.poll()
        if link.status is not None and cond(link.status):
            return link.status
        time.sleep(0.005)
    raise AssertionError(f"no such STATUS in {timeout} s; last {link.status}")


def drive_for(link: BoardLink, seconds: float, s: int, t: int) -> None:
    """The host's loop: a command every 20 ms (wall) for `seconds`."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        link.send(s, t)
        link.poll()
        time.sleep(0.02)


def autonomous(sim: Sim, stall_ms=100.0) -> BoardLink:
    """A handshaken link with the board in autonomous mode (the transmitter on, throttle neutral)."""
    sim.rc(1500, 1500, 1000)
    link = BoardLink(sim.port, CM, stall_ms=stall_ms)
    wait_status(link, lambda st: not st.flags & P.FLAG_RC_LOST)
    assert link.request_mode("autonomous") and link.board_mode == "autonomous"
    return link


def near(values, target, tol=TOL) -> bool:
    return bool(values) and all(abs(v - target) <= tol for v in values)


# --- the handshake ------------------------------------------------------------------------------------------


def test_handshake_reports_versions_and_starts_in_manual(sim):
    link = BoardLink(sim.port, CM)
    try:
        assert (link.info.version, link.firmware, link.info.board_id) == (P.PROTOCOL_VERSION, FW, 1)
        assert link.board_mode == "manual" and not link.status.flags & P.FLAG_NO_SESSION
        st = wait_status(link, lambda st: st.rx_ok >= 1)
        assert st.rx_bad_crc == st.rx_bad_frame == st.rx_stale == 0
        # no receiver yet: manual outputs neutral throttle and the centre the HELLO gave (1520)
        t = sim.mark()
        time.sleep(0.1)
        assert near(sim.widths("thr", t), 1500) and near(sim.widths("steer", t), 1520)
    finally:
        link.shutdown()


def write_video(path, n):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15, (1344, 376))
    for i in range(n):
        w.write(np.full((376, 1344, 3), i * 10 % 250, np.uint8))
    w.release()
    return path


def test_protocol_version_mismatch_is_one_line_before_anything_moves(fw, tmp_path):
    sim = Sim(fw, fw["elf99"])
    try:
        sim.rc(1500, 1500, 2000)
        with pytest.raises(HmtError) as e:
            BoardLink(sim.port, CM)
        assert str(e.value).startswith(f"{sim.port}: protocol version mismatch: the board's firmware {FW} speaks "
                                       f"version 99, this host version {P.PROTOCOL_VERSION}")
        video = write_video(tmp_path / "zed.avi", 10)
        r = subprocess.run([sys.executable, "-m", "hmt_core.drive", "platform=car", "mode=autonomous",
                            f"deploy.camera.device={video}", f"deploy.arduino.port={sim.port}"],
                           capture_output=True, text=True, cwd=tmp_path, timeout=120)
        err = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(err) == 1 and "Traceback" not in r.stdout + r.stderr, r.stderr
        assert err[0].startswith(f"error: {sim.port}: protocol version mismatch")
        t = sim.mark()
    finally:
        sim.close()
    # the whole time: the receiver passed through (manual), never a host command
    assert near(sim.widths("thr", 30000, t), 1500) and near(sim.widths("steer", 30000, t), 1500)


# --- commands -> pulses -------------------------------------------------------------------------------------


def test_commands_become_pulse_widths_within_2us(sim):
    link = autonomous(sim)
    try:
        for s, t in [(1000, 1500), (1250, 1650), (1520, 1800), (1940, 1200), (1733, 1999)]:
            link.send(s, t)
            wait_status(link, lambda st, s=s, t=t: (st.out_steering_us, st.out_throttle_us) == (s, t))
            t0 = sim.mark()
            drive_for(link, 0.12, s, t)
            t1 = sim.mark()
            steer, thr = sim.widths("steer", t0, t1), sim.widths("thr", t0, t1)
            assert len(thr) >= 3 and near(steer, s) and near(thr, t), (s, t, steer, thr)
        st = wait_status(link, lambda st: True)
        assert st.rx_bad_crc == st.rx_bad_frame == st.rx_stale == st.rx_rejected == 0
    finally:
        link.shutdown()


def test_corrupted_truncated_replayed_and_out_of_order_packets_are_ignored_and_counted(sim):
    link = autonomous(sim, stall_ms=0)  # no host watchdog: its neutral commands would be valid ones
    try:
        def raw_command(seq, s, t):
            return P.pack(P.COMMAND, seq, mode=P.MODE_CODE["autonomous"], flags=0, steering_us=s, throttle_us=t)

        def write(data):
            link.ser.write(data)

        drive_for(link, 0.1, 1600, 1600)
        before = wait_status(link, lambda st: st.out_throttle_us == 1600)
        with link.lock:
            seq = link.seq
            good = raw_command(seq, 1600, 1600)
            write(P.frame(good))  # accepted: the last one
            bad = bytearray(raw_command(seq + 1, 2000, 2000))
            bad[5] ^= 0x01  # one bit flipped: the CRC fails
            write(P.frame(bytes(bad)))
            write(P.frame(raw_command(seq + 2, 2000, 2000))[:-4] + b"\x00")  # truncated: not COBS any more
            write(b"\x07\x01\x02\x03\x00")  # garbage
            write(P.frame(good))  # replayed
            write(P.frame(raw_command(seq - 5, 2000, 2000)))  # out of order (an older seq)
            write(P.frame(raw_command(seq + 1, 2000, 2000)[:-1]))  # cut before COBS: length / crc wrong
            link.seq = (seq + 3) & 0xFFFF
        t0 = sim.mark()
        time.sleep(0.15)  # no valid command for a while, still inside the 250 ms
        st = wait_status(link, lambda st: st.rx_stale >= before.rx_stale + 2)
        t1 = sim.mark()
        assert (st.rx_bad_crc - before.rx_bad_crc, st.rx_stale - before.rx_stale) == (2, 2)
        assert st.rx_bad_frame - before.rx_bad_frame == 2
        assert st.out_throttle_us == 1600 and near(sim.widths("thr", t0, t1), 1600)  # none of them drove
        link.send(1700, 1700)  # the next valid one does
        wait_status(link, lambda st: st.out_throttle_us == 1700 and st.last_cmd_seq == (seq + 3) & 0xFFFF)
    finally:
        link.shutdown()


# --- the fail-safes -----------------------------------------------------------------------------------------


def test_no_command_for_250ms_neutral_throttle_steering_held_over_many_trials(sim):
    link = autonomous(sim, stall_ms=0)  # no host watchdog: this host goes silent
    rng = random.Random(0)
    trials = 25
    try:
        start = sim.mark()
        for k in range(trials):
            s = 1300 + 20 * k
            for _ in range(rng.randint(3, 8)):
                link.send(s, 1700)
                time.sleep(rng.uniform(0.005, 0.03))
            link.poll()
            time.sleep(0.3)  # silent: the board's fail-safe acts
        link.poll()
        end = sim.mark()
    finally:
        link.shutdown()
    ons = [t for t, v in sim.led if v == 1 and start < t < end]
    assert len(ons) >= trials
    for t_on in ons:
        t_rx = max(t for t in sim.rxend if t < t_on)  # the last frame before it
        assert 250_000 <= t_on - t_rx <= 251_500, (t_on, t_rx)
        # commanded throttle until then, neutral from the first pulse after it (within one 20 ms frame)
        # (a pulse under way at t_on is not counted: simavr applies an OCR1x write at once, the chip at the
        # next frame, so there it may be cut to the new width)
        assert near(sim.widths("thr", t_rx + 21_000, t_on - 2_200), 1700)
        nxt = [(st, w) for st, w in sim.pulses["thr"] if st >= t_on][:2]
        assert nxt[0][0] - t_rx <= 271_500 and all(abs(w - 1500) <= TOL for _, w in nxt)
        held = [w for st, w in sim.pulses["steer"] if st >= t_on][:2]
        before = sim.widths("steer", t_on - 20_000, t_on)
        assert near(held, before[-1], 0.5)  # the steering is held at the last command


def test_transmitter_throttle_off_neutral_overrides_the_host_at_once(sim):
    link = autonomous(sim)
    stop = threading.Event()

    def host():
        while not stop.is_set():
            link.send(1600, 1700)
            time.sleep(0.02)

    th = threading.Thread(target=host, daemon=True)
    th.start()
    try:
        wait_status(link, lambda st: st.out_throttle_us == 1700)
        t0 = sim.mark(before="RC 1400 1300 1000")  # the driver brakes and steers
        st = wait_status(link, lambda st: st.flags & P.FLAG_RC_OVERRIDE)
        # the receiver's widths as the board measured them: an edge that comes while another interrupt (the
        # host's bytes) runs is timed a microsecond or so late, as on the car
        assert abs(st.out_steering_us - 1400) <= TOL and abs(st.out_throttle_us - 1300) <= TOL
        assert st.mode == P.MODE_CODE["autonomous"]
        time.sleep(0.1)
        t1 = sim.mark()
        thr = [(s, w) for s, w in sim.pulses["thr"] if t0 <= s < t1]
        first = next(s for s, w in thr if abs(w - 1300) <= TOL)
        assert first - t0 <= 43_000  # the next receiver frame (20 ms) and the next output pulse (20 ms)
        assert near([w for s, w in thr if s > first], 1300) and near(sim.widths("steer", first, t1), 1400)
        sim.rc(1500, 1500, 1000)  # back to neutral: the host drives again
        wait_status(link, lambda st: not st.flags & P.FLAG_RC_OVERRIDE and st.out_throttle_us == 1700)
        stop.set()
        th.join(2)
        sim.rc(1500, 1650, 1000)  # autonomous is refused while the throttle is off neutral
        link.request_mode("manual")
        wait_status(link, lambda st: st.rc_throttle_us == 1650)
        assert not link.request_mode("autonomous") and link.board_mode == "manual"
    finally:
        stop.set()
        link.shutdown()


def test_manual_passes_the_receiver_through_and_a_lost_receiver_is_neutral(sim):
    link = BoardLink(sim.port, CM)
    try:
        for s, t in [(1100, 1900), (1733, 1650), (1520, 1500)]:
            sim.rc(s, t, 1000)
            wait_status(link, lambda st, s=s, t=t: (st.rc_steering_us, st.rc_throttle_us, st.out_throttle_us)
                        == (s, t, t))
            t0 = sim.mark()
            drive_for(link, 0.1, 1000, 2000)  # manual: whatever the host's command says, the receiver drives
            t1 = sim.mark()
            assert near(sim.widths("steer", t0, t1), s) and near(sim.widths("thr", t0, t1), t)
        st = wait_status(link, lambda st: True)
        assert st.rx_rejected == 0  # the commands carried the mode (manual): heartbeats, not rejected
        sim.rc(1800, 1800, 0)
        time.sleep(0.06)
        sim.rc(0, 0, 0)  # the receiver goes silent
        st = wait_status(link, lambda st: st.flags & P.FLAG_RC_LOST)
        t0 = sim.mark()
        time.sleep(0.06)
        assert near(sim.widths("thr", t0, sim.mark()), 1500) and abs(st.out_steering_us - 1520) <= TOL
    finally:
        link.shutdown()


def test_the_intent_channel_is_measured_and_reported_in_status(sim):
    """D3 (PE5, INT5): the intent channel's pulses are measured as the aux channel's (Timer5, 800..2200 us
    taken) and reported as STATUS rc_intent_us; 0 while no pulse ever came. The other channels, the mode
    and the pass-through are as before."""
    link = BoardLink(sim.port, CM)
    try:
        sim.rc(1600, 1550, 1900)  # a 3-value command: no intent pulses
        wait_status(link, lambda st: (st.rc_steering_us, st.rc_throttle_us, st.rc_aux_us) == (1600, 1550, 1900))
        time.sleep(0.1)
        st = wait_status(link, lambda st: True)
        assert st.rc_intent_us == 0 and st.out_throttle_us == 1550 and st.mode == P.MODE_CODE["manual"]
        for w in (1100, 1500, 1900, 1234, 2190, 810):
            sim.rc(1600, 1550, 1900, w)
            wait_status(link, lambda st, w=w: abs(st.rc_intent_us - w) <= TOL)
            got = []
            for _ in range(5):  # steady: the next STATUS packets say the same
                n = link.status.seq
                st = wait_status(link, lambda st, n=n: st.seq != n)
                got.append(st.rc_intent_us)
            assert near(got, w) and (st.rc_steering_us, st.rc_throttle_us, st.rc_aux_us) == (1600, 1550, 1900), got
        sim.rc(1600, 1550, 1900, 2500)  # out of range (as on the aux channel): not taken, the last one stays
        time.sleep(0.1)
        assert abs(wait_status(link, lambda st: True).rc_intent_us - 810) <= TOL
        sim.rc(1500, 1500, 1000)  # a 3-value command keeps the intent channel's width
        sim.rc(1500, 1500, 1000, 1900)
        wait_status(link, lambda st: abs(st.rc_intent_us - 1900) <= TOL)
        sim.rc(1500, 1500, 1000)
        time.sleep(0.1)
        assert abs(wait_status(link, lambda st: st.rc_aux_us == 1000).rc_intent_us - 1900) <= TOL
        t0 = sim.mark()
        time.sleep(0.1)
        assert near(sim.widths("thr", t0, sim.mark()), 1500)  # the receiver still passes through
    finally:
        link.shutdown()


def test_an_intent_from_the_transmitter_reaches_the_decision_engine(sim):
    """End to end: the lever on D3 -> the firmware's STATUS -> `IntentSwitch` -> the engine's queue."""
    engine = IntentEngine([1, 2], ISLAND, intents=[])
    sim.rc(1500, 1500, 1000, 1500)
    link = BoardLink(sim.port, CM)
    switch = IntentSwitch(engine.push, link=link)
    try:
        for w in (1500, 1000, 1000, 1500, 2000, 2000, 0):
            sim.rc(1500, 1500, 1000, w)
            time.sleep(0.08)
            wait_status(link, lambda st: True)
            switch.run({})
    finally:
        link.shutdown()
    assert engine.queue == ["left", "right"] and switch.queued == ["left", "right"]


def test_a_command_for_another_mode_is_rejected(sim):
    link = BoardLink(sim.port, CM)
    sim.rc(1500, 1500, 1000)
    try:
        wait_status(link, lambda st: not st.flags & P.FLAG_RC_LOST)
        t0 = sim.mark()
        for _ in range(5):
            link.send(1900, 1900, mode="autonomous")  # the board is in manual: never acted on
            time.sleep(0.02)
        st = wait_status(link, lambda st: st.rx_rejected >= 5)
        assert st.mode == P.MODE_CODE["manual"] and near(sim.widths("thr", t0, sim.mark()), 1500)
    finally:
        link.shutdown()


class _Act:
    """The pilot's command as the mode switch would leave it."""

    name = "act"

    def run(self, record):
        record["act/steering_pwm"], record["act/throttle_pwm"] = 1650, 1800


class _At:
    name = "at"

    def __init__(self, loop, fn):
        self.loop, self.fn = loop, fn

    def run(self, record):
        if record["loop"] == self.loop:
            self.fn()


def test_board_reset_mid_run_the_host_handshakes_again_and_stays_manual(sim, capsys):
    sim.rc(1500, 1500, 1000)
    link = BoardLink(sim.port, CM, request=FixedRequest("autonomous"))
    wait_status(link, lambda st: not st.flags & P.FLAG_RC_LOST)
    modes = []

    class Probe:
        def run(self, record):
            modes.append(record["mode"])

    loop = Vehicle([link.receiver(), _Act(), _At(25, lambda: sim.cmd("RESET")), Probe(), link], rate_hz=50)
    loop.run(max_loops=60)
    t_end = sim.mark()
    assert modes[5:20] == ["autonomous"] * 15 and modes[-20:] == ["manual"] * 20
    assert link.resets == 1 and loop.faults.get("board_reset") == 1
    (t_reset,) = sim.resets
    # after the reset: the receiver passed through (1500), never the host's 1800 again
    thr = sim.widths("thr", t_reset, t_end)
    assert thr and near(thr, 1500) and near(sim.widths("thr", t_reset - 100_000, t_reset - 20_000), 1800)
    out = capsys.readouterr().out
    assert out.count("the board reset mid-run") == 1


HOST = textwrap.dedent("""
    import sys, time
    from hmt_core.data.calibration import PwmCalibration
    from hmt_core.drive.hardware import BoardLink
    from hmt_core.drive.parts import CommandMap
    link = BoardLink(sys.argv[1], CommandMap(PwmCalibration(1100.0, 1520.0, 1940.0), 1500.0, 2000.0))
    while link.status.flags & 4:  # the receiver first
        link.poll(); time.sleep(0.01)
    assert link.request_mode("autonomous")
    n = 0
    while True:
        link.send(1450, 1750); link.poll(); n += 1
        if n == 10:
            print("DRIVING", flush=True)
        time.sleep(0.02)
""")


def test_host_killed_mid_run_the_board_is_neutral_within_250ms(sim, tmp_path):
    sim.rc(1500, 1500, 1000)
    script = tmp_path / "host.py"
    script.write_text(HOST)
    p = subprocess.Popen([sys.executable, str(script), sim.port], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    killer = threading.Timer(30, p.kill)  # a host that never gets going fails the test, not the suite
    killer.start()
    try:
        assert p.stdout.readline().strip() == "mode: autonomous (board acknowledged)", p.stderr.read()
        assert p.stdout.readline().strip() == "DRIVING", p.stderr.read()
        killer.cancel()
        time.sleep(0.3)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
        time.sleep(0.4)
        t_end = sim.mark()
    finally:
        killer.cancel()
        if p.poll() is None:
            p.kill()
    t_rx = sim.rxend[-1]
    (t_on,) = [t for t, v in sim.led if v == 1 and t > t_rx]
    assert 250_000 <= t_on - t_rx <= 251_500
    assert near(sim.widths("thr", t_rx - 200_000, t_on - 2_200), 1750)  # (a pulse under way at t_on: see above)
    after = [(s, w) for s, w in sim.pulses["thr"] if t_on <= s < t_end]
    assert after[0][0] - t_rx <= 271_500 and near([w for _, w in after], 1500)
    assert near(sim.widths("steer", t_on, t_end), 1450)  # held


def test_drive_cli_records_from_the_simulated_board(sim, tmp_path):
    """`hmt drive platform=car mode=recording` end to end on the firmware: it starts in manual, the
    transmitter's mode switch (aux) requests recording, the board acknowledges, the receiver's pulses
    (as the board measured them) go into the lap log; at the end the board is back in manual."""
    sim.rc(1733, 1650, 1900)
    video = write_video(tmp_path / "zed.avi", 20)
    r = subprocess.run([sys.executable, "-m", "hmt_core.drive", "platform=car", "mode=recording",
                        f"deploy.camera.device={video}", f"deploy.arduino.port={sim.port}", "deploy.rate_hz=15",
                        f"out_dir={tmp_path / 'logs'}"], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert f"board: firmware {FW}, protocol {P.PROTOCOL_VERSION}, board id 1, mode manual" in r.stdout
    assert "mode: recording (board acknowledged)" in r.stdout and "mode: manual (board acknowledged)" in r.stdout
    (log,) = list((tmp_path / "logs").iterdir())
    with LapReader(log) as lap:
        steer, thr = lap.array("steering_pwm").astype(int), lap.array("throttle_pwm").astype(int)
        assert len(lap) >= 18 and (abs(steer - 1733) <= 1).sum() >= 15 and (abs(thr - 1650) <= 1).sum() >= 15
    t = sim.mark()
    time.sleep(0.1)
    assert near(sim.widths("thr", t), 1650)  # manual: the receiver passes through

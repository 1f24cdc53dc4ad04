"""A Python stand-in for the board (firmware/) on the master end of a real pty, speaking the real packets
(hmt_core.drive.protocol), for the host-side tests (tests/test_drive_faults.py). The firmware itself is
tested in simavr (tests/test_firmware.py); this emulator plays only what the host needs: the handshake,
STATUS every 20 ms, MODE_ACKs, and a record of what the host sent."""
from __future__ import annotations

import os
import select
import threading
import time
import tty

from hmt_core.drive import protocol as P


class Board:
    """Streams STATUS every 20 ms (while `streaming`) with the receiver's `rc` (None: no receiver), `aux` and
    `intent` (the intent channel's pulse width, 0: none; a test sets `board.intent` to move the switch),
    answers HELLO and MODE_REQUEST (`accept`: whether it takes a requested mode), and records the host's
    packets; `pull()` closes the master (the USB cable pulled), `reset()` is a reset of the board (a BOOT
    packet, back in manual, no session)."""

    def __init__(self, rc=(1733, 1650), aux=0, streaming=True, version=P.PROTOCOL_VERSION, board_id=1, accept=True,
                 intent=0):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo before pyserial configures the port
        self.port = os.ttyname(self.slave)
        self.rc, self.aux, self.version, self.board_id, self.accept = rc, aux, version, board_id, accept
        self.intent = intent
        self.streaming = threading.Event()
        if streaming:
            self.streaming.set()
        self.stop, self.pulled = threading.Event(), threading.Event()
        self.deaf = threading.Event()  # set: the board reads nothing (the host's writes fill the port)
        self.lock = threading.Lock()
        self.decoder = P.Decoder()
        self.packets: list[P.Packet] = []
        self.mode = "manual"
        self.session = False
        self.seq = 0
        self.pull_after_cmds: int | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    # --- the board's side ---------------------------------------------------------------------------
    def _send(self, ptype, **values):
        with self.lock:
            data = P.encode(ptype, self.seq, **values)
            self.seq = (self.seq + 1) & 0xFFFF
        try:
            os.write(self.master, data)
        except OSError:
            pass

    def _hello(self, ptype):
        self._send(ptype, version=self.version, fw_major=1, fw_minor=0, fw_patch=0, board_id=self.board_id,
                   mode=P.MODE_CODE[self.mode], reset_cause=0)

    def _status(self):
        s, t = self.rc if self.rc is not None else (0, 0)
        flags = (P.FLAG_RC_LOST if self.rc is None else 0) | (0 if self.session else P.FLAG_NO_SESSION)
        self._send(P.STATUS, mode=P.MODE_CODE[self.mode], flags=flags, rc_steering_us=s, rc_throttle_us=t,
                   rc_aux_us=self.aux, rc_intent_us=self.intent, out_steering_us=1500, out_throttle_us=1500,
                   last_cmd_seq=0, rx_ok=0, rx_bad_crc=0, rx_bad_frame=0, rx_stale=0, rx_rejected=0, uptime_ms=0)

    def _handle(self, pk: P.Packet):
        self.packets.append(pk)
        if pk.type == P.HELLO:
            self.session = pk.version == self.version
            self.mode = "manual"
            self._hello(P.HELLO_ACK)
        elif pk.type == P.MODE_REQUEST:
            ok = self.accept and self.session
            if ok:
                self.mode = P.mode_name(pk.mode)
            self._send(P.MODE_ACK, mode=P.MODE_CODE[self.mode], requested=pk.mode, accepted=int(ok),
                       reason=0 if ok else 1, request_seq=pk.seq)
        if self.pull_after_cmds is not None and self.count("CMD") >= self.pull_after_cmds:
            self.pull()

    def _run(self):
        next_status = time.monotonic()
        while not self.stop.is_set() and not self.pulled.is_set():
            now = time.monotonic()
            if self.streaming.is_set() and now >= next_status:
                self._status()
                next_status = now + 0.02
            r, _, _ = select.select([self.master], [], [], 0.005)
            if r and not self.deaf.is_set():
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    data = b""
                for pk in self.decoder.feed(data):
                    self._handle(pk)
                    if self.pulled.is_set():
                        return
        if not self.pulled.is_set():  # drain what the host wrote last
            end = time.monotonic() + 0.3
            while time.monotonic() < end:
                r, _, _ = select.select([self.master], [], [], 0.02)
                if r:
                    for pk in self.decoder.feed(os.read(self.master, 4096)):
                        self.packets.append(pk)

    # --- the test's side ----------------------------------------------------------------------------
    def reset(self):
        """The board resets (a brown-out, the watchdog): manual, no session, a BOOT packet."""
        self.mode, self.session = "manual", False
        with self.lock:
            self.seq = 0
        self._hello(P.BOOT)

    def pull(self):
        if not self.pulled.is_set():
            self.pulled.set()
            os.close(self.master)

    @staticmethod
    def describe(pk: P.Packet) -> str:
        if pk.type == P.COMMAND:
            tag = "FS" if pk.flags & P.CMD_HOST_FAILSAFE else "CMD"
            return f"{tag} {P.mode_name(pk.mode)} {pk.steering_us} {pk.throttle_us}"
        if pk.type == P.MODE_REQUEST:
            return f"MODE {P.mode_name(pk.mode)}"
        return pk.name

    def all_lines(self) -> list[str]:
        return [self.describe(p) for p in list(self.packets)]

    def lines(self) -> list[str]:
        """The host's packets, without the handshake's HELLOs and its watchdog's neutral commands (FS: they
        come when a loaded test host stalls; the tests that want them read `all_lines`)."""
        return [x for x in self.all_lines() if x != "HELLO" and not x.startswith("FS ")]

    def count(self, prefix: str) -> int:
        return sum(1 for x in self.all_lines() if x.startswith(prefix))

    def wait(self, cond, timeout=30.0) -> bool:
        end = time.monotonic() + timeout
        while not cond() and time.monotonic() < end:
            time.sleep(0.01)
        return cond()

    def close(self):
        if self.stop.is_set():
            return
        self.stop.set()
        self.thread.join(5)
        if not self.pulled.is_set():
            os.close(self.master)
        os.close(self.slave)

"""The board protocol (docs/protocol.md): COBS-framed binary packets with a CRC-16 and a sequence number.

Torch-free (stdlib, `cobs`): the car imports it, and so do the tests' board emulator and the simavr tests.

A packet on the wire is ``COBS(type | seq | payload | crc) 0x00``:

- ``type``: one byte (`HELLO`, `COMMAND`, ... below); host -> board types are < 0x80, board -> host >= 0x80;
- ``seq``: uint16 little-endian, +1 per packet sent by that side (wraps); the receiver drops a packet whose
  seq is not newer than the last one it accepted (a replayed or out-of-order packet), except ``HELLO``,
  which starts a session;
- ``payload``: the type's fields, little-endian, fixed length per type;
- ``crc``: CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF; `binascii.crc_hqx`) over type, seq and payload,
  uint16 little-endian.

`encode` and `Decoder` are the whole codec; `Decoder.feed(bytes)` yields `Packet`s and counts what it
drops (``bad_frame``: not COBS, too short, an unknown type or the wrong length; ``bad_crc``).
"""
from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass, field

from cobs import cobs

PROTOCOL_VERSION = 2  # 2: STATUS carries rc_intent_us (the transmitter's intent channel, D3)
MAX_PACKET = 48  # bytes before COBS (the firmware's buffer)

# host -> board
HELLO = 0x01
COMMAND = 0x02
MODE_REQUEST = 0x03
HEARTBEAT = 0x04
# board -> host
BOOT = 0x80
HELLO_ACK = 0x81
STATUS = 0x82
MODE_ACK = 0x83

MODES = ("manual", "recording", "autonomous")
MODE_CODE = {m: i for i, m in enumerate(MODES)}

# COMMAND flags
CMD_HOST_FAILSAFE = 0x01  # sent by the host's stall watchdog (neutral throttle), not by the loop

# STATUS fault flags
FLAG_FAILSAFE = 0x01  # autonomous, no valid command for 250 ms: neutral throttle
FLAG_RC_OVERRIDE = 0x02  # autonomous, the transmitter's throttle off neutral: the receiver drives
FLAG_RC_LOST = 0x04  # no receiver pulse for 100 ms on steering or throttle
FLAG_HOST_SILENT = 0x08  # no valid host packet for 500 ms
FLAG_NO_SESSION = 0x10  # no HELLO since the reset
FLAG_WATCHDOG_RESET = 0x20  # the last reset was the watchdog's
FLAG_NAMES = {FLAG_FAILSAFE: "failsafe", FLAG_RC_OVERRIDE: "rc_override", FLAG_RC_LOST: "rc_lost",
              FLAG_HOST_SILENT: "host_silent", FLAG_NO_SESSION: "no_session", FLAG_WATCHDOG_RESET: "watchdog_reset"}

# MODE_ACK refusal reasons
REASONS = {0: "accepted", 1: "the transmitter's throttle is off neutral", 2: "no receiver signal",
           3: "no session (HELLO first)", 4: "unknown mode"}

# payload layouts (struct, little-endian) per type
LAYOUT = {
    HELLO: "<BHH",  # protocol version, throttle neutral us, steering centre us
    COMMAND: "<BBHH",  # mode, flags, steering us, throttle us
    MODE_REQUEST: "<B",  # mode
    HEARTBEAT: "<",
    BOOT: "<BBBBIBB",  # protocol version, firmware major, minor, patch, board id, mode, reset cause (MCUSR)
    HELLO_ACK: "<BBBBIBB",
    STATUS: "<BBHHHHHHHHHHHHI",  # mode, flags, rc steering/throttle/aux/intent us, out steering/throttle us,
    # last command seq, rx ok, rx bad crc, rx bad frame, rx stale, rx rejected, uptime ms
    MODE_ACK: "<BBBBH",  # mode now, mode requested, accepted, reason, the request's seq
}
FIELDS = {
    HELLO: ("version", "neutral_us", "center_us"),
    COMMAND: ("mode", "flags", "steering_us", "throttle_us"),
    MODE_REQUEST: ("mode",),
    HEARTBEAT: (),
    BOOT: ("version", "fw_major", "fw_minor", "fw_patch", "board_id", "mode", "reset_cause"),
    HELLO_ACK: ("version", "fw_major", "fw_minor", "fw_patch", "board_id", "mode", "reset_cause"),
    STATUS: ("mode", "flags", "rc_steering_us", "rc_throttle_us", "rc_aux_us", "rc_intent_us", "out_steering_us",
             "out_throttle_us", "last_cmd_seq", "rx_ok", "rx_bad_crc", "rx_bad_frame", "rx_stale", "rx_rejected",
             "uptime_ms"),
    MODE_ACK: ("mode", "requested", "accepted", "reason", "request_seq"),
}
NAMES = {HELLO: "HELLO", COMMAND: "COMMAND", MODE_REQUEST: "MODE_REQUEST", HEARTBEAT: "HEARTBEAT", BOOT: "BOOT",
         HELLO_ACK: "HELLO_ACK", STATUS: "STATUS", MODE_ACK: "MODE_ACK"}


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (the firmware's `_crc_xmodem_update` from 0xFFFF)."""
    return binascii.crc_hqx(data, 0xFFFF)


@dataclass
class Packet:
    type: int
    seq: int
    fields: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return NAMES.get(self.type, f"0x{self.type:02x}")

    def __getattr__(self, key):
        try:
            return self.__dict__["fields"][key]
        except KeyError:
            raise AttributeError(key) from None


def pack(ptype: int, seq: int, **values) -> bytes:
    """The raw packet (before COBS): type, seq, payload, crc."""
    body = struct.pack("<BH", ptype, seq & 0xFFFF) + struct.pack(LAYOUT[ptype], *(values[k] for k in FIELDS[ptype]))
    return body + struct.pack("<H", crc16(body))


def frame(raw: bytes) -> bytes:
    """COBS-encode a raw packet and add the 0x00 delimiter."""
    return cobs.encode(raw) + b"\x00"


def encode(ptype: int, seq: int, **values) -> bytes:
    """One packet as it goes on the wire."""
    return frame(pack(ptype, seq, **values))


def unpack(raw: bytes) -> Packet:
    """A raw (COBS-decoded) packet -> `Packet`; ValueError('frame' | 'crc') when it is not one."""
    if len(raw) < 5:
        raise ValueError("frame")
    body, (crc,) = raw[:-2], struct.unpack("<H", raw[-2:])
    ptype, seq = struct.unpack("<BH", body[:3])
    layout = LAYOUT.get(ptype)
    if crc16(body) != crc:
        raise ValueError("crc")
    if layout is None or struct.calcsize(layout) != len(body) - 3:
        raise ValueError("frame")
    return Packet(ptype, seq, dict(zip(FIELDS[ptype], struct.unpack(layout, body[3:]))))


def newer(seq: int, last: int | None) -> bool:
    """Whether `seq` comes after `last` in the 16-bit sequence space (half the space ahead)."""
    return last is None or 0 < ((seq - last) & 0xFFFF) < 0x8000


class Decoder:
    """Splits a byte stream at 0x00 and decodes each frame; counts what it drops."""

    def __init__(self):
        self.buf = bytearray()
        self.bad_frame = 0
        self.bad_crc = 0

    def feed(self, data: bytes) -> list[Packet]:
        self.buf += data
        out = []
        while True:
            i = self.buf.find(0)
            if i < 0:
                break
            chunk, self.buf = bytes(self.buf[:i]), self.buf[i + 1:]
            if not chunk:
                continue
            try:
                out.append(unpack(cobs.decode(chunk)))
            except cobs.DecodeError:
                self.bad_frame += 1
            except ValueError as e:
                if str(e) == "crc":
                    self.bad_crc += 1
                else:
                    self.bad_frame += 1
        if len(self.buf) > 4 * MAX_PACKET:  # garbage without delimiters
            self.buf.clear()
            self.bad_frame += 1
        return out


def mode_name(code: int) -> str:
    return MODES[code] if 0 <= code < len(MODES) else f"mode#{code}"


def flag_names(flags: int) -> list[str]:
    return [n for bit, n in FLAG_NAMES.items() if flags & bit]

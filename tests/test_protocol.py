"""The board protocol's codec (hmt_core.drive.protocol, docs/protocol.md): framing, CRC, sequence numbers,
and that the firmware's header (firmware/src/protocol.h) says the same numbers."""
import random
import re
from pathlib import Path

import pytest
from cobs import cobs

from hmt_core.drive import protocol as P

HEADER = Path(__file__).resolve().parents[1] / "firmware" / "src" / "protocol.h"

EXAMPLES = {
    P.HELLO: dict(version=1, neutral_us=1500, center_us=1520),
    P.COMMAND: dict(mode=2, flags=0, steering_us=1733, throttle_us=1650),
    P.MODE_REQUEST: dict(mode=1),
    P.HEARTBEAT: {},
    P.BOOT: dict(version=1, fw_major=1, fw_minor=0, fw_patch=0, board_id=0xDEADBEEF, mode=0, reset_cause=1),
    P.HELLO_ACK: dict(version=1, fw_major=1, fw_minor=2, fw_patch=3, board_id=1, mode=0, reset_cause=0),
    P.STATUS: dict(mode=2, flags=P.FLAG_FAILSAFE | P.FLAG_RC_LOST, rc_steering_us=0, rc_throttle_us=0, rc_aux_us=1900,
                   rc_intent_us=1100, out_steering_us=1600, out_throttle_us=1500, last_cmd_seq=65535, rx_ok=10,
                   rx_bad_crc=1, rx_bad_frame=2, rx_stale=3, rx_rejected=4, uptime_ms=123456),
    P.MODE_ACK: dict(mode=0, requested=2, accepted=0, reason=1, request_seq=7),
}


def test_crc_is_ccitt_false():
    assert P.crc16(b"123456789") == 0x29B1  # the catalogue's check value of CRC-16/CCITT-FALSE


@pytest.mark.parametrize("ptype", sorted(EXAMPLES))
def test_every_packet_round_trips_and_has_one_zero(ptype):
    wire = P.encode(ptype, 0x1234, **EXAMPLES[ptype])
    assert wire.count(0) == 1 and wire.endswith(b"\x00")  # COBS: the delimiter is the only zero
    (pk,) = P.Decoder().feed(wire)
    assert (pk.type, pk.seq, pk.fields) == (ptype, 0x1234, EXAMPLES[ptype])
    assert len(cobs.decode(wire[:-1])) <= P.MAX_PACKET


def test_a_stream_in_random_pieces_and_the_damage_counted():
    rng = random.Random(1)
    good = [P.encode(P.COMMAND, i, **EXAMPLES[P.COMMAND]) for i in range(50)]
    flipped = bytearray(P.pack(P.COMMAND, 50, **EXAMPLES[P.COMMAND]))
    flipped[4] ^= 0x10
    unknown = P.pack(P.COMMAND, 51, **EXAMPLES[P.COMMAND])
    unknown = bytes([0x7E]) + unknown[1:-2]
    unknown += P.crc16(unknown).to_bytes(2, "little")
    short = P.pack(P.HELLO, 52, **EXAMPLES[P.HELLO])[:-3]
    stream = b"".join(good[:25]) + P.frame(bytes(flipped)) + P.encode(P.COMMAND, 53, **EXAMPLES[P.COMMAND])[:-5] \
        + b"\x00" + P.frame(unknown) + P.frame(short + P.crc16(short).to_bytes(2, "little")) + b"\x00\x00" \
        + b"".join(good[25:])
    d, got, i = P.Decoder(), [], 0
    while i < len(stream):
        n = rng.randint(1, 17)
        got += d.feed(stream[i:i + n])
        i += n
    assert [p.seq for p in got] == list(range(50))
    assert (d.bad_crc, d.bad_frame) == (1, 3)  # the flipped bit; the truncated, the unknown type, the short one


def test_garbage_without_delimiters_is_dropped():
    d = P.Decoder()
    assert d.feed(bytes(range(1, 256)) * 2) == [] and d.bad_frame == 1 and not d.buf
    assert [p.seq for p in d.feed(P.encode(P.HEARTBEAT, 9))] == [9]


def test_sequence_numbers_wrap():
    assert P.newer(1, None) and P.newer(1, 0) and P.newer(0, 0xFFFF) and P.newer(0x7FFF, 0)
    assert not P.newer(0, 0) and not P.newer(0xFFFF, 0) and not P.newer(0x8000, 0)


def test_the_firmware_header_says_the_same_numbers():
    defs = dict(re.findall(r"#define\s+(\w+)\s+(0x[0-9A-Fa-f]+|\d+)", HEADER.read_text()))
    num = {k: int(v, 0) for k, v in defs.items()}
    for name in ("HELLO", "COMMAND", "MODE_REQUEST", "HEARTBEAT", "BOOT", "HELLO_ACK", "STATUS", "MODE_ACK"):
        assert num[f"PKT_{name}"] == getattr(P, name), name
    for name in ("FAILSAFE", "RC_OVERRIDE", "RC_LOST", "HOST_SILENT", "NO_SESSION", "WATCHDOG_RESET"):
        assert num[f"FLAG_{name}"] == getattr(P, f"FLAG_{name}"), name
    assert [num["MODE_MANUAL"], num["MODE_RECORDING"], num["MODE_AUTONOMOUS"]] == [P.MODE_CODE[m] for m in P.MODES]
    assert num["PROTOCOL_VERSION"] == P.PROTOCOL_VERSION and num["MAX_PACKET"] == P.MAX_PACKET
    reasons = {num[k]: k for k in num if k.startswith("REASON_")}
    assert sorted(reasons) == sorted(P.REASONS)

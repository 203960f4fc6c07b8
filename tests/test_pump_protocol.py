"""Pump link framing (protocols/pump.py): round trips, a strict decoder, resync, fuzz."""

from __future__ import annotations

import binascii
import math
import random
import struct
from pathlib import Path

import pytest

from protocols import pump as proto
from protocols.pump import MsgType

MESSAGES = [
    proto.Setpoint(19.0, -5.0),
    proto.Setpoint(0.0, 0.0),
    proto.Setpoint(proto.PRESSURE_MAX_KPA, proto.PRESSURE_MIN_KPA),
    proto.Heartbeat(),
    proto.Vent(),
    proto.ResetFault(),
    proto.Telemetry(2**32 - 1, 18.77, -4.8, 19.0, -5.0, proto.Flags(0)),
    proto.Telemetry(
        0, 0.01, -0.01, 0.0, 0.0, proto.Flags.HOST_TIMEOUT_VENTED | proto.Flags.VENTING
    ),
    proto.Ack(65535, proto.AckResult.OK),
    proto.Ack(0, proto.AckResult.DUPLICATE),
    proto.Nack(1234, proto.NackReason.ABOVE_CEILING),
    proto.Nack(7, proto.NackReason.MALFORMED),
    proto.Nack(8, proto.NackReason.STALE),
]


def good(sequence: int = 42) -> bytes:
    return proto.encode(proto.Setpoint(12.34, -6.5), sequence)


@pytest.mark.parametrize("message", MESSAGES, ids=lambda m: type(m).__name__)
@pytest.mark.parametrize("sequence", [0, 1, 0x1234, 0xFFFF])
def test_every_message_round_trips(message: proto.Message, sequence: int) -> None:
    wire = proto.encode(message, sequence)
    assert wire.endswith(b"\x00") and wire.count(0) == 1
    assert len(wire) - 1 <= proto.MAX_ENCODED_BYTES
    frame = proto.decode(wire[:-1])
    assert frame.sequence == sequence
    assert frame.message == message
    assert [f.message for f in proto.FrameDecoder().feed(wire)] == [message]


def test_pressures_are_fixed_point_tens_of_pascals() -> None:
    frame = proto.decode(proto.encode(proto.Setpoint(19.004, -5.006), 1)[:-1])
    assert frame.message == proto.Setpoint(19.0, -5.01)
    for bad in (math.nan, math.inf, 400.0, -400.0):
        with pytest.raises(ValueError):
            proto.encode(proto.Setpoint(bad, 0.0), 1)


def _flip(raw: bytes, bit: int) -> bytes:
    data = bytearray(raw)
    data[bit // 8] ^= 1 << (bit % 8)
    return bytes(data)


RAW_SETPOINT = proto.raw_frame(MsgType.SETPOINT, 9, b"\x01\x02\x03\x04")
MALFORMED = {
    "bit flip in payload": (proto.stuff(_flip(RAW_SETPOINT, 6 * 8 + 3)), proto.CrcMismatchError),
    "bit flip in header": (proto.stuff(_flip(RAW_SETPOINT, 2 * 8)), proto.CrcMismatchError),
    "bit flip in crc": (
        proto.stuff(_flip(RAW_SETPOINT, len(RAW_SETPOINT) * 8 - 1)),
        proto.CrcMismatchError,
    ),
    "truncated by one byte": (proto.stuff(RAW_SETPOINT[:-1]), proto.CrcMismatchError),
    "truncated below a header": (proto.stuff(RAW_SETPOINT[:5]), proto.ShortFrameError),
    "single byte": (b"\x01\x00", proto.ShortFrameError),
    "length field too long": (
        proto.stuff(proto.raw_frame(MsgType.SETPOINT, 9, b"\x01\x02\x03\x04", length=5)),
        proto.LengthMismatchError,
    ),
    "length field too short": (
        proto.stuff(proto.raw_frame(MsgType.SETPOINT, 9, b"\x01\x02\x03\x04", length=3)),
        proto.LengthMismatchError,
    ),
    "bad cobs code": (b"\x09\x01\x01\x01\x00", proto.CobsError),
    "unknown type": (proto.stuff(proto.raw_frame(0x7F, 9, b"")), proto.UnknownTypeError),
    "wrong version": (
        proto.stuff(proto.raw_frame(MsgType.HEARTBEAT, 9, b"", version=proto.VERSION + 1)),
        proto.UnknownVersionError,
    ),
    "payload size wrong for type": (
        proto.stuff(proto.raw_frame(MsgType.SETPOINT, 9, b"\x01\x02\x03")),
        proto.PayloadSizeError,
    ),
    "payload on a heartbeat": (
        proto.stuff(proto.raw_frame(MsgType.HEARTBEAT, 9, b"\x01")),
        proto.PayloadSizeError,
    ),
    "oversize": (b"\x01" * 200 + b"\x00", proto.OversizeFrameError),
    "oversize valid cobs": (proto.stuff(bytes(range(1, 100))), proto.OversizeFrameError),
    "undefined ack code": (
        proto.stuff(proto.raw_frame(MsgType.ACK, 9, b"\x05\x00\x09")),
        proto.FieldError,
    ),
    "undefined nack reason": (
        proto.stuff(proto.raw_frame(MsgType.NACK, 9, b"\x05\x00\x00")),
        proto.FieldError,
    ),
    "reserved telemetry flag": (
        proto.stuff(proto.raw_frame(MsgType.TELEMETRY, 9, bytes(12) + b"\x00\x80")),
        proto.FieldError,
    ),
}


@pytest.mark.parametrize(("wire", "error"), list(MALFORMED.values()), ids=list(MALFORMED))
def test_malformed_frame_raises_its_error_and_decoder_resyncs(wire: bytes, error: type) -> None:
    decoder = proto.FrameDecoder()
    out = decoder.feed(wire + good(43))
    assert len(out) == 2, out
    assert type(out[0]) is error
    assert out[0].kind == error.kind and error.kind in str(out[0])
    assert isinstance(out[1], proto.Frame) and out[1].sequence == 43
    with pytest.raises(error):
        proto.decode(wire[:-1])


def test_errors_after_a_good_crc_carry_the_header() -> None:
    with pytest.raises(proto.UnknownTypeError) as info:
        proto.decode(proto.stuff(proto.raw_frame(0x7F, 777, b""))[:-1])
    assert info.value.sequence == 777 and info.value.msg_type == 0x7F
    with pytest.raises(proto.CrcMismatchError) as crc:
        proto.decode(MALFORMED["bit flip in payload"][0][:-1])
    assert crc.value.sequence is None


def test_each_side_accepts_only_the_other_sides_messages() -> None:
    host = proto.FrameDecoder(accept=proto.MCU_TO_HOST)
    mcu = proto.FrameDecoder(accept=proto.HOST_TO_MCU)
    setpoint, ack = good(), proto.encode(proto.Ack(1, proto.AckResult.OK), 2)
    assert isinstance(host.feed(setpoint)[0], proto.UnknownTypeError)
    assert isinstance(mcu.feed(ack)[0], proto.UnknownTypeError)
    assert isinstance(host.feed(ack)[0], proto.Frame)
    assert isinstance(mcu.feed(setpoint)[0], proto.Frame)


def test_every_single_bit_flip_is_caught() -> None:
    raw = proto.raw_frame(MsgType.TELEMETRY, 5, bytes(range(1, 15)))
    for bit in range(len(raw) * 8):
        with pytest.raises(proto.CrcMismatchError):
            proto.decode(proto.stuff(_flip(raw, bit))[:-1])


def test_stream_split_anywhere_and_leading_garbage() -> None:
    frames = [proto.encode(m, i) for i, m in enumerate(MESSAGES)]
    stream = b"\x17\x42\xff" + b"\x00\x00" + b"".join(frames)  # garbage, then empty frames
    decoder = proto.FrameDecoder()
    out: list = []
    for i in range(len(stream)):
        out += decoder.feed(stream[i : i + 1])
    assert isinstance(out[0], proto.FrameError)
    assert [f.message for f in out[1:]] == MESSAGES


def test_oversize_input_is_discarded_with_bounded_memory() -> None:
    decoder = proto.FrameDecoder()
    for _ in range(100):
        assert decoder.feed(b"\x01" * 1000) == []
    assert len(decoder._buf) <= proto.MAX_ENCODED_BYTES
    out = decoder.feed(b"\x00" + good(1))
    assert isinstance(out[0], proto.OversizeFrameError) and isinstance(out[1], proto.Frame)


def test_random_garbage_never_yields_a_frame() -> None:
    rng = random.Random(1234)
    decoder = proto.FrameDecoder()
    errors = 0
    for _ in range(4000):
        blob = bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 40)))
        for item in decoder.feed(blob.replace(b"\x00", b"") + b"\x00"):
            assert isinstance(item, proto.FrameError), item
            errors += 1
        # frames that decode as COBS and carry a plausible header: only the CRC stands between
        body = proto.HEADER.pack(1, MsgType.SETPOINT, 1, 4) + blob[:6].ljust(6, b"\x01")
        with pytest.raises(proto.FrameError):
            proto.decode(proto.stuff(body)[:-1])
    assert errors == 4000
    assert isinstance(decoder.feed(good(9))[0], proto.Frame)


DOC = Path(__file__).resolve().parents[1] / "docs" / "pump_protocol.md"


def _doc_hex(label: str) -> bytes:
    """The hex bytes on the doc's line that starts with ``label`` (in the worked example)."""
    for line in DOC.read_text().splitlines():
        if line.startswith(label):
            return bytes.fromhex(line[len(label) :].strip())
    raise AssertionError(f"{DOC.name}: no line starting {label!r}")


def test_the_worked_frame_in_the_doc_is_what_the_codec_sends() -> None:
    """Issue 12 item 16: the page's example, byte for byte, so the page cannot drift."""
    raw = proto.raw_frame(MsgType.SETPOINT, 0x1234, struct.pack("<hh", 1900, -500))
    assert _doc_hex("    decoded ") == raw
    assert _doc_hex("    crc     ") == raw[-2:]  # low byte first
    assert _doc_hex("    wire    ") == proto.encode(proto.Setpoint(19.0, -5.0), 0x1234)
    assert binascii.crc_hqx(b"123456789", 0xFFFF) == int(_doc_hex("    check   ").hex(), 16)
    assert f"(version {proto.VERSION})" in DOC.read_text().splitlines()[0]


def test_version_2_has_the_stale_reason() -> None:
    """Item 15 added NACK reason 6 (STALE): a wire change, so the version moved to 2."""
    assert proto.VERSION == 2
    assert proto.decode(proto.encode(proto.Nack(3, proto.NackReason.STALE), 9)[:-1]).message == (
        proto.Nack(3, proto.NackReason.STALE)
    )

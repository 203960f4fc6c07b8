"""The firmware's portable protocol core (firmware/pump/pump_proto.c, pump_core.c) built
natively and driven through ctypes: the same frame vectors as the Python codec
(tests/test_pump_protocol.py), a bounded fuzz (10^5 random and mutated frames) that must agree
with the codec and accept nothing corrupt, and the MCU-side decisions of docs/pump_protocol.md."""

from __future__ import annotations

import ctypes
import random
import struct

import pytest

from protocols import pump as proto
from protocols.pump import MsgType
from tests.firmware_build import native_core
from tests.test_pump_protocol import MALFORMED, MESSAGES

F = proto.Flags
R = proto.NackReason
KINDS = {
    0: "ok",
    1: "cobs",
    2: "short",
    3: "oversize",
    4: "crc",
    5: "version",
    6: "length",
    7: "type",
    8: "payload_size",
    9: "field",
}
SIDE = {proto.HOST_TO_MCU: 0, proto.MCU_TO_HOST: 1}
#: the core's limits in the tests (wire units): 40 / -10 kPa setpoints, 45 / -12 kPa trips
LIMITS = (4000, -1000, 4500, -1200)
HOST_TIMEOUT_MS = 250
MAX_PRESSURE_S = 60
IDENTITY = proto.Identity(
    protocol_minor=proto.PROTOCOL_MINOR,
    reset_cause=proto.ResetCause.WATCHDOG,
    firmware_version=0x0100,
    build_id=0x12345678,
    gripper_ceiling_kpa=40.0,
    vacuum_limit_kpa=-10.0,
    overpressure_trip_kpa=45.0,
    vacuum_trip_kpa=-12.0,
    host_timeout_ms=HOST_TIMEOUT_MS,
    max_pressure_time_s=MAX_PRESSURE_S,
    telemetry_period_ms=20,
    limits_default=False,
)


class Core:
    """The native build of the core behind its shim (firmware/pump/native_shim.c)."""

    def __init__(self) -> None:
        lib = ctypes.CDLL(str(native_core()))
        u8p = ctypes.POINTER(ctypes.c_uint8)
        lib.shim_init.argtypes = [
            ctypes.POINTER(ctypes.c_int16),
            ctypes.c_uint16,
            ctypes.c_uint16,
            ctypes.c_uint32,
        ]
        lib.shim_rx.argtypes = [ctypes.c_char_p, ctypes.c_uint, ctypes.c_uint32]
        lib.shim_tick.argtypes = [ctypes.c_uint32, ctypes.c_int16, ctypes.c_int16, ctypes.c_int]
        lib.shim_telemetry.argtypes = [ctypes.c_uint32]
        lib.shim_take.argtypes = [u8p, ctypes.c_uint]
        lib.shim_take.restype = ctypes.c_uint
        lib.shim_rejected.restype = ctypes.c_uint
        lib.shim_rx_frames.restype = ctypes.c_uint
        lib.shim_decode.argtypes = [
            ctypes.c_char_p,
            ctypes.c_uint,
            ctypes.c_int,
            u8p,
            ctypes.POINTER(ctypes.c_uint16),
            u8p,
            u8p,
        ]
        lib.shim_encode.argtypes = [
            ctypes.c_uint8,
            ctypes.c_uint16,
            ctypes.c_char_p,
            ctypes.c_uint8,
            u8p,
        ]
        lib.shim_encode.restype = ctypes.c_uint
        lib.shim_crc16.argtypes = [ctypes.c_char_p, ctypes.c_uint]
        lib.shim_crc16.restype = ctypes.c_uint16
        self.lib = lib
        self._type, self._seq, self._len = ctypes.c_uint8(), ctypes.c_uint16(), ctypes.c_uint8()
        self._payload = (ctypes.c_uint8 * 64)()
        self._out = (ctypes.c_uint8 * 8192)()
        self.decoder = proto.FrameDecoder(accept=proto.MCU_TO_HOST)

    def boot(self, now_ms: int = 0) -> None:
        self.lib.shim_init((ctypes.c_int16 * 4)(*LIMITS), HOST_TIMEOUT_MS, MAX_PRESSURE_S, now_ms)
        self.decoder = proto.FrameDecoder(accept=proto.MCU_TO_HOST)

    def decode(self, encoded: bytes, side: int) -> tuple[str, int, int, bytes]:
        r = self.lib.shim_decode(
            encoded,
            len(encoded),
            side,
            ctypes.byref(self._type),
            ctypes.byref(self._seq),
            self._payload,
            ctypes.byref(self._len),
        )
        return KINDS[r], self._type.value, self._seq.value, bytes(self._payload[: self._len.value])

    def encode(self, msg_type: int, sequence: int, payload: bytes) -> bytes:
        n = self.lib.shim_encode(msg_type, sequence, payload, len(payload), self._out)
        return bytes(self._out[:n])

    def rx(self, data: bytes, now_ms: int = 0) -> list[proto.Frame]:
        self.lib.shim_rx(data, len(data), now_ms)
        return self.take()

    def take(self) -> list[proto.Frame]:
        n = self.lib.shim_take(self._out, len(self._out))
        frames = self.decoder.feed(bytes(self._out[:n]))
        assert all(isinstance(f, proto.Frame) for f in frames), frames
        return [f for f in frames if isinstance(f, proto.Frame)]

    def send(self, message: proto.Message, sequence: int, now_ms: int = 0) -> proto.Message:
        """A command and its one answer."""
        replies = self.rx(proto.encode(message, sequence), now_ms)
        assert len(replies) == 1, replies
        return replies[0].message

    def tick(self, now_ms: int, gripper: int = 0, sensor: int = 0, fault: bool = False) -> None:
        self.lib.shim_tick(now_ms, gripper, sensor, int(fault))

    def telemetry(self, now_ms: int) -> proto.Telemetry:
        self.lib.shim_telemetry(now_ms)
        (frame,) = self.take()
        assert isinstance(frame.message, proto.Telemetry)
        return frame.message


@pytest.fixture(scope="module")
def core() -> Core:
    return Core()


def ack(seq: int, result: proto.AckResult = proto.AckResult.OK) -> proto.Ack:
    return proto.Ack(seq, result)


def nack(seq: int, reason: proto.NackReason) -> proto.Nack:
    return proto.Nack(seq, reason)


# --- the codec's vectors ------------------------------------------------------------------
def test_crc_check_value_and_the_docs_worked_frame(core: Core) -> None:
    assert core.lib.shim_crc16(b"123456789", 9) == 0x29B1
    wire = core.encode(MsgType.SETPOINT, 0x1234, struct.pack("<hh", 1900, -500))
    assert wire.hex(" ") == "06 02 01 34 12 04 07 6c 07 0c fe d4 14 00"


@pytest.mark.parametrize("message", [*MESSAGES, IDENTITY], ids=lambda m: type(m).__name__)
@pytest.mark.parametrize("sequence", [0, 1, 0x1234, 0xFFFF])
def test_every_message_encodes_and_decodes_as_the_codec(
    core: Core, message: proto.Message, sequence: int
) -> None:
    wire = proto.encode(message, sequence)
    frame = proto.decode(wire[:-1])
    msg_type = wire_type(wire)
    payload = proto.cobs.decode(wire[:-1])[6:-2]
    assert core.encode(msg_type, sequence, payload) == wire
    side = 0 if MsgType(msg_type) in proto.HOST_TO_MCU else 1
    assert core.decode(wire[:-1], side) == ("ok", msg_type, frame.sequence, payload)
    assert core.decode(wire[:-1], 1 - side)[0] == "type"  # a side accepts only the other's


def wire_type(wire: bytes) -> int:
    return proto.cobs.decode(wire[:-1])[1]


@pytest.mark.parametrize(("wire", "error"), list(MALFORMED.values()), ids=list(MALFORMED))
def test_malformed_vectors_are_rejected_for_the_codecs_reason(
    core: Core, wire: bytes, error: type[proto.FrameError]
) -> None:
    kinds = {core.decode(wire[:-1], side)[0] for side in SIDE.values()}
    for accept, side in SIDE.items():  # each side's verdict is the codec's for that side
        assert core.decode(wire[:-1], side)[0] == _codec(wire[:-1], accept)
    assert error.kind in kinds  # and the side that takes the type finds the codec's fault


def test_the_core_resyncs_after_each_malformed_vector(core: Core) -> None:
    """A bad frame costs exactly that frame: the next command after it is answered."""
    core.boot()
    seq = 100
    for wire, _error in MALFORMED.values():
        replies = core.rx(wire + proto.encode(proto.Vent(), seq))
        assert replies[-1].message == ack(seq)
        seq += 1


# --- fuzz -----------------------------------------------------------------------------------
def _valid(rng: random.Random) -> bytes:
    kind = rng.choice([m for m in MESSAGES] + [IDENTITY])
    return proto.encode(kind, rng.randrange(65536))[:-1]


def _mutate(rng: random.Random, encoded: bytes) -> bytes:
    data = bytearray(encoded)
    for _ in range(rng.randint(1, 3)):
        op = rng.randrange(5)
        i = rng.randrange(len(data)) if data else 0
        if op == 0 and data:
            data[i] ^= 1 << rng.randrange(8)
        elif op == 1 and data:
            data[i] = rng.randrange(256)
        elif op == 2:
            data.insert(i, rng.randrange(256))
        elif op == 3 and data:
            del data[i]
        else:
            data = data[: rng.randrange(len(data) + 1)]
    return bytes(data)


def _lying_header(rng: random.Random) -> bytes:
    """A good CRC over a random header: exercises every check after the CRC."""
    msg_type = rng.choice([*[int(t) for t in MsgType], rng.randrange(256)])
    size = proto.PAYLOAD_SIZE.get(MsgType(msg_type), 4) if msg_type in set(MsgType) else 4
    n = size if rng.random() < 0.6 else rng.randrange(0, 30)
    payload = bytes(rng.randrange(256) for _ in range(n))
    version = proto.VERSION if rng.random() < 0.9 else rng.randrange(256)
    length = n if rng.random() < 0.9 else rng.randrange(65536)
    raw = proto.raw_frame(msg_type, rng.randrange(65536), payload, version=version, length=length)
    return proto.stuff(raw)[:-1]


def fuzz_frames(n: int, seed: int) -> list[bytes]:
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        r = rng.random()
        if r < 0.2:
            out.append(bytes(rng.randrange(256) for _ in range(rng.randrange(0, 80))))
        elif r < 0.6:
            out.append(_mutate(rng, _valid(rng)))
        elif r < 0.85:
            out.append(_lying_header(rng))
        else:
            out.append(_valid(rng))
    return out


def _codec(encoded: bytes, accept: frozenset[MsgType]) -> str:
    try:
        proto.decode(encoded, accept)
    except proto.FrameError as exc:
        return exc.kind
    return "ok"


FUZZ_FRAMES = 100_000


def test_fuzz_agrees_with_the_codec_and_accepts_nothing_corrupt(core: Core) -> None:
    frames = fuzz_frames(FUZZ_FRAMES, seed=16)
    accepted = {0: 0, 1: 0}
    for encoded in frames:
        for accept, side in SIDE.items():
            kind, msg_type, seq, payload = core.decode(encoded, side)
            assert kind == _codec(encoded, accept), encoded.hex()
            if kind == "ok":
                accepted[side] += 1
                # byte-identical to the frame a valid sender would write for it
                assert core.encode(msg_type, seq, payload) == encoded + b"\x00", encoded.hex()
    assert accepted[0] > 1000 and accepted[1] > 1000  # the run reached the accepting paths


def test_a_fuzzed_stream_through_the_mcu_state_machine(core: Core) -> None:
    """The byte stream (frames split at every 0x00 they contain) fed to the MCU's receive path:
    it decodes exactly what the codec's streaming decoder accepts and counts every rejection."""
    frames = fuzz_frames(20_000, seed=17)
    stream = b"\x00".join(frames) + b"\x00"
    reference = proto.FrameDecoder(accept=proto.HOST_TO_MCU)
    reference.feed(stream)
    core.boot()
    for i in range(0, len(stream), 4096):  # answers are drained between chunks
        core.lib.shim_rx(stream[i : i + 4096], len(stream[i : i + 4096]), 0)
        core.lib.shim_take(core._out, len(core._out))
    assert core.lib.shim_rx_frames() == reference.accepted
    assert core.lib.shim_rejected() == reference.rejected_total


# --- the MCU-side decisions (docs/pump_protocol.md) ---------------------------------------------
def test_boot_state_and_identity(core: Core) -> None:
    core.boot()
    (delimiter_only,) = [core.lib.shim_take(core._out, 16)]  # the lone 0x00 of a start
    assert delimiter_only == 1 and core._out[0] == 0
    first = core.telemetry(0)
    assert first.flags == F.HOST_TIMEOUT_VENTED | F.VENTING
    assert (first.gripper_setpoint_kpa, first.sensor_setpoint_kpa) == (0.0, 0.0)
    assert core.send(proto.Setpoint(10.0, -2.0), 7) == nack(7, R.FAULT_LATCHED)
    assert core.send(proto.Identify(), 7) == IDENTITY  # not sequence-checked, no state
    assert core.send(proto.ResetFault(), 8) == ack(8)
    assert core.telemetry(1).flags == F.VENTING  # vents stay open, setpoints 0
    assert core.send(proto.Setpoint(10.0, -2.0), 9) == ack(9)
    tel = core.telemetry(2)
    assert tel.flags == F(0) and tel.gripper_setpoint_kpa == 10.0


def test_order_of_reasons_duplicates_and_the_newer_rule(core: Core) -> None:
    core.boot()
    assert core.send(proto.ResetFault(), 10) == ack(10)
    assert core.send(proto.Setpoint(50.0, 1.0), 11) == nack(11, R.ABOVE_CEILING)
    assert core.send(proto.Setpoint(-1.0, -20.0), 12) == nack(12, R.BEYOND_VACUUM_LIMIT)
    assert core.send(proto.Setpoint(-1.0, 0.0), 13) == nack(13, R.OUT_OF_RANGE)
    assert core.telemetry(0).flags & F.CEILING_HIT
    assert core.send(proto.Setpoint(-1.0, 0.0), 13) == nack(13, R.OUT_OF_RANGE)  # the same NACK
    assert core.send(proto.Setpoint(0.0, 0.0), 14) == ack(14)
    assert core.telemetry(0).flags == F(0)  # 0 / 0 closes the vents
    assert core.send(proto.Setpoint(19.0, -5.0), 15) == ack(15)
    assert core.send(proto.Setpoint(19.0, -5.0), 15) == ack(15, proto.AckResult.DUPLICATE)
    assert core.send(proto.Vent(), 16) == ack(16)
    assert core.send(proto.Setpoint(19.0, -5.0), 15) == nack(15, R.STALE)  # a replay
    assert core.telemetry(0).flags == F.VENTING  # ... never undoes the newer vent
    assert core.rx(proto.encode(proto.Heartbeat(), 17)) == []  # no answer, no window move
    assert core.send(proto.Setpoint(19.0, -5.0), 17) == ack(17)
    assert core.send(proto.Setpoint(1.0, -1.0), 17 + 32768) == nack(17 + 32768, R.STALE)
    assert core.send(proto.Setpoint(1.0, -1.0), 17 + 32767) == ack(17 + 32767)
    assert core.send(proto.Setpoint(1.0, -1.0), 0xFFFF) == ack(0xFFFF)
    assert core.send(proto.Vent(), 0) == ack(0)  # 65535 -> 0 is newer
    bad_type = proto.stuff(proto.raw_frame(MsgType.TELEMETRY, 77, bytes(14)))
    assert core.rx(bad_type)[0].message == nack(77, R.MALFORMED)  # CRC good, frame not
    assert core.send(proto.Vent(), 1) == ack(1)  # the MALFORMED moved nothing


def test_host_silence_vents_and_rebases_the_sequence(core: Core) -> None:
    core.boot(now_ms=0)
    assert core.send(proto.ResetFault(), 500, now_ms=0) == ack(500)
    assert core.send(proto.Setpoint(19.0, -5.0), 501, now_ms=10) == ack(501)
    core.rx(b"\x05\x01\x02\x03\x04\x00", now_ms=200)  # corrupt: no sign of life
    core.tick(10 + HOST_TIMEOUT_MS, 1900, -500)
    assert core.telemetry(0).flags == F(0)
    core.tick(11 + HOST_TIMEOUT_MS, 1900, -500)
    tel = core.telemetry(0)
    assert tel.flags == F.HOST_TIMEOUT_VENTED | F.VENTING and tel.gripper_setpoint_kpa == 0.0
    assert core.send(proto.ResetFault(), 3, now_ms=300) == ack(3)  # behind 501: re-based


def test_trip_fault_and_max_time(core: Core) -> None:
    core.boot()
    core.send(proto.ResetFault(), 1)
    core.send(proto.Setpoint(40.0, -10.0), 2)
    core.tick(1, 4500, -1200)  # exactly at the levels: no trip
    assert core.telemetry(1).flags == F(0)
    core.tick(2, 4501, -1000)
    assert core.telemetry(2).flags == F.OVERPRESSURE_VENTED | F.VENTING
    core.send(proto.ResetFault(), 3)
    core.send(proto.Setpoint(19.0, -5.0), 4)
    core.tick(3, 1900, -500, fault=True)  # not a pressure: FAULT, not a trip
    assert core.telemetry(3).flags == F.FAULT | F.VENTING
    assert core.send(proto.Setpoint(19.0, -5.0), 5) == nack(5, R.FAULT_LATCHED)
    core.send(proto.ResetFault(), 6, now_ms=100)
    assert core.send(proto.Setpoint(19.0, -5.0), 7, now_ms=100) == ack(7)
    core.rx(proto.encode(proto.Heartbeat(), 8), now_ms=100 + MAX_PRESSURE_S * 1000 - 1)
    core.tick(100 + MAX_PRESSURE_S * 1000 - 1, 1900, -500)
    assert core.telemetry(0).flags == F(0)
    core.tick(100 + MAX_PRESSURE_S * 1000, 1900, -500)  # the host went quiet? no: it is fed
    assert core.telemetry(0).flags & F.MAX_TIME_VENTED

"""The pump link's wire format, shared by the host driver and the MCU emulator.

One frame = COBS(header + payload + CRC) + 0x00. Header: version u8, type u8, sequence u16 LE,
payload length u16 LE. CRC-16/CCITT-FALSE (``binascii.crc_hqx(data, 0xFFFF)``) over header +
payload, u16 LE. Pressures are fixed-point int16 in units of 0.01 kPa (10 Pa): exact on both
sides, no NaN or infinity can travel, and the range (+-327.67 kPa) is eight times the
gripper's burst pressure. The full specification is ``docs/pump_protocol.md``.

The decoder is strict: nothing is interpreted before the CRC has passed, and every malformed
frame raises a :class:`FrameError` subclass whose ``kind`` names what is wrong. The streaming
:class:`FrameDecoder` returns errors as values (it never raises on wire input), resumes at
the next 0x00, so one bad frame costs exactly that frame, and counts what it rejected per kind
(``FrameDecoder.rejected``). Sequence numbers are not judged here (a frame is valid on its
own); :func:`sequence_newer` is the shared wrap-around rule the receivers apply.
"""

from __future__ import annotations

import binascii
import collections
import enum
import math
import struct
from dataclasses import dataclass

from cobs import cobs

#: 2: NACK reason 6 STALE (the MCU applies only commands newer than its last one).
VERSION = 2
#: The minor version the IDENTITY message carries (a peer of the same VERSION and an older
#: minor answers IDENTIFY with NACK MALFORMED). 1: IDENTIFY / IDENTITY, flag MAX_TIME_VENTED.
PROTOCOL_MINOR = 1
HEADER = struct.Struct("<BBHH")  # version, type, sequence, payload length
CRC = struct.Struct("<H")
DELIMITER = b"\x00"
#: Largest decoded frame (header + payload + CRC) either side accepts: the MCU's receive
#: buffer. Longer input is discarded up to the next delimiter and reported as oversize.
MAX_FRAME_BYTES = 64
#: Largest COBS-encoded frame (without the delimiter) for MAX_FRAME_BYTES decoded bytes.
MAX_ENCODED_BYTES = MAX_FRAME_BYTES + MAX_FRAME_BYTES // 254 + 1
#: Sequence numbers are u16 and wrap; ``a`` is newer than ``b`` when it is ahead by less than
#: half the space (serial number arithmetic, RFC 1982).
SEQUENCE_MODULUS = 0x10000
KPA_PER_COUNT = 0.01
PRESSURE_MIN_KPA = -32768 * KPA_PER_COUNT
PRESSURE_MAX_KPA = 32767 * KPA_PER_COUNT


class MsgType(enum.IntEnum):
    # host -> MCU
    SETPOINT = 0x01
    HEARTBEAT = 0x02
    VENT = 0x03
    RESET_FAULT = 0x04
    IDENTIFY = 0x05
    # MCU -> host
    TELEMETRY = 0x81
    ACK = 0x82
    NACK = 0x83
    IDENTITY = 0x84


HOST_TO_MCU = frozenset(
    {MsgType.SETPOINT, MsgType.HEARTBEAT, MsgType.VENT, MsgType.RESET_FAULT, MsgType.IDENTIFY}
)
MCU_TO_HOST = frozenset({MsgType.TELEMETRY, MsgType.ACK, MsgType.NACK, MsgType.IDENTITY})
#: Commands the MCU answers with ACK or NACK (HEARTBEAT is answered by telemetry only).
COMMANDS = frozenset({MsgType.SETPOINT, MsgType.VENT, MsgType.RESET_FAULT})


class AckResult(enum.IntEnum):
    OK = 0  # applied
    DUPLICATE = 1  # same sequence as the last command: already applied, not applied again


class NackReason(enum.IntEnum):
    ABOVE_CEILING = 1  # gripper setpoint above the firmware ceiling
    BEYOND_VACUUM_LIMIT = 2  # sensor setpoint deeper than the firmware vacuum limit
    OUT_OF_RANGE = 3  # gripper setpoint < 0 or sensor setpoint > 0 (gauge)
    FAULT_LATCHED = 4  # a latched vent/fault: send RESET_FAULT first
    MALFORMED = 5  # CRC was good but the frame was not a valid host->MCU message
    STALE = 6  # sequence not newer than the last command answered (a replay): not applied


class Flags(enum.IntFlag):
    OVERPRESSURE_VENTED = 0x01  # latched: a measured pressure passed the trip level
    HOST_TIMEOUT_VENTED = 0x02  # latched: no valid host frame for host_timeout_s
    FAULT = 0x04  # latched: a sensor reading outside its range, a failed self-check
    VENTING = 0x08  # vent valves open now (any reason, including VENT)
    CEILING_HIT = 0x10  # the newest setpoint was rejected for a limit (until one is accepted)
    MAX_TIME_VENTED = 0x20  # latched: a non-zero setpoint held longer than the firmware allows


class ResetCause(enum.IntFlag):
    """Why the MCU last started (the ATmega328P's MCUSR bits, IDENTITY)."""

    POWER_ON = 0x01
    EXTERNAL = 0x02
    BROWN_OUT = 0x04
    WATCHDOG = 0x08


LATCHED = (
    Flags.OVERPRESSURE_VENTED | Flags.HOST_TIMEOUT_VENTED | Flags.FAULT | Flags.MAX_TIME_VENTED
)
_ALL_FLAGS = int(LATCHED | Flags.VENTING | Flags.CEILING_HIT)
_ALL_CAUSES = int(
    ResetCause.POWER_ON | ResetCause.EXTERNAL | ResetCause.BROWN_OUT | ResetCause.WATCHDOG
)


# --- messages ------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Setpoint:
    gripper_kpa: float
    sensor_kpa: float


@dataclass(frozen=True, slots=True)
class Heartbeat:
    pass


@dataclass(frozen=True, slots=True)
class Vent:
    pass


@dataclass(frozen=True, slots=True)
class ResetFault:
    pass


@dataclass(frozen=True, slots=True)
class Identify:
    pass


@dataclass(frozen=True, slots=True)
class Identity:
    """The MCU's answer to IDENTIFY: what it runs and the limits it enforces."""

    protocol_minor: int
    reset_cause: ResetCause
    firmware_version: int  # major << 8 | minor
    build_id: int  # the firmware source's commit, first 32 bits
    gripper_ceiling_kpa: float
    vacuum_limit_kpa: float
    overpressure_trip_kpa: float
    vacuum_trip_kpa: float
    host_timeout_ms: int
    max_pressure_time_s: int  # longest hold of a non-zero setpoint without a new SETPOINT
    telemetry_period_ms: int
    limits_default: bool  # the stored limits were invalid (CRC): the defaults are in force

    @property
    def firmware(self) -> str:
        return f"{self.firmware_version >> 8}.{self.firmware_version & 0xFF}"


@dataclass(frozen=True, slots=True)
class Telemetry:
    mcu_time_ms: int  # MCU clock at the measurement, wraps at 2**32
    gripper_kpa: float
    sensor_kpa: float
    gripper_setpoint_kpa: float  # setpoint in force (0 while vented)
    sensor_setpoint_kpa: float
    flags: Flags


@dataclass(frozen=True, slots=True)
class Ack:
    acked_sequence: int
    result: AckResult


@dataclass(frozen=True, slots=True)
class Nack:
    acked_sequence: int
    reason: NackReason


Message = Setpoint | Heartbeat | Vent | ResetFault | Identify | Telemetry | Ack | Nack | Identity


@dataclass(frozen=True, slots=True)
class Frame:
    sequence: int
    message: Message


_TYPE_OF: dict[type, MsgType] = {
    Setpoint: MsgType.SETPOINT,
    Heartbeat: MsgType.HEARTBEAT,
    Vent: MsgType.VENT,
    ResetFault: MsgType.RESET_FAULT,
    Identify: MsgType.IDENTIFY,
    Telemetry: MsgType.TELEMETRY,
    Ack: MsgType.ACK,
    Nack: MsgType.NACK,
    Identity: MsgType.IDENTITY,
}
_SETPOINT = struct.Struct("<hh")
_TELEMETRY = struct.Struct("<IhhhhH")
_ACK = struct.Struct("<HB")
_IDENTITY = struct.Struct("<BBHIhhhhHHHB")
PAYLOAD_SIZE: dict[MsgType, int] = {
    MsgType.SETPOINT: _SETPOINT.size,
    MsgType.HEARTBEAT: 0,
    MsgType.VENT: 0,
    MsgType.RESET_FAULT: 0,
    MsgType.IDENTIFY: 0,
    MsgType.TELEMETRY: _TELEMETRY.size,
    MsgType.ACK: _ACK.size,
    MsgType.NACK: _ACK.size,
    MsgType.IDENTITY: _IDENTITY.size,
}


# --- errors --------------------------------------------------------------------------------
class FrameError(ValueError):
    """A malformed frame. ``kind`` is a short stable name for counting; ``sequence`` and
    ``msg_type`` are set once the CRC has passed (the header can then be trusted)."""

    kind = "frame"

    def __init__(self, detail: str, sequence: int | None = None, msg_type: int | None = None):
        super().__init__(f"{self.kind}: {detail}")
        self.sequence = sequence
        self.msg_type = msg_type


class CobsError(FrameError):
    kind = "cobs"


class ShortFrameError(FrameError):
    kind = "short"


class OversizeFrameError(FrameError):
    kind = "oversize"


class CrcMismatchError(FrameError):
    kind = "crc"


class UnknownVersionError(FrameError):
    kind = "version"


class LengthMismatchError(FrameError):
    kind = "length"


class UnknownTypeError(FrameError):
    kind = "type"


class PayloadSizeError(FrameError):
    kind = "payload_size"


class FieldError(FrameError):
    """A field holds a value the protocol does not define (result code, reserved flag bit)."""

    kind = "field"


ERROR_KINDS = tuple(
    c.kind
    for c in (
        CobsError,
        ShortFrameError,
        OversizeFrameError,
        CrcMismatchError,
        UnknownVersionError,
        LengthMismatchError,
        UnknownTypeError,
        PayloadSizeError,
        FieldError,
    )
)


def sequence_newer(a: int, b: int) -> bool:
    """``a`` follows ``b`` in wrap-around order (1..32767 steps ahead); equal is not newer."""
    return 0 < (a - b) % SEQUENCE_MODULUS < SEQUENCE_MODULUS // 2


# --- encoding ------------------------------------------------------------------------------
def kpa_to_counts(kpa: float) -> int:
    """Fixed-point pressure; raises ValueError for NaN, infinity or out of int16 range."""
    if not math.isfinite(kpa):
        raise ValueError(f"pressure {kpa!r} kPa is not finite")
    counts = round(kpa / KPA_PER_COUNT)
    if not -32768 <= counts <= 32767:
        raise ValueError(f"pressure {kpa} kPa outside [{PRESSURE_MIN_KPA}, {PRESSURE_MAX_KPA}]")
    return counts


def counts_to_kpa(counts: int) -> float:
    return counts * KPA_PER_COUNT


def clamp_kpa(kpa: float) -> float:
    """Saturate a finite reading to the wire range (a sensor pinned at full scale)."""
    return min(max(kpa, PRESSURE_MIN_KPA), PRESSURE_MAX_KPA)


def _payload(message: Message) -> bytes:
    if isinstance(message, Setpoint):
        return _SETPOINT.pack(kpa_to_counts(message.gripper_kpa), kpa_to_counts(message.sensor_kpa))
    if isinstance(message, Telemetry):
        if int(message.flags) & ~_ALL_FLAGS:
            raise ValueError(f"undefined flag bits {int(message.flags):#x}")
        return _TELEMETRY.pack(
            message.mcu_time_ms & 0xFFFFFFFF,
            kpa_to_counts(message.gripper_kpa),
            kpa_to_counts(message.sensor_kpa),
            kpa_to_counts(message.gripper_setpoint_kpa),
            kpa_to_counts(message.sensor_setpoint_kpa),
            int(message.flags),
        )
    if isinstance(message, Ack):
        return _ACK.pack(message.acked_sequence & 0xFFFF, int(AckResult(message.result)))
    if isinstance(message, Nack):
        return _ACK.pack(message.acked_sequence & 0xFFFF, int(NackReason(message.reason)))
    if isinstance(message, Identity):
        if int(message.reset_cause) & ~_ALL_CAUSES:
            raise ValueError(f"undefined reset cause bits {int(message.reset_cause):#x}")
        m = message
        return _IDENTITY.pack(
            m.protocol_minor,
            int(m.reset_cause),
            m.firmware_version,
            m.build_id,
            kpa_to_counts(m.gripper_ceiling_kpa),
            kpa_to_counts(m.vacuum_limit_kpa),
            kpa_to_counts(m.overpressure_trip_kpa),
            kpa_to_counts(m.vacuum_trip_kpa),
            m.host_timeout_ms,
            m.max_pressure_time_s,
            m.telemetry_period_ms,
            int(m.limits_default),
        )
    return b""


def raw_frame(
    msg_type: int,
    sequence: int,
    payload: bytes,
    *,
    version: int = VERSION,
    length: int | None = None,
) -> bytes:
    """Header + payload + CRC, not yet COBS-encoded (``length`` overrides the length field:
    for tests that need a well-formed CRC on a lying header)."""
    n = len(payload) if length is None else length
    body = HEADER.pack(version, msg_type, sequence & 0xFFFF, n) + payload
    return body + CRC.pack(binascii.crc_hqx(body, 0xFFFF))


def stuff(raw: bytes) -> bytes:
    """COBS-encode ``raw`` and append the delimiter."""
    encoded: bytes = cobs.encode(raw)  # (cobs ships no type information)
    return encoded + DELIMITER


def encode(message: Message, sequence: int) -> bytes:
    """The bytes to write for ``message`` (COBS-encoded, delimiter included)."""
    return stuff(raw_frame(_TYPE_OF[type(message)], sequence, _payload(message)))


# --- decoding ------------------------------------------------------------------------------
def decode(encoded: bytes, accept: frozenset[MsgType] | None = None) -> Frame:
    """Strictly decode one COBS-encoded frame (without its delimiter).

    ``accept`` restricts the message types (a side only accepts what the other side sends);
    a type outside it is reported like an unknown type.
    """
    if len(encoded) > MAX_ENCODED_BYTES:
        raise OversizeFrameError(f"{len(encoded)} encoded bytes > {MAX_ENCODED_BYTES}")
    try:
        data: bytes = cobs.decode(encoded)  # (cobs ships no type information)
    except cobs.DecodeError as exc:
        raise CobsError(str(exc)) from None
    min_len = HEADER.size + CRC.size
    if len(data) < min_len:
        raise ShortFrameError(f"{len(data)} bytes < {min_len}")
    body, (crc,) = data[:-2], CRC.unpack_from(data, len(data) - 2)
    expected = binascii.crc_hqx(body, 0xFFFF)
    if crc != expected:
        raise CrcMismatchError(f"got {crc:#06x}, computed {expected:#06x}")
    version, msg_type, sequence, length = HEADER.unpack_from(body)
    if version != VERSION:
        raise UnknownVersionError(f"version {version} (expected {VERSION})", sequence, msg_type)
    payload = body[HEADER.size :]
    if length != len(payload):
        raise LengthMismatchError(
            f"length field {length}, payload {len(payload)} bytes", sequence, msg_type
        )
    try:
        kind = MsgType(msg_type)
    except ValueError:
        raise UnknownTypeError(f"type {msg_type:#04x}", sequence, msg_type) from None
    if accept is not None and kind not in accept:
        raise UnknownTypeError(f"type {kind.name} not accepted here", sequence, msg_type)
    if len(payload) != PAYLOAD_SIZE[kind]:
        raise PayloadSizeError(
            f"{kind.name} payload {len(payload)} bytes (expected {PAYLOAD_SIZE[kind]})",
            sequence,
            msg_type,
        )
    return Frame(sequence, _message(kind, payload, sequence))


def _message(kind: MsgType, payload: bytes, sequence: int) -> Message:
    if kind is MsgType.SETPOINT:
        g, s = _SETPOINT.unpack(payload)
        return Setpoint(counts_to_kpa(g), counts_to_kpa(s))
    if kind is MsgType.HEARTBEAT:
        return Heartbeat()
    if kind is MsgType.VENT:
        return Vent()
    if kind is MsgType.RESET_FAULT:
        return ResetFault()
    if kind is MsgType.IDENTIFY:
        return Identify()
    if kind is MsgType.IDENTITY:
        minor, cause, fw, build, gc, vl, ot, vt, hto, mpt, tp, dflt = _IDENTITY.unpack(payload)
        if cause & ~_ALL_CAUSES or dflt > 1:
            raise FieldError(f"IDENTITY cause {cause:#04x} / source {dflt}", sequence, kind)
        return Identity(
            minor,
            ResetCause(cause),
            fw,
            build,
            counts_to_kpa(gc),
            counts_to_kpa(vl),
            counts_to_kpa(ot),
            counts_to_kpa(vt),
            hto,
            mpt,
            tp,
            bool(dflt),
        )
    if kind is MsgType.TELEMETRY:
        t, g, s, gs, ss, flags = _TELEMETRY.unpack(payload)
        if flags & ~_ALL_FLAGS:
            raise FieldError(f"TELEMETRY flags {flags:#06x}: undefined bits", sequence, kind)
        return Telemetry(
            t,
            counts_to_kpa(g),
            counts_to_kpa(s),
            counts_to_kpa(gs),
            counts_to_kpa(ss),
            Flags(flags),
        )
    acked, code = _ACK.unpack(payload)
    try:
        if kind is MsgType.ACK:
            return Ack(acked, AckResult(code))
        return Nack(acked, NackReason(code))
    except ValueError:
        raise FieldError(f"{kind.name} code {code}: undefined", sequence, kind) from None


class FrameDecoder:
    """Streaming decoder: feed it bytes as they arrive, get frames and errors in order.

    Bytes accumulate up to a 0x00; empty frames (back-to-back delimiters, used to resync) are
    skipped and counted in ``empty_frames``. A frame longer than the protocol allows is
    discarded as it arrives (bounded memory) and reported as oversize at its delimiter.

    Counters (only ever incremented, read them from any thread): ``accepted`` frames,
    ``rejected`` per :attr:`FrameError.kind` (every kind of :data:`ERROR_KINDS` is present,
    0 until seen, so a reader never sees the mapping change size), ``empty_frames``.
    """

    def __init__(self, accept: frozenset[MsgType] | None = None) -> None:
        self._accept = accept
        self._buf = bytearray()
        self._overflow = 0
        self.accepted = 0
        self.rejected: collections.Counter[str] = collections.Counter(dict.fromkeys(ERROR_KINDS, 0))
        self.empty_frames = 0

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def feed(self, data: bytes) -> list[Frame | FrameError]:
        out: list[Frame | FrameError] = []
        start = 0
        while True:
            end = data.find(0, start)
            chunk = data[start:] if end < 0 else data[start:end]
            if self._overflow or len(self._buf) + len(chunk) > MAX_ENCODED_BYTES:
                self._overflow += len(self._buf) + len(chunk)
                self._buf.clear()
            else:
                self._buf += chunk
            if end < 0:
                return out
            if self._overflow:
                out.append(
                    OversizeFrameError(f"{self._overflow} encoded bytes > {MAX_ENCODED_BYTES}")
                )
                self.rejected[OversizeFrameError.kind] += 1
                self._overflow = 0
            elif self._buf:
                try:
                    out.append(decode(bytes(self._buf), self._accept))
                    self.accepted += 1
                except FrameError as exc:
                    out.append(exc)
                    self.rejected[exc.kind] += 1
                self._buf.clear()
            else:
                self.empty_frames += 1
            start = end + 1

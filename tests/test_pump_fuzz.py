"""Fuzzing the pump link's receive side (issue 5, "Bad input: serial").

More than 100 000 fuzzed frames (random bytes, bit flips, truncations, wrong CRC, lying length
fields, wrong version and type, undefined fields, oversize, concatenations without delimiter,
delimiter storms, replayed and reordered sequence numbers) go into the strict decoder
(``decode``), the streaming ``FrameDecoder`` and the host driver's receive path
(``SerialPumps.receive``). Properties: every accepted frame is byte-identical to a valid frame
that was sent, no exception escapes, the rejection counters account for every rejected frame
by kind, and telemetry never goes back in sequence. Seeded, so every run sees the same bytes.
"""

from __future__ import annotations

import collections
import itertools
import random
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from drivers.pumps import RESYNC_FRAMES, STALE, PumpLinkSettings, SerialPumps
from protocols import pump as proto
from protocols.pump import MsgType
from swabd.app.registry import load_section

ROOT = Path(__file__).resolve().parents[1]
LINK: PumpLinkSettings = load_section(ROOT / "config.toml", PumpLinkSettings)
SEED = 20260505
CASES = 110_000  # fuzzed frames per run (each case is one mutated or valid frame)
DEFINED_FLAGS = [int(f) for f in proto.Flags]
ALL_FLAGS = sum(DEFINED_FLAGS)


def newer(a: int, b: int) -> bool:
    """Independent statement of the wrap-around rule (RFC 1982 on u16)."""
    return 0 < (a - b) % 65536 < 32768


# ---- a seeded MCU and the fuzzed cases ------------------------------------------------------


@dataclass
class Case:
    """One fuzzed frame: the bytes (always ending in a delimiter) and what they are."""

    kind: str  # "valid", "replay", ... or a corruption
    data: bytes
    expect: str | None = None  # the single FrameError kind it must raise, if determined
    sequence: int | None = None  # for valid / replayed frames: what was sent
    message: proto.Message | None = None


@dataclass
class Corpus:
    cases: list[Case] = field(default_factory=list)
    valid: set[bytes] = field(default_factory=set)  # every valid encoded frame, no delimiter


class FuzzedMcu:
    """Valid MCU->host frames (one sequence counter, wrapping during the run) and their
    corruptions, drawn from one seed."""

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)
        self.np = np.random.default_rng(seed)
        self.seq = 0xFFFF - 2_000  # wraps after ~2000 frames
        self.time_ms = 0
        self.corpus = Corpus()
        self.delivered: list[Case] = []  # valid frames sent intact, in order

    # valid frames
    def message(self) -> proto.Message:
        r = self.rng
        roll = r.random()
        if roll < 0.8:
            self.time_ms = (self.time_ms + 20) % 2**32
            counts = [r.randint(-32768, 32767) for _ in range(4)]
            flags = proto.Flags(sum(f for f in DEFINED_FLAGS if r.random() < 0.2))
            return proto.Telemetry(self.time_ms, *(c * proto.KPA_PER_COUNT for c in counts), flags)
        if roll < 0.95:
            return proto.Ack(r.randrange(65536), r.choice(list(proto.AckResult)))
        return proto.Nack(r.randrange(65536), r.choice(list(proto.NackReason)))

    def frame(self, kind: str = "valid") -> Case:
        self.seq = (self.seq + 1) % 65536
        message = self.message()
        data = proto.encode(message, self.seq)
        self.corpus.valid.add(data[:-1])
        return Case(kind, data, None, self.seq, message)

    def raw(self, msg_type: int, payload: bytes, **kwargs: int) -> bytes:
        self.seq = (self.seq + 1) % 65536
        return proto.raw_frame(msg_type, self.seq, payload, **kwargs)

    def telemetry_payload(self, flags: int = 0) -> bytes:
        return proto._TELEMETRY.pack(self.time_ms, 1, -1, 2, -2, flags)

    # cases
    def add(self, kind: str, data: bytes, expect: str | None = None) -> None:
        self.corpus.cases.append(Case(kind, data, expect))

    def valid(self) -> None:
        case = self.frame()
        self.delivered.append(case)
        self.corpus.cases.append(case)

    def random_bytes(self) -> None:
        n = int(self.np.integers(1, 90))
        data = self.np.integers(0, 256, n, dtype=np.uint8).tobytes()
        if not data.strip(b"\x00"):  # only delimiters: that is a delimiter storm, not garbage
            data = b"\x01" + data
        self.add("random", data + b"\x00")

    def bit_flips(self) -> None:
        data = self.frame().data
        body = bytearray(data[:-1])
        for _ in range(self.rng.randint(1, 4)):
            bit = self.rng.randrange(len(body) * 8)
            body[bit // 8] ^= 1 << (bit % 8)
        if bytes(body) != data[:-1]:  # an even number of flips of one bit cancels out
            self.add("bit_flip", bytes(body) + b"\x00")

    def truncated(self) -> None:
        data = self.frame().data
        self.add("truncated", data[: self.rng.randrange(1, len(data) - 1)] + b"\x00")

    def wrong_crc(self) -> None:
        data = self.frame().data
        raw = bytearray(proto.cobs.decode(data[:-1]))
        raw[-2:] = (
            (int.from_bytes(raw[-2:], "little") + self.rng.randrange(1, 65536)) % 65536
        ).to_bytes(2, "little")
        self.add("wrong_crc", proto.stuff(bytes(raw)), "crc")

    def wrong_length_field(self) -> None:
        payload = self.telemetry_payload()
        length = self.rng.choice([n for n in range(0, 70) if n != len(payload)])
        self.add(
            "wrong_length",
            proto.stuff(self.raw(MsgType.TELEMETRY, payload, length=length)),
            "length",
        )

    def wrong_payload_size(self) -> None:
        msg_type = self.rng.choice([MsgType.TELEMETRY, MsgType.ACK, MsgType.NACK])
        size = self.rng.choice([n for n in range(0, 40) if n != proto.PAYLOAD_SIZE[msg_type]])
        payload = self.np.integers(0, 256, size, dtype=np.uint8).tobytes()
        self.add("wrong_payload_size", proto.stuff(self.raw(msg_type, payload)), "payload_size")

    def wrong_version(self) -> None:
        version = self.rng.choice([v for v in range(256) if v != proto.VERSION])
        raw = self.raw(MsgType.TELEMETRY, self.telemetry_payload(), version=version)
        self.add("wrong_version", proto.stuff(raw), "version")

    def wrong_type(self) -> None:
        # unknown types, and the host's own types (the host accepts only MCU->host)
        msg_type = self.rng.choice([t for t in range(256) if t not in proto.MCU_TO_HOST])
        self.add("wrong_type", proto.stuff(self.raw(msg_type, self.telemetry_payload())), "type")

    def undefined_field(self) -> None:
        if self.rng.random() < 0.5:
            flags = self.rng.randrange(65536) | (1 << self.rng.randrange(5, 16))
            raw = self.raw(MsgType.TELEMETRY, self.telemetry_payload(flags & 0xFFFF))
        else:
            msg_type = self.rng.choice([MsgType.ACK, MsgType.NACK])
            codes = {
                int(c) for c in (proto.AckResult if msg_type == MsgType.ACK else proto.NackReason)
            }
            code = self.rng.choice([c for c in range(256) if c not in codes])
            raw = self.raw(msg_type, proto._ACK.pack(self.rng.randrange(65536), code))
        self.add("undefined_field", proto.stuff(raw), "field")

    def oversize(self) -> None:
        n = int(self.np.integers(proto.MAX_ENCODED_BYTES + 1, 400))
        body = self.np.integers(1, 256, n, dtype=np.uint8).tobytes()
        self.add("oversize", body + b"\x00", "oversize")

    def concatenated(self) -> None:
        """Two or three valid frames whose delimiters were lost: one (bad) frame."""
        parts = [self.frame().data[:-1] for _ in range(self.rng.randint(2, 3))]
        self.add("concatenated", b"".join(parts) + b"\x00")

    def delimiter_storm(self) -> None:
        self.add("delimiters", b"\x00" * int(self.np.integers(1, 200)))

    def replay(self) -> None:
        """A frame that arrived intact before, again (up to 500 frames back)."""
        old = self.delivered[-self.rng.randint(1, min(500, len(self.delivered)))]
        self.corpus.cases.append(Case("replay", old.data, None, old.sequence, old.message))

    def duplicate(self) -> None:
        old = self.delivered[-1]
        self.corpus.cases.append(Case("duplicate", old.data, None, old.sequence, old.message))

    def swapped(self) -> None:
        """Two consecutive frames in the wrong order: the second arrives first."""
        first, second = self.frame("late"), self.frame()
        self.delivered.append(second)
        self.corpus.cases += [second, first]

    MUTATIONS: tuple[tuple[float, str], ...] = (
        (8, "random_bytes"),
        (14, "bit_flips"),
        (6, "truncated"),
        (4, "wrong_crc"),
        (3, "wrong_length_field"),
        (3, "wrong_payload_size"),
        (3, "wrong_version"),
        (3, "wrong_type"),
        (3, "undefined_field"),
        (2, "oversize"),
        (3, "concatenated"),
        (2, "delimiter_storm"),
        (3, "replay"),
        (2, "duplicate"),
        (2, "swapped"),
    )

    def build(self, n: int) -> Corpus:
        weights = [w for w, _ in self.MUTATIONS]
        names = [name for _, name in self.MUTATIONS]
        for _ in range(5):
            self.valid()
        while len(self.corpus.cases) < n:
            if self.rng.random() < 0.35:
                self.valid()
            else:
                getattr(self, self.rng.choices(names, weights)[0])()
        return self.corpus


@pytest.fixture(scope="module")
def corpus() -> Corpus:
    return FuzzedMcu(SEED).build(CASES)


CORRUPT = {
    "random", "bit_flip", "truncated", "wrong_crc", "wrong_length", "wrong_payload_size",
    "wrong_version", "wrong_type", "undefined_field", "oversize", "concatenated",
}  # fmt: skip
VALID_BYTES = {"valid", "replay", "duplicate", "late"}  # byte-identical to a valid frame


def test_corpus_covers_every_mutation(corpus: Corpus) -> None:
    kinds = collections.Counter(case.kind for case in corpus.cases)
    assert len(corpus.cases) >= 100_000
    assert set(kinds) == CORRUPT | VALID_BYTES | {"delimiters"}
    assert min(kinds.values()) > 1_000, kinds
    sequences = [c.sequence for c in corpus.cases if c.kind == "valid"]
    wraps = sum(b < a for a, b in itertools.pairwise(sequences))
    assert wraps >= 1  # the u16 sequence wrapped during the run


# ---- the strict single-frame decoder ---------------------------------------------------------


def test_decode_accepts_only_frames_that_were_sent(corpus: Corpus) -> None:
    accepted_corrupt: list[bytes] = []
    kinds: collections.Counter[str] = collections.Counter()
    for case in corpus.cases:
        chunks = [c for c in case.data.split(b"\x00") if c]
        errors = []
        for chunk in chunks:
            try:
                proto.decode(chunk, proto.MCU_TO_HOST)
            except proto.FrameError as exc:  # anything else escapes and fails the test
                errors.append(exc.kind)
                continue
            if chunk not in corpus.valid or case.kind in CORRUPT:
                accepted_corrupt.append(chunk)
        kinds.update(errors)
        if case.kind in VALID_BYTES:
            assert errors == [] and len(chunks) == 1, case
        elif case.kind in CORRUPT:
            assert errors, case  # every corrupt frame costs at least one rejection
        if case.expect is not None:
            assert errors == [case.expect], (case, errors)
    assert accepted_corrupt == []  # no CRC collision let a corrupt frame through
    assert set(kinds) == set(proto.ERROR_KINDS), kinds  # every rejection kind was exercised


# ---- the streaming decoder: outputs, counters, independence of read boundaries --------------


def _outputs(items: list[proto.Frame | proto.FrameError]) -> list[tuple[str, object]]:
    return [
        ("frame", (i.sequence, i.message)) if isinstance(i, proto.Frame) else (i.kind, str(i))
        for i in items
    ]


def test_frame_decoder_rejects_corrupt_frames_and_counts_them(corpus: Corpus) -> None:
    decoder = proto.FrameDecoder(accept=proto.MCU_TO_HOST)
    seen: collections.Counter[str] = collections.Counter()
    empty = accepted = 0
    for case in corpus.cases:
        out = decoder.feed(case.data)
        frames = [i for i in out if isinstance(i, proto.Frame)]
        errors = [i.kind for i in out if isinstance(i, proto.FrameError)]
        assert all(isinstance(i, proto.Frame | proto.FrameError) for i in out)
        if case.kind in CORRUPT:
            assert frames == [] and errors, case
        elif case.kind in VALID_BYTES:
            assert len(frames) == 1 and errors == [], case
            assert (frames[0].sequence, frames[0].message) == (case.sequence, case.message)
            assert proto.encode(frames[0].message, frames[0].sequence) == case.data
        if case.expect is not None:
            assert errors == [case.expect], (case, errors)
        seen.update(errors)
        accepted += len(frames)
        empty += case.data.split(b"\x00")[:-1].count(b"")
    assert decoder.rejected == seen  # the counter says exactly what was rejected
    assert decoder.rejected_total == sum(seen.values())
    assert decoder.accepted == accepted
    assert decoder.empty_frames == empty
    assert set(decoder.rejected) == set(proto.ERROR_KINDS)


def test_frame_decoder_output_does_not_depend_on_read_boundaries(corpus: Corpus) -> None:
    stream = b"".join(case.data for case in corpus.cases)
    whole = proto.FrameDecoder(accept=proto.MCU_TO_HOST)
    expected = _outputs(whole.feed(stream))
    rng = np.random.default_rng(SEED + 1)
    cuts = np.sort(rng.integers(0, len(stream), len(stream) // 20))
    pieces = np.split(np.frombuffer(stream, dtype=np.uint8), cuts)
    split = proto.FrameDecoder(accept=proto.MCU_TO_HOST)
    got: list[tuple[str, object]] = []
    for piece in pieces:
        got += _outputs(split.feed(piece.tobytes()))
    assert got == expected
    assert split.rejected == whole.rejected and split.accepted == whole.accepted


# ---- the host driver's receive path --------------------------------------------------------


class SilentPort:
    """A serial-like object that delivers nothing (the test drives ``receive``) and swallows
    writes, so the driver's threads run but never race the test on the decoder."""

    def __init__(self) -> None:
        self._closed = threading.Event()

    def read(self, n: int) -> bytes:
        self._closed.wait(0.01)
        return b""

    def write(self, data: bytes) -> int:
        return len(data)


@pytest.fixture
def driver() -> Iterator[SerialPumps]:
    pumps = SerialPumps(LINK, SilentPort())
    pumps.open()
    yield pumps
    pumps.close()


def test_driver_accepts_only_sent_frames_and_never_goes_back_in_sequence(
    corpus: Corpus, driver: SerialPumps
) -> None:
    reference = proto.FrameDecoder(accept=proto.MCU_TO_HOST)
    published: int | None = None  # sequence of the telemetry the driver shows
    stale = telemetry = 0
    for i, case in enumerate(corpus.cases):
        before = driver.telemetry()
        driver.receive(case.data, float(i))
        reference.feed(case.data)
        after = driver.telemetry()
        if case.kind in {"replay", "duplicate", "late"}:
            stale += 1
            assert after is before, case  # an old frame never overwrites newer telemetry
        if after is before:
            continue
        # new telemetry: a valid frame, newer than what was shown, exactly as it was sent
        assert case.kind == "valid", case
        assert after.sequence == case.sequence
        assert published is None or newer(after.sequence, published), (published, case)
        sent = case.message
        assert isinstance(sent, proto.Telemetry)
        assert (after.mcu_time_ms, after.gripper_kpa, after.sensor_kpa, after.flags) == (
            sent.mcu_time_ms,
            sent.gripper_kpa,
            sent.sensor_kpa,
            sent.flags,
        )
        assert after.capture_time_s == float(i)
        published = after.sequence
        telemetry += 1
    stats = driver.stats()
    rejected = driver.rejected()
    assert rejected[STALE] == stats["stale_frames"] == stale
    assert rejected - collections.Counter({STALE: stale}) == +reference.rejected
    assert stats["errors_total"] == reference.rejected_total
    assert stats["rejected_total"] == reference.rejected_total + stale
    assert stats["telemetry"] == telemetry
    assert stats["sequence_resyncs"] == 0
    valid = sum(case.kind == "valid" for case in corpus.cases)
    assert stats["rx_frames"] == valid  # every valid in-order frame, nothing else
    assert driver.state() is not None and driver.state().capture_time_s <= len(corpus.cases)


def _telemetry(seq: int, time_ms: int) -> bytes:
    return proto.encode(proto.Telemetry(time_ms, 1.0, -1.0, 0.0, 0.0, proto.Flags(0)), seq)


def test_sequence_wraps_around(driver: SerialPumps) -> None:
    for seq in (65533, 65534, 65535, 0, 1):
        driver.receive(_telemetry(seq, seq), 0.0)
        assert driver.telemetry().sequence == seq
    driver.receive(_telemetry(65535, 1), 0.0)  # from before the wrap: stale
    assert driver.telemetry().sequence == 1
    stats = driver.stats()
    assert (stats["stale_frames"], stats["stale_telemetry"], stats["sequence_gaps"]) == (1, 1, 0)


def test_replayed_ack_is_not_taken_as_an_answer(driver: SerialPumps) -> None:
    driver.receive(_telemetry(100, 0), 0.0)
    ack = proto.encode(proto.Ack(5, proto.AckResult.OK), 101)
    driver.receive(ack, 0.0)
    driver.receive(ack, 0.0)
    stats = driver.stats()
    assert stats["stale_frames"] == 1 and stats["stale_telemetry"] == 0
    assert stats["acks"] + stats["unexpected_acks"] == 1  # the copy reached neither


def test_rebooted_mcu_is_followed_after_a_run_of_consecutive_frames(driver: SerialPumps) -> None:
    """A rebooted MCU counts from 0 again; replays are not consecutive, a new session is."""
    for seq in range(5000, 5010):
        driver.receive(_telemetry(seq, seq), 0.0)
    for seq in range(RESYNC_FRAMES):
        driver.receive(_telemetry(seq, seq), 1.0)
        assert driver.telemetry().sequence == 5009  # still the old session's newest
    driver.receive(_telemetry(RESYNC_FRAMES, 0), 2.0)
    assert driver.telemetry().sequence == RESYNC_FRAMES
    stats = driver.stats()
    assert stats["sequence_resyncs"] == 1 and stats["stale_frames"] == RESYNC_FRAMES
    assert stats["sequence_gaps"] == 0


def test_scattered_replays_never_resync(driver: SerialPumps) -> None:
    driver.receive(_telemetry(30000, 0), 0.0)
    rng = random.Random(SEED)
    old = rng.sample(range(29000, 30000), 500)  # old frames, never two consecutive in a row
    old = [s for i, s in enumerate(old) if i == 0 or s != old[i - 1] + 1]
    for seq in old:
        driver.receive(_telemetry(seq, 0), 0.0)
    assert driver.telemetry().sequence == 30000
    assert driver.stats()["sequence_resyncs"] == 0
    assert driver.rejected() == collections.Counter({STALE: len(old)})


def test_rejected_is_empty_on_a_clean_link(driver: SerialPumps) -> None:
    for seq in range(10):
        driver.receive(_telemetry(seq, seq) + b"\x00\x00", 0.0)
    assert driver.rejected() == collections.Counter()
    assert driver.stats()["rejected_total"] == 0

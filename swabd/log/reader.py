"""Reading a swabd MCAP log (docs/logging.md), finished or not: :class:`LogReader`.

:class:`LogReader` uses the file's summary (chunk indexes, statistics, metadata indexes) when
the file has a footer with a summary, and reads messages in log-time order through
``mcap.reader.SeekingReader``. Without a summary (an unfinished file after SIGKILL, a file cut
short, a file written without a summary) it streams every record from the start in file order,
and stops at the first record that is cut off or corrupt; from a cut-off *chunk* it still
salvages the complete records at its start (zstd blocks, lz4 frames or uncompressed). The
reader then reports ``truncated`` and the commands print one warning line on stderr::

    swabd: FILE: truncated after N messages; showing what could be read

This salvage only *shows* what can be read; turning an unfinished file into a finished one on
disk is :mod:`swabd.log.recover`'s job (it keeps whole chunks only, so its output is exact).

Status of a file (``LogReader.status``):

* ``finished``: footer and summary present (``finish()`` ran);
* ``recovered``: as finished, and the header's ``library`` mentions "recovered" (what
  ``swabd.log.recover`` writes: "... (recovered by swabd)"), or the file carries a
  ``recovery`` metadata record, or it is named ``*.recovered.mcap``;
* ``unfinished``: no footer; the records end cleanly (a SIGKILL after a flush);
* ``truncated``: no footer and the last record is cut off or corrupt.

``unfinished`` and ``truncated`` files both get the warning line above (neither is complete).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import struct
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import IO, Any

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from swabd.core.errors import LogError as LogError  # re-exported (its home is the hierarchy)

#: the 8 bytes an MCAP file starts and ends with
MAGIC = b"\x89MCAP0\r\n"
#: a footer record's body: summary_start, summary_offset_start, summary_crc
FOOTER_LENGTH = 8 + 8 + 4
_FOOTER_RECORD = 1 + 8 + FOOTER_LENGTH  # opcode, length, body
#: what :mod:`swabd.log.recover` names its output (``NAME.recovered.mcap``)
RECOVERED_SUFFIX = ".recovered.mcap"


@dataclass(frozen=True)
class LogMessage:
    """One message: its topic, times (Unix ns), sequence and raw payload."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes
    encoding: str
    schema: str

    def json(self) -> Any:
        if self.encoding != "json":
            raise LogError(f"topic {self.topic} is encoded as {self.encoding!r}, not json")
        try:
            return json.loads(self.data)
        except ValueError as exc:  # JSONDecodeError, or bytes that are not UTF-8
            raise LogError(
                f"topic {self.topic}, sequence {self.sequence}: not valid JSON: {exc}"
            ) from None


def payload_object(message: LogMessage) -> dict[str, Any] | None:
    """A message's JSON payload when it is an object (a cycle record), else None."""
    try:
        record = message.json()
    except (ValueError, LogError):
        return None
    return record if isinstance(record, dict) else None


def finite_number(value: Any) -> float | None:
    """A JSON number as a float; None for null, booleans, strings and non-finite values."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


class LogReader:
    """Reads one MCAP log; see the module docstring for the two modes and the status.

    Iterate :meth:`messages` (as often as needed). Counts per topic (:attr:`counts`), the time
    span, the metadata and the status are complete up front for a summarised file, and after
    one full iteration otherwise.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = str(path)
        try:
            with open(self.path, "rb") as f:
                head = f.read(len(MAGIC))
                self.size = os.fstat(f.fileno()).st_size
                tail = b""
                if self.size >= len(MAGIC) + _FOOTER_RECORD + len(MAGIC):
                    f.seek(-(_FOOTER_RECORD + len(MAGIC)), io.SEEK_END)
                    tail = f.read()
        except FileNotFoundError:
            raise LogError(f"{self.path}: no such file") from None
        except IsADirectoryError:
            raise LogError(f"{self.path}: is a directory") from None
        except OSError as exc:
            raise LogError(f"{self.path}: cannot read ({exc.strerror or exc})") from None
        if self.size == 0:
            raise LogError(f"{self.path}: empty file, not an MCAP log")
        if head != MAGIC[: len(head)] or len(head) < len(MAGIC):
            if head == MAGIC[: len(head)]:
                raise LogError(f"{self.path}: truncated after 0 messages; nothing to show")
            raise LogError(f"{self.path}: not an MCAP file")

        self.library = _header_library(self.path)
        self.has_footer = False
        self.summary = None
        self.truncated = False  # a record is cut off or corrupt
        self.error: str | None = None  # what stopped the reading early
        self.messages_read = 0  # by the last full pass
        self.counts: Counter[str] = Counter()
        self.schemas: dict[str, str] = {}  # topic -> schema name
        self.metadata: dict[str, dict[str, str]] = {}
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.spans: dict[str, tuple[int, int]] = {}  # topic -> first, last log time (ns)
        self._complete = False  # counts/span/metadata are known

        if tail[-len(MAGIC) :] == MAGIC and tail[0] == Opcode.FOOTER:
            self.has_footer = True
            summary_start = struct.unpack_from("<Q", tail, 9)[0]
            if summary_start:
                try:
                    with open(self.path, "rb") as f:
                        self.summary = SeekingReader(f).get_summary()
                        self.metadata = {m.name: dict(m.metadata) for m in _metadata(f)}
                except Exception:  # a broken summary: stream the data section instead
                    self.summary = None
                    self.metadata = {}
        if self.summary is not None:
            self._from_summary()

    # -- state --------------------------------------------------------------------------------

    @property
    def indexed(self) -> bool:
        """Messages are read through the summary's chunk indexes."""
        return self.summary is not None and bool(self.summary.chunk_indexes)

    @property
    def status(self) -> str:
        if self.has_footer and not self.truncated:
            if (
                "recovery" in self.metadata
                or "recovered" in self.library
                or self.path.endswith(RECOVERED_SUFFIX)
            ):
                return "recovered"
            return "finished"
        return "truncated" if self.truncated else "unfinished"

    @property
    def warning(self) -> str | None:
        """The stderr line for an incomplete file (after a full pass), else None."""
        if self.status in ("finished", "recovered"):
            return None
        detail = f" ({self.error})" if self.error else ""
        return (
            f"swabd: {self.path}: truncated after {self.messages_read} messages{detail}; "
            "showing what could be read"
        )

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def topics(self) -> list[str]:
        return list(self.schemas)

    def _from_summary(self) -> None:
        s = self.summary
        assert s is not None
        for ch in s.channels.values():
            schema = s.schemas.get(ch.schema_id)
            self.schemas.setdefault(ch.topic, schema.name if schema else "")
        if s.statistics is not None:
            for cid, n in s.statistics.channel_message_counts.items():
                channel = s.channels.get(cid)
                if channel is not None:
                    self.counts[channel.topic] += n
            self.messages_read = s.statistics.message_count
            if s.statistics.message_count:
                self.start_ns = s.statistics.message_start_time
                self.end_ns = s.statistics.message_end_time
            self._complete = True
        with contextlib.suppress(Exception):  # optional: per-topic spans from message indexes
            self.spans = self._spans_from_indexes()

    def _spans_from_indexes(self) -> dict[str, tuple[int, int]]:
        s = self.summary
        assert s is not None
        spans: dict[str, tuple[int, int]] = {}
        with open(self.path, "rb") as f:
            for ci in s.chunk_indexes:
                for cid, offset in ci.message_index_offsets.items():
                    f.seek(offset)
                    opcode, length = struct.unpack("<BQ", f.read(9))
                    if opcode != Opcode.MESSAGE_INDEX:
                        continue
                    index = MessageIndex.read(ReadDataStream(io.BytesIO(f.read(length))))
                    if not index.records:
                        continue
                    times = [t for t, _ in index.records]
                    topic = s.channels[cid].topic
                    lo, hi = min(times), max(times)
                    if topic in spans:
                        lo, hi = min(lo, spans[topic][0]), max(hi, spans[topic][1])
                    spans[topic] = (lo, hi)
        return spans

    @property
    def complete(self) -> bool:
        """Counts, time span and metadata are known without (another) full pass."""
        return self._complete

    # -- reading ------------------------------------------------------------------------------

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        """The messages (of ``topics``, or all): log-time order if indexed, else file order.

        A filtered pass over an unsummarised file still reads (and counts) every record.
        """
        wanted = None if topics is None else set(topics)
        if self.indexed:
            yield from self._indexed(wanted)
        else:
            yield from self._stream(wanted)

    def _indexed(self, wanted: set[str] | None) -> Iterator[LogMessage]:
        full = wanted is None
        counts: Counter[str] = Counter()
        spans: dict[str, tuple[int, int]] = {}
        start = end = None
        n = 0
        try:
            with open(self.path, "rb") as f:
                reader = SeekingReader(f)
                it = reader.iter_messages(topics=None if wanted is None else sorted(wanted))
                for schema, channel, msg in it:
                    n += 1
                    counts[channel.topic] += 1
                    _widen(spans, channel.topic, msg.log_time)
                    start = msg.log_time if start is None else min(start, msg.log_time)
                    end = msg.log_time if end is None else max(end, msg.log_time)
                    yield LogMessage(
                        channel.topic,
                        msg.log_time,
                        msg.publish_time,
                        msg.sequence,
                        msg.data,
                        channel.message_encoding,
                        schema.name if schema else "",
                    )
        except Exception as exc:  # mcap, zstd, struct, OS errors: no common base
            self.truncated = True
            self.error = _describe(exc)
            self.messages_read = n
        if full and not self._complete:
            self.counts, self.start_ns, self.end_ns = counts, start, end
            self.spans = spans
            self.messages_read = n
            self._complete = True

    def _stream(self, wanted: set[str] | None) -> Iterator[LogMessage]:
        channels: dict[int, Channel] = {}
        schemas: dict[int, Schema] = {}
        counts: Counter[str] = Counter()
        topic_schema: dict[str, str] = {}
        spans: dict[str, tuple[int, int]] = {}
        metadata: dict[str, dict[str, str]] = {}
        n = 0
        start: int | None = None
        end: int | None = None
        truncated = False
        error = None
        footer = False

        def handle(record: Any) -> Iterator[LogMessage]:
            nonlocal n, start, end
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
                schema = schemas.get(record.schema_id)
                topic_schema.setdefault(record.topic, schema.name if schema else "")
            elif isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    return
                n += 1
                counts[channel.topic] += 1
                t = record.log_time
                _widen(spans, channel.topic, t)
                start = t if start is None else min(start, t)
                end = t if end is None else max(end, t)
                if wanted is None or channel.topic in wanted:
                    schema = schemas.get(channel.schema_id)
                    yield LogMessage(
                        channel.topic,
                        record.log_time,
                        record.publish_time,
                        record.sequence,
                        record.data,
                        channel.message_encoding,
                        schema.name if schema else "",
                    )

        with open(self.path, "rb") as f:
            f.seek(len(MAGIC))
            pos = len(MAGIC)
            while True:
                head = f.read(9)
                if not head:
                    break  # clean end without a footer: unfinished
                if len(head) < 9:
                    truncated = True
                    break
                opcode, length = struct.unpack("<BQ", head)
                if length > self.size - pos - 9:  # the record is cut off
                    truncated = True
                    if opcode == Opcode.CHUNK:
                        for record in _salvage_chunk(f.read()):
                            yield from handle(record)
                    break
                body = f.read(length)
                pos += 9 + length
                try:
                    records = _parse(opcode, body)
                except Exception as exc:
                    truncated = True
                    error = f"corrupt record at byte {pos - 9 - length}: {_describe(exc)}"
                    break
                if opcode == Opcode.FOOTER:
                    footer = True
                    break
                for record in records:
                    yield from handle(record)
        if footer:
            self.has_footer = True
        self.truncated, self.error = truncated, error
        self.counts = counts
        self.spans = spans
        self.schemas = topic_schema
        self.metadata = metadata
        self.start_ns, self.end_ns = start, end
        self.messages_read = n
        self._complete = True

    def ensure_complete(self) -> None:
        """Make counts, span and metadata known (a pass over an unsummarised file)."""
        if not self._complete:
            for _ in self.messages([]):
                pass


def _header_library(path: str) -> str:
    """The header record's ``library`` ("" when unreadable)."""
    try:
        with open(path, "rb") as f:
            f.seek(len(MAGIC))
            opcode, length = struct.unpack("<BQ", f.read(9))
            if opcode != Opcode.HEADER or length > 1 << 20:
                return ""
            stream = ReadDataStream(io.BytesIO(f.read(length)))
            stream.read_prefixed_string()  # profile
            return stream.read_prefixed_string()
    except Exception:
        return ""


def _widen(spans: dict[str, tuple[int, int]], topic: str, t: int) -> None:
    lo, hi = spans.get(topic, (t, t))
    spans[topic] = (min(lo, t), max(hi, t))


def _metadata(f: IO[bytes]) -> Iterator[Metadata]:
    yield from SeekingReader(f).iter_metadata()


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _parse(opcode: int, body: bytes) -> list[Any]:
    """The records of one top-level record body (a chunk gives its inner records)."""
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.CHUNK:
        return breakup_chunk(Chunk.read(stream), validate_crc=True)
    if opcode == Opcode.MESSAGE:
        return [Message.read(stream, len(body))]
    if opcode == Opcode.SCHEMA:
        return [Schema.read(stream)]
    if opcode == Opcode.CHANNEL:
        return [Channel.read(stream)]
    if opcode == Opcode.METADATA:
        return [Metadata.read(stream)]
    return []  # header, indexes, attachments, data end, footer, unknown: not needed here


def _salvage_chunk(partial: bytes) -> list[Any]:
    """The complete records at the start of a chunk whose end is missing."""
    try:
        off = 8 + 8 + 8 + 4  # start, end, uncompressed size, uncompressed crc
        (clen,) = struct.unpack_from("<I", partial, off)
        compression = partial[off + 4 : off + 4 + clen].decode()
        off += 4 + clen + 8  # records length
        data = partial[off:]
        if compression == "zstd":
            raw = zstandard.ZstdDecompressor().decompressobj().decompress(data)
        elif compression == "lz4":
            raw = lz4.frame.LZ4FrameDecompressor().decompress(data)
        elif compression == "":
            raw = data
        else:
            return []
    except Exception:
        return []
    records: list[Any] = []
    pos = 0
    while pos + 9 <= len(raw):
        opcode, length = struct.unpack_from("<BQ", raw, pos)
        if pos + 9 + length > len(raw):
            break
        try:
            records.extend(_parse(opcode, raw[pos + 9 : pos + 9 + length]))
        except Exception:
            break
        pos += 9 + length
    return records

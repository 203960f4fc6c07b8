"""The reading side of the MCAP log (docs/logging.md): ``swabd log info|plot|export``.

Reading
-------
:class:`LogReader` uses the file's summary (chunk indexes, statistics, metadata indexes) when
the file has a footer with a summary, and reads messages in log-time order through
``mcap.reader.SeekingReader``. Without a summary (an unfinished file after SIGKILL, a file cut
short, a file written without a summary) it streams every record from the start in file order,
and stops at the first record that is cut off or corrupt; from a cut-off *chunk* it still
salvages the complete records at its start (zstd blocks, lz4 frames or uncompressed). The
reader then reports ``truncated`` and the tools print one warning line on stderr::

    swabd: FILE: truncated after N messages; showing what could be read

Status of a file (``LogReader.status``):

* ``finished``: footer and summary present (``finish()`` ran);
* ``recovered``: as finished, and the header's ``library`` mentions "recovered" (what
  ``swabd.log.recover`` writes: "... (recovered by swabd)"), or the file carries a
  ``recovery`` metadata record, or it is named ``*.recovered.mcap``;
* ``unfinished``: no footer; the records end cleanly (a SIGKILL after a flush);
* ``truncated``: no footer and the last record is cut off or corrupt.

``unfinished`` and ``truncated`` files both get the warning line above (neither is complete).

Times in the outputs are seconds since the first message of the file (log time).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import itertools
import json
import math
import os
import struct
import sys
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from swabd.control.sequencer import Phase

MAGIC = b"\x89MCAP0\r\n"
_FOOTER_RECORD = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, crc

CYCLE = "/swabd/cycle"
LOG = "/swabd/log"
IMAGE = "/swabd/tactile_image"
POSE = "/swabd/arm_pose"

LOG_LEVELS = {0: "UNKNOWN", 1: "DEBUG", 2: "INFO", 3: "WARNING", 4: "ERROR", 5: "FATAL"}
ERROR_LEVEL = 4

#: the phase order of docs/logging.md (``phase_index``); also the colour order of the plot
PHASES = tuple(phase.value for phase in Phase)


class LogError(ValueError):
    """The file cannot be used at all; the message names it (the CLI prints it, exit 2)."""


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
        return json.loads(self.data)


def _record(message: LogMessage) -> dict[str, Any] | None:
    """A cycle message's payload, or None when it is not a decodable JSON object."""
    try:
        record = message.json()
    except (ValueError, LogError):
        return None
    return record if isinstance(record, dict) else None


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
                or self.path.endswith(".recovered.mcap")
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
                ch = s.channels.get(cid)
                if ch is not None:
                    self.counts[ch.topic] += n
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
        state = {"n": 0, "start": None, "end": None}
        truncated = False
        error = None
        footer = False

        def handle(record: Any) -> Iterator[LogMessage]:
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
                state["n"] += 1
                counts[channel.topic] += 1
                t = record.log_time
                _widen(spans, channel.topic, t)
                state["start"] = t if state["start"] is None else min(state["start"], t)
                state["end"] = t if state["end"] is None else max(state["end"], t)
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
        self.start_ns, self.end_ns = state["start"], state["end"]
        self.messages_read = state["n"]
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
            import zstandard

            raw = zstandard.ZstdDecompressor().decompressobj().decompress(data)
        elif compression == "lz4":
            import lz4.frame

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


# -- info ---------------------------------------------------------------------------------------


def _num(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _round(value: float | None, digits: int = 6) -> float | None:
    return None if value is None or not math.isfinite(value) else round(value, digits)


def info(path: str | os.PathLike[str]) -> tuple[dict[str, Any], str | None]:
    """The summary of one log (JSON-ready, no NaN) and the warning line (or None)."""
    reader = LogReader(path)
    wanted = [CYCLE, LOG] if reader.complete else None
    segments: list[dict[str, Any]] = []  # phase, start_ns, end_ns, cycles
    peak = None
    peak_ns = 0
    peak_phase = ""
    sample_sum = 0.0
    sample_n = 0
    faults: list[dict[str, Any]] = []
    seen_faults: set[str] = set()
    max_misses = None
    dropped = None
    cycle_times: list[int] = []
    for m in reader.messages(wanted):
        if m.topic == CYCLE:
            rec = _record(m)
            if rec is None:
                continue
            ns = m.log_time_ns
            cycle_times.append(ns)
            phase = rec.get("phase")
            phase = phase if isinstance(phase, str) and phase else "?"
            if not segments or segments[-1]["phase"] != phase:
                segments.append({"phase": phase, "start_ns": ns, "end_ns": ns, "cycles": 0})
            segments[-1]["end_ns"] = ns
            segments[-1]["cycles"] += 1
            force = _num(rec.get("force_n"))
            if force is not None:
                if peak is None or force > peak:
                    peak, peak_ns, peak_phase = force, ns, phase
                if phase == "sample":
                    sample_sum += force
                    sample_n += 1
            new = rec.get("new_fault") or ""
            latched = rec.get("fault") or ""
            for reason in (new, latched):
                if isinstance(reason, str) and reason and reason not in seen_faults:
                    seen_faults.add(reason)
                    faults.append({"ns": ns, "source": CYCLE, "reason": reason, "phase": phase})
            misses = _num(rec.get("deadline_misses"))
            if misses is not None:
                max_misses = int(misses) if max_misses is None else max(max_misses, int(misses))
            d = _num(rec.get("dropped_records"))
            if d is not None:
                dropped = int(d)
        elif m.topic == LOG:
            try:
                event = m.json()
            except (ValueError, LogError):
                continue
            level = event.get("level") if isinstance(event, dict) else None
            if isinstance(level, int) and level >= ERROR_LEVEL:
                faults.append(
                    {
                        "ns": m.log_time_ns,
                        "source": LOG,
                        "reason": str(event.get("message", "")),
                        "level": LOG_LEVELS.get(level, str(level)),
                    }
                )
    reader.ensure_complete()
    t0 = reader.start_ns if reader.start_ns is not None else 0

    def rel(ns: int) -> float:
        return round((ns - t0) / 1e9, 6)

    period_ns = 0
    if len(cycle_times) >= 2:
        steps = sorted(b - a for a, b in itertools.pairwise(cycle_times))
        period_ns = steps[len(steps) // 2]
    phases = []
    for i, seg in enumerate(segments):
        end = segments[i + 1]["start_ns"] if i + 1 < len(segments) else seg["end_ns"] + period_ns
        phases.append(
            {
                "phase": seg["phase"],
                "start_s": rel(seg["start_ns"]),
                "duration_s": round((end - seg["start_ns"]) / 1e9, 6),
                "cycles": seg["cycles"],
            }
        )
    duration = reader.duration_s
    topics = []
    for topic in sorted(set(reader.schemas) | set(reader.counts)):
        n = reader.counts.get(topic, 0)
        lo, hi = reader.spans.get(topic, (0, 0))
        span = (hi - lo) / 1e9 if hi > lo else duration
        rate = (n - 1) / span if n >= 2 and span > 0 else None
        topics.append(
            {
                "topic": topic,
                "schema": reader.schemas.get(topic, ""),
                "count": n,
                "rate_hz": _round(rate, 3),
            }
        )
    faults.sort(key=lambda f: f["ns"])
    for f in faults:
        f["time_s"] = rel(f.pop("ns"))
    session = reader.metadata.get("session", {})
    result: dict[str, Any] = {
        "file": reader.path,
        "status": reader.status,
        "indexed": reader.indexed,
        "size_bytes": reader.size,
        "messages": reader.messages_read,
        "start_utc": (
            datetime.fromtimestamp(reader.start_ns / 1e9, UTC)
            .isoformat(timespec="milliseconds")
            .replace("+00:00", "Z")
            if reader.start_ns is not None
            else None
        ),
        "duration_s": round(duration, 6),
        "session": dict(session),
        "metadata": sorted(reader.metadata),
        "topics": topics,
        "phases": phases,
        "final_phase": phases[-1]["phase"] if phases else None,
        "peak_force_n": _round(peak),
        "peak_force_time_s": rel(peak_ns) if peak is not None else None,
        "peak_force_phase": peak_phase if peak is not None else None,
        "mean_sample_force_n": _round(sample_sum / sample_n) if sample_n else None,
        "sample_cycles": sample_n,
        "faults": faults,
        "max_deadline_misses": max_misses,
        "dropped_records": dropped,
        "truncated": reader.status == "truncated",
        "warning": reader.warning,
    }
    return result, reader.warning


def _fmt(value: Any, spec: str, none: str = "-") -> str:
    return none if value is None else format(value, spec)


def format_info(r: dict[str, Any]) -> str:
    """The compact human table of :func:`info`'s result."""
    lines = []
    mode = "indexed" if r["indexed"] else "streamed, no index"
    lines.append(f"file      {r['file']}  ({r['status']}, {mode}, {r['size_bytes']} bytes)")
    lines.append(
        f"start     {r['start_utc'] or '-'}   duration {r['duration_s']:.3f} s   "
        f"messages {r['messages']}"
    )
    s = r["session"]
    if s:
        lines.append("session   " + "  ".join(f"{k} {v}" for k, v in s.items()))
    if r["metadata"]:
        lines.append("metadata  " + ", ".join(r["metadata"]))
    lines.append("")
    width = max([len(t["topic"]) for t in r["topics"]] + [5])
    swidth = max([len(t["schema"]) for t in r["topics"]] + [6])
    lines.append(f"{'topic':<{width}}  {'schema':<{swidth}}  {'count':>7}  {'rate Hz':>8}")
    for t in r["topics"]:
        lines.append(
            f"{t['topic']:<{width}}  {t['schema']:<{swidth}}  {t['count']:>7}  "
            f"{_fmt(t['rate_hz'], '8.2f'):>8}"
        )
    lines.append("")
    if r["phases"]:
        pwidth = max([len(p["phase"]) for p in r["phases"]] + [5])
        lines.append(f"{'phase':<{pwidth}}  {'start s':>8}  {'duration s':>10}  {'cycles':>6}")
        for p in r["phases"]:
            lines.append(
                f"{p['phase']:<{pwidth}}  {p['start_s']:>8.3f}  {p['duration_s']:>10.3f}  "
                f"{p['cycles']:>6}"
            )
    else:
        lines.append("phases    none (no /swabd/cycle messages)")
    lines.append("")
    if r["peak_force_n"] is not None:
        lines.append(
            f"force     peak {r['peak_force_n']:.3f} N at {r['peak_force_time_s']:.3f} s "
            f"({r['peak_force_phase']})   mean in sample "
            f"{_fmt(r['mean_sample_force_n'], '.3f')} N ({r['sample_cycles']} cycles)"
        )
    else:
        lines.append("force     -")
    if r["faults"]:
        for i, f in enumerate(r["faults"]):
            label = "faults   " if i == 0 else "         "
            lines.append(f"{label} {f['time_s']:8.3f} s  {f['reason']}  [{f['source']}]")
    else:
        lines.append("faults    none")
    lines.append(
        f"deadline misses max {_fmt(r['max_deadline_misses'], 'd')}   "
        f"dropped records {_fmt(r['dropped_records'], 'd')}"
    )
    return "\n".join(lines)


# -- plot ---------------------------------------------------------------------------------------

_PLOT_FIELDS = (
    "force_n",
    "soft_limit_n",
    "hard_limit_n",
    *(f"tactile_{a}_px" for a in "xyz"),
    *(f"target_tactile_{a}_px" for a in "xyz"),
    *(f"virtual_force_{a}_n" for a in "xyz"),
    *(f"cmd_v{a}_mps" for a in "xyz"),
    "gripper_kpa",
    "sensor_kpa",
)


_XYZ = tuple(enumerate("xyz"))


def cycle_series(reader: LogReader) -> dict[str, Any]:
    """The plotted cycle fields as float arrays (NaN where null), ``t_s`` and ``phase``."""
    import numpy as np

    times: list[int] = []
    phases: list[str] = []
    faults: list[tuple[int, str]] = []
    cols: dict[str, list[float]] = {k: [] for k in _PLOT_FIELDS}
    nan = float("nan")
    for m in reader.messages([CYCLE]):
        rec = _record(m)
        if rec is None:
            continue
        times.append(m.log_time_ns)
        phase = rec.get("phase")
        phases.append(phase if isinstance(phase, str) and phase else "?")
        new_fault = rec.get("new_fault")
        if isinstance(new_fault, str) and new_fault:
            faults.append((m.log_time_ns, new_fault))
        for k, col in cols.items():
            v = _num(rec.get(k))
            col.append(nan if v is None else v)
    reader.ensure_complete()
    t0 = reader.start_ns if reader.start_ns is not None else (times[0] if times else 0)
    out: dict[str, Any] = {k: np.asarray(v, dtype=float) for k, v in cols.items()}
    out["t_s"] = (np.asarray(times, dtype=np.int64) - t0) / 1e9
    out["phase"] = phases
    out["faults"] = [((ns - t0) / 1e9, reason) for ns, reason in faults]
    return out


#: phase band colours (ColorBrewer Paired; drawn at alpha 0.25); faults are red
PHASE_COLOURS = {
    "idle": "#bdbdbd",
    "prepare": "#a6cee3",
    "grip": "#b2df8a",
    "locate": "#fdbf6f",
    "approach": "#cab2d6",
    "insert": "#ffff99",
    "sample": "#33a02c",
    "retract": "#1f78b4",
    "done": "#6a3d9a",
    "safe_retract": "#fb9a99",
    "hold": "#e31a1c",
}


def _phase_colours() -> dict[str, Any]:
    return {**PHASE_COLOURS, "?": "#ffffff"}


def plot(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    width_px: int = 1400,
    height_px: int = 1200,
    dpi: int = 100,
) -> str | None:
    """Write the PNG; returns the warning line for an incomplete file (or None)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.patches import Patch
    except ImportError:
        raise LogError(
            "swabd log plot needs matplotlib: pip install 'matplotlib>=3.7,<4'"
        ) from None
    if width_px < 200 or height_px < 200:
        raise LogError(f"plot size {width_px}x{height_px} px is too small (at least 200x200)")
    reader = LogReader(path)
    s = cycle_series(reader)
    t = s["t_s"]
    if len(t) == 0:
        raise LogError(f"{reader.path}: no {CYCLE} messages to plot")

    colours = _phase_colours()
    bands = []  # (phase, start, end)
    period = float(_median_step(t))
    start = 0
    for i in range(1, len(t) + 1):
        if i == len(t) or s["phase"][i] != s["phase"][start]:
            end = t[i] if i < len(t) else t[-1] + period
            bands.append((s["phase"][start], float(t[start]), float(end)))
            start = i

    fig, axes = plt.subplots(
        5,
        1,
        sharex=True,
        figsize=(width_px / dpi, height_px / dpi),
        dpi=dpi,
        layout="constrained",
    )
    panels = [
        ("contact force, N", [("force_n", "force_n", "C0", "-")]),
        (
            "tactile error, px",
            [(f"tactile_{a}", f"{a}: tactile - target", f"C{i}", "-") for i, a in enumerate("xyz")],
        ),
        (
            "virtual force, N",
            [(f"virtual_force_{a}_n", f"virtual_force_{a}_n", f"C{i}", "-") for i, a in _XYZ],
        ),
        (
            "commanded velocity, mm/s",
            [(f"cmd_v{a}_mps", f"cmd_v{a}", f"C{i}", "-") for i, a in enumerate("xyz")],
        ),
        (
            "pressure, kPa",
            [("gripper_kpa", "gripper_kpa", "C0", "-"), ("sensor_kpa", "sensor_kpa", "C1", "-")],
        ),
    ]
    for ax, (ylabel, lines) in zip(axes, panels, strict=True):
        for phase, a, b in bands:
            ax.axvspan(a, b, color=colours.get(phase, colours["?"]), alpha=0.25, lw=0)
        for key, label, colour, style in lines:
            if key.startswith("tactile_") and not key.endswith("_px"):
                axis = key[-1]
                y = s[f"tactile_{axis}_px"] - s[f"target_tactile_{axis}_px"]
            else:
                y = s[key] * (1000.0 if key.startswith("cmd_v") else 1.0)
            ax.plot(t, y, color=colour, ls=style, lw=1.2, label=label)
        if ylabel.startswith("contact"):
            for key, colour in (("soft_limit_n", "orange"), ("hard_limit_n", "red")):
                y = s[key]
                if (y == y).any():  # not all NaN
                    ax.plot(t, y, color=colour, ls="--", lw=1.2, label=key)
            for i, (tf, reason) in enumerate(s["faults"]):
                ax.axvline(tf, color="red", lw=1.5, label="fault" if i == 0 else None)
                ax.annotate(
                    reason,
                    (tf, 1.0),
                    xycoords=("data", "axes fraction"),
                    xytext=(3, -12),
                    textcoords="offset points",
                    color="red",
                    fontsize="small",
                )
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", fontsize="small", ncol=4, framealpha=0.8)
    axes[-1].set_xlabel("time since start of log, s")
    axes[-1].set_xlim(float(t[0]), float(t[-1]) + period)
    seen = list(dict.fromkeys(p for p, _, _ in bands))
    handles = [Patch(color=colours.get(p, colours["?"]), alpha=0.5, label=p) for p in seen]
    fig.legend(
        handles=handles,
        loc="outside lower center",
        ncol=min(len(handles), 11),
        title="phase",
        fontsize="small",
    )
    title = f"{Path(reader.path).name} ({reader.status}), {reader.duration_s:.2f} s"
    fig.suptitle(title)
    try:
        fig.savefig(out, dpi=dpi, format="png")
    except OSError as exc:
        raise LogError(f"{out}: cannot write ({exc.strerror or exc})") from None
    finally:
        plt.close(fig)
    return reader.warning


def _median_step(t: Any) -> float:
    import numpy as np

    if len(t) < 2:
        return 0.008
    return float(np.median(np.diff(t)))


# -- export -------------------------------------------------------------------------------------

ENVELOPE = ("log_time_ns", "sequence")


def flatten(obj: Any, prefix: str = "", out: dict[str, Any] | None = None) -> dict[str, Any]:
    """Nested objects -> dotted keys; lists stay values (CSV writes them as JSON)."""
    out = {} if out is None else out
    if isinstance(obj, dict):
        for k, v in obj.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if isinstance(v, dict) and v:
                flatten(v, key, out)
            else:
                out[key] = v
    else:
        out[prefix or "value"] = obj
    return out


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, dict | list):
        return json.dumps(value, separators=(",", ":"))
    return str(value)


def _is_image(schema: str) -> bool:
    return schema.endswith("Image")


def export(
    path: str | os.PathLike[str],
    topic: str,
    fmt: str = "csv",
    out: IO[str] | None = None,
    keep_image_data: bool = False,
) -> tuple[int, list[str]]:
    """Write one row per message of ``topic`` to ``out`` (default stdout).

    CSV: columns ``log_time_ns``, ``sequence``, then the union of the (flattened, dotted)
    payload keys in first-seen order; image ``data`` is elided (``<N bytes elided>``) unless
    ``keep_image_data``. JSONL: one object per line, ``log_time_ns``, ``sequence`` and the
    payload's own keys (nested as logged). Returns (rows, stderr lines).
    """
    if fmt not in ("csv", "jsonl"):
        raise LogError(f"unknown export format {fmt!r} (csv or jsonl)")
    out = sys.stdout if out is None else out
    reader = LogReader(path)
    notes: list[str] = []
    if reader.complete and topic not in reader.schemas:
        raise LogError(_no_topic(reader, topic))

    def payloads() -> Iterator[tuple[LogMessage, Any]]:
        for m in reader.messages([topic]):
            try:
                yield m, m.json()
            except ValueError as exc:
                raise LogError(
                    f"{reader.path}: {topic} message at {m.log_time_ns} ns is not JSON ({exc})"
                ) from None

    rows = 0
    if fmt == "jsonl":
        for m, payload in payloads():
            row = {"log_time_ns": m.log_time_ns, "sequence": m.sequence}
            if isinstance(payload, dict):
                row.update(payload)
            else:
                row["value"] = payload
            out.write(json.dumps(row, separators=(",", ":")) + "\n")
            rows += 1
    else:
        # pass 1: the columns (union of keys, first-seen order); pass 2: the rows
        columns: dict[str, None] = dict.fromkeys(ENVELOPE)
        image = False
        for m, payload in payloads():
            image = image or _is_image(m.schema)
            columns.update(dict.fromkeys(flatten(payload)))
        if topic not in reader.schemas:
            raise LogError(_no_topic(reader, topic))
        elided = 0
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(list(columns))
        for m, payload in payloads():
            flat = flatten(payload)
            if image and not keep_image_data and isinstance(flat.get("data"), str):
                nbytes = len(flat["data"]) * 3 // 4 - flat["data"][-2:].count("=")
                flat["data"] = f"<{nbytes} bytes elided>"
                elided += 1
            flat["log_time_ns"] = m.log_time_ns
            flat["sequence"] = m.sequence
            writer.writerow([_cell(flat.get(c)) for c in columns])
            rows += 1
        if elided:
            notes.append(
                f"swabd: {topic}: image data elided in {elided} CSV rows "
                "(--keep-data or --jsonl for the bytes)"
            )
    if topic not in reader.schemas:
        raise LogError(_no_topic(reader, topic))
    if reader.warning:
        notes.append(reader.warning)
    return rows, notes


def _no_topic(reader: LogReader, topic: str) -> str:
    known = ", ".join(sorted(reader.schemas)) or "none"
    return f"{reader.path}: no topic {topic} (topics: {known})"


# -- CLI ----------------------------------------------------------------------------------------


def add_parsers(sub: Any, add_config: Any) -> None:
    """Add ``info``, ``plot`` and ``export`` to the ``swabd log`` subparsers."""
    p = sub.add_parser("info", help="duration, topics, phases, forces, faults of a log")
    add_config(p)
    p.add_argument("file", help="MCAP log")
    p.add_argument("--json", action="store_true", help="last stdout line: one JSON object")

    p = sub.add_parser("plot", help="force, tactile error, virtual force, velocity, pressures")
    add_config(p)
    p.add_argument("file", help="MCAP log")
    p.add_argument("-o", "--out", required=True, help="output PNG")
    p.add_argument("--width", type=int, default=1400, help="width in pixels (default 1400)")
    p.add_argument("--height", type=int, default=1200, help="height in pixels (default 1200)")

    p = sub.add_parser("export", help="one topic as CSV or JSON lines")
    add_config(p)
    p.add_argument("file", help="MCAP log")
    p.add_argument("--topic", required=True, help="topic, e.g. /swabd/cycle")
    fmt = p.add_mutually_exclusive_group()
    fmt.add_argument("--csv", dest="fmt", action="store_const", const="csv", help="CSV (default)")
    fmt.add_argument("--jsonl", dest="fmt", action="store_const", const="jsonl", help="JSON lines")
    p.add_argument("--keep-data", action="store_true", help="CSV: keep base64 image data")
    p.add_argument("-o", "--out", help="output file (default: stdout)")


def run_cli(args: argparse.Namespace) -> int:
    """``swabd log info|plot|export``; raises :class:`LogError` (a ValueError) for bad input."""
    try:
        return _run(args)
    except BrokenPipeError:  # `swabd log ... | head`: not an error
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


def _run(args: argparse.Namespace) -> int:
    cmd = args.log_command
    if cmd == "info":
        result, warning = info(args.file)
        if warning:
            print(warning, file=sys.stderr)
        if args.json:
            print(json.dumps(result, allow_nan=False))
        else:
            print(format_info(result))
        sys.stdout.flush()
        return 0
    if cmd == "plot":
        warning = plot(args.file, args.out, args.width, args.height)
        if warning:
            print(warning, file=sys.stderr)
        print(f"{args.out}: written")
        sys.stdout.flush()
        return 0
    if cmd == "export":
        fmt = args.fmt or "csv"
        if args.out:
            tmp = f"{args.out}.part"
            try:
                with open(tmp, "w", newline="", encoding="utf-8") as f:
                    _, notes = export(args.file, args.topic, fmt, f, args.keep_data)
                os.replace(tmp, args.out)
            except OSError as exc:
                raise LogError(f"{args.out}: cannot write ({exc.strerror or exc})") from None
            finally:
                with contextlib.suppress(OSError):
                    os.remove(tmp)
        else:
            _, notes = export(args.file, args.topic, fmt, sys.stdout, args.keep_data)
            sys.stdout.flush()
        for line in notes:
            print(line, file=sys.stderr)
        return 0
    raise LogError(f"swabd log {cmd}: not available")

"""Recovery of MCAP files that were never finished (SIGKILL, power loss).

Such a file has no summary and no footer, and its last record may be cut off. :func:`scan`
reads it record by record from the start and stops at the first record that is truncated
or corrupt (a chunk whose zstd data or CRC is wrong); everything before it is kept: every
complete chunk's schemas, channels and messages, the metadata and attachments.
:func:`recover` writes that into ``NAME.recovered.mcap`` next to the original (which is kept),
a valid indexed file whose header library ends in "(recovered by swabd)" and which carries a
``recovery`` metadata record (source, where and why reading stopped). Unreadable input (not
MCAP, too short) raises a one-line ``LogError`` naming the file.

:func:`find_unfinished` and :func:`recover_unfinished` are the start-up scan that ``swabd run``
and ``swabd sim --log`` run before a new log starts. Only *reading* an unfinished file, without
writing one, is :class:`swabd.log.reader.LogReader`'s job; it also shows the complete records at
the head of a cut chunk, which this module leaves out so that a recovered file holds only whole,
CRC-checked chunks.
"""

from __future__ import annotations

import io
import mmap
import os
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, IndexType, Writer

from swabd.core.errors import LogError
from swabd.log.reader import FOOTER_LENGTH, MAGIC, RECOVERED_SUFFIX

_KNOWN_OPCODES = {int(op) for op in Opcode}


@dataclass
class ScanResult:
    """What :func:`scan` could read from a file."""

    path: Path
    size: int
    complete: bool  # the footer and the closing magic are present
    stopped_at: int  # byte offset where reading stopped (== size when it read everything)
    reason: str  # why it stopped early ('' when complete)
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    chunks: int = 0


@dataclass(frozen=True)
class RecoveryReport:
    source: Path
    output: Path | None  # the recovered file, None when the source was complete
    complete: bool  # the source was a finished file: nothing to recover
    messages: int  # messages in the output (or in the complete source)
    chunks: int  # complete chunks read
    metadata: int
    stopped_at: int  # byte offset where reading stopped
    size: int
    reason: str  # why reading stopped ('' when complete)

    def summary(self) -> str:
        if self.complete:
            return f"{self.source}: complete ({self.messages} messages); nothing to recover"
        return (
            f"{self.source}: unfinished ({self.reason} at byte {self.stopped_at} of "
            f"{self.size}); recovered {self.messages} messages from {self.chunks} chunks "
            f"into {self.output}"
        )


def is_complete(path: str | Path) -> bool:
    """Whether ``path`` ends with a footer record and the closing magic (cheap: 37 bytes)."""
    tail = FOOTER_LENGTH + 9 + len(MAGIC)
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            if size < len(MAGIC) + tail:
                return False
            f.seek(size - tail)
            data = f.read(tail)
    except OSError:
        return False
    opcode, length = struct.unpack_from("<BQ", data)
    return data.endswith(MAGIC) and opcode == Opcode.FOOTER and length == FOOTER_LENGTH


def scan(path: str | Path) -> ScanResult:
    """Read every complete record of ``path``; stop at the first truncated or corrupt one."""
    path = Path(path)
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise LogError(f"{path}: cannot open: {exc.strerror}") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        if size < len(MAGIC):
            raise LogError(f"{path}: not an MCAP file (only {size} bytes)")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            if data[: len(MAGIC)] != MAGIC:
                raise LogError(f"{path}: not an MCAP file (bad magic)")
            return _scan(path, data, size)


def _scan(path: Path, data: mmap.mmap, size: int) -> ScanResult:
    result = ScanResult(path=path, size=size, complete=False, stopped_at=len(MAGIC), reason="")
    pos = len(MAGIC)
    while True:
        if pos == size:
            result.reason = "no footer"
            break
        if pos + 9 > size:
            result.reason = "truncated record header"
            break
        opcode, length = struct.unpack_from("<BQ", data, pos)
        end = pos + 9 + length
        if opcode == 0 or (opcode < 0x80 and opcode not in _KNOWN_OPCODES):
            result.reason = f"invalid record (opcode 0x{opcode:02x})"
            break
        if end > size:
            name = _opcode_name(opcode)
            result.reason = f"truncated {name} record ({size - pos - 9} of {length} bytes)"
            break
        stream = ReadDataStream(io.BytesIO(data[pos + 9 : end]))
        try:
            if opcode == Opcode.FOOTER:
                Footer.read(stream)
                if data[end : end + len(MAGIC)] != MAGIC:
                    result.reason = "footer without closing magic"
                    break
                result.complete = True
                pos = size
                break
            _read_record(result, opcode, stream, length)
        except Exception as exc:  # corrupt content: keep what came before
            result.reason = f"corrupt {_opcode_name(opcode)} record ({exc})"
            break
        pos = end
    result.stopped_at = pos
    return result


def _read_record(result: ScanResult, opcode: int, stream: ReadDataStream, length: int) -> None:
    if opcode == Opcode.HEADER:
        result.header = Header.read(stream)
    elif opcode == Opcode.SCHEMA:
        schema = Schema.read(stream)
        result.schemas.setdefault(schema.id, schema)
    elif opcode == Opcode.CHANNEL:
        channel = Channel.read(stream)
        result.channels.setdefault(channel.id, channel)
    elif opcode == Opcode.MESSAGE:
        result.messages.append(Message.read(stream, length))
    elif opcode == Opcode.CHUNK:
        chunk = Chunk.read(stream)
        records = breakup_chunk(chunk, validate_crc=True)  # all or nothing per chunk
        for record in records:
            if isinstance(record, Schema):
                result.schemas.setdefault(record.id, record)
            elif isinstance(record, Channel):
                result.channels.setdefault(record.id, record)
            elif isinstance(record, Message):
                result.messages.append(record)
        result.chunks += 1
    elif opcode == Opcode.METADATA:
        result.metadata.append(Metadata.read(stream))
    elif opcode == Opcode.ATTACHMENT:
        result.attachments.append(Attachment.read(stream))
    # indexes, statistics, data end, summary offsets: rebuilt by the writer, skipped here


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f"0x{opcode:02x}"


def recovered_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.stem + RECOVERED_SUFFIX)


def recover(path: str | Path, output: str | Path | None = None) -> RecoveryReport:
    """Recover the unfinished MCAP ``path`` into ``output`` (default ``NAME.recovered.mcap``).

    A complete file is left alone (``report.complete``, ``report.output is None``). The
    original is never modified; the output is written to a temporary name and renamed.
    """
    result = scan(path)
    src = Path(path)
    if result.complete:
        return RecoveryReport(
            source=src,
            output=None,
            complete=True,
            messages=len(result.messages),
            chunks=result.chunks,
            metadata=len(result.metadata),
            stopped_at=result.stopped_at,
            size=result.size,
            reason="",
        )
    out = Path(output) if output is not None else recovered_path(src)
    written = _write(result, out)
    return RecoveryReport(
        source=src,
        output=out,
        complete=False,
        messages=written,
        chunks=result.chunks,
        metadata=len(result.metadata),
        stopped_at=result.stopped_at,
        size=result.size,
        reason=result.reason,
    )


def _write(result: ScanResult, out: Path) -> int:
    tmp = out.with_name(out.name + ".tmp")
    written = 0
    with open(tmp, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD, index_types=IndexType.ALL)
        header = result.header
        writer.start(
            profile=header.profile if header else "",
            library=(header.library if header else "") + " (recovered by swabd)",
        )
        for meta in result.metadata:
            if meta.name != "recovery":  # a file recovered twice keeps only the newest record
                writer.add_metadata(meta.name, meta.metadata)
        writer.add_metadata(
            "recovery",
            {
                "source": str(result.path),
                "source_size_bytes": str(result.size),
                "stopped_at_byte": str(result.stopped_at),
                "reason": result.reason,
                "chunks": str(result.chunks),
            },
        )
        schema_ids = {
            sid: writer.register_schema(s.name, s.encoding, s.data)
            for sid, s in result.schemas.items()
        }
        channel_ids: dict[int, int] = {}
        for cid, channel in result.channels.items():
            channel_ids[cid] = writer.register_channel(
                topic=channel.topic,
                message_encoding=channel.message_encoding,
                schema_id=schema_ids.get(channel.schema_id, 0),
                metadata=channel.metadata,
            )
        for message in result.messages:
            channel_id = channel_ids.get(message.channel_id)
            if channel_id is None:  # a message whose channel never made it to disk
                continue
            writer.add_message(
                channel_id, message.log_time, message.data, message.publish_time, message.sequence
            )
            written += 1
        for att in result.attachments:
            writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
        writer.finish()
        stream.flush()
        os.fsync(stream.fileno())
    os.replace(tmp, out)
    return written


def find_unfinished(directory: str | Path) -> list[Path]:
    """The ``*.mcap`` files under ``directory`` (not recursive) that have no footer and no
    ``NAME.recovered.mcap`` next to them yet: the start-up scan, run before a new log starts."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = []
    for path in sorted(directory.glob("*.mcap")):
        if path.name.endswith(RECOVERED_SUFFIX) or recovered_path(path).exists():
            continue
        if not is_complete(path):
            found.append(path)
    return found


def recover_unfinished(directory: Path) -> None:
    """The start-up scan of ``swabd run`` and ``swabd sim --log``, before a new log starts:
    every log left unfinished in ``directory`` (SIGKILL, power loss) becomes a valid file; one
    line each on stderr, and an unreadable file is reported and skipped."""
    for path in find_unfinished(directory):
        try:
            print(recover(path).summary(), file=sys.stderr)
        except LogError as exc:
            print(f"swabd: {exc}", file=sys.stderr)

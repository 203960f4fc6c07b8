"""The one MCAP log writer (docs/logging.md): a bounded queue in front of one writer thread.

The control cycle only calls :meth:`LogWriter.log` (and :meth:`~LogWriter.image`,
:meth:`~LogWriter.pose`, :meth:`~LogWriter.event`). Each appends a tuple to a
``collections.deque`` and returns: no lock, no JSON, no compression, no disk. When the queue
holds ``queue_capacity_records`` records, or its records would keep more than
``queue_capacity_bytes`` of tactile frames alive, the oldest records are dropped and counted
(:attr:`LogWriter.dropped`, :attr:`LogWriter.dropped_bytes`); the writer thread reports a
changed count on ``/swabd/log`` as a WARNING, at most once a second.

Byte accounting: each record carries the bytes it keeps alive (the frame's ``nbytes``; a frame
held by several records is counted in each, so the sum bounds what the queue pins). Each
counter has one writing thread (the producer: bytes enqueued and dropped when full; the writer
thread: bytes taken, counted once the record is written, so the one being written still
counts), so no lock is needed; a stale read only overestimates what is queued.

The writer thread serialises (``json.dumps(..., allow_nan=False)``; non-finite floats become
``null``, numpy values Python ones), JPEG-encodes images, writes zstd chunks of
``chunk_size_bytes`` and calls ``mcap.writer.Writer.flush()`` every ``flush_interval_s``: the
chunk in progress is closed and handed to the kernel (and fsync'ed when ``fsync`` is set), so
after a SIGKILL everything older than about one flush interval is on disk in complete chunks
(see :mod:`swabd.log.recover`). Files rotate by size or by log-time duration into
``NAME-0001.mcap``, ``NAME-0002.mcap``, ... each complete with its own metadata.

Disk budget: :func:`check_disk_budget` refuses to start motion when less than
``min_free_disk_bytes`` are free on the log's file system; while logging, the writer checks at
every flush and, below ``reserve_free_disk_bytes``, finishes the file, stops writing (later
records are counted as dropped) and sets :attr:`LogWriter.error`, so the log never fills the
disk and the caller can stop the sampling.

Real-time note: the writer thread holds the GIL while it serialises one record (tens of us).
A cycle thread waiting for the GIL waits at most ``sys.getswitchinterval()`` (5 ms by
default); a real-time process should lower it (e.g. ``sys.setswitchinterval(0.0005)``).
"""

from __future__ import annotations

import base64
import collections
import importlib.metadata
import json
import math
import os
import platform
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.writer import CompressionType, IndexType, Writer

from swabd.core.config import ConfigError, param, settings_class
from swabd.log import schemas
from swabd.log.schemas import ERROR, WARNING
from swabd.log.topics import (
    TOPIC_CYCLE,
    TOPIC_FRAME,
    TOPIC_IMAGE,
    TOPIC_INPUT,
    TOPIC_LOG,
    TOPIC_POSE,
)

IMAGE_FRAME_ID = "tactile_camera"
POSE_FRAME_ID = "base"

# The writer thread's own pacing, not configuration: [log] flush_interval_s is the guarantee
# (everything older is on disk), these only keep it.
_POLL_S = 0.01  # how often the writer thread looks at the queue
_DROP_REPORT_INTERVAL_S = 1.0  # dropped records are reported at most once a second (no flood)
_FLUSH_MARGIN_S = 0.05  # flushes start this much before flush_interval_s is up

# record kinds in the queue
_MESSAGE, _IMAGE, _POSE, _EVENT, _FRAME = 0, 1, 2, 3, 4
#: topics registered with their first message, not when a file opens: only the daemon has
#: inputs outside the cycle, so a simulation log does not carry an empty channel
_ON_FIRST_MESSAGE = frozenset({TOPIC_INPUT})
#: flat swabd records (their schema allows no other field): no foxglove ``timestamp`` added
_FLAT_TOPICS = frozenset({TOPIC_CYCLE, TOPIC_INPUT})


@settings_class
class LogSettings:
    """``[log]``: the MCAP writer (swabd/log/writer.py)."""

    queue_capacity_records: int = param("records the queue holds before it drops", min=16)
    queue_capacity_bytes: int = param(
        "frame bytes the queued records may keep alive before it drops", min=8 * 1024 * 1024
    )
    chunk_size_bytes: int = param("uncompressed chunk size", min=1024, max=64 * 1024 * 1024)
    flush_interval_s: float = param("chunk flush interval", min=0.05, max=10.0)
    image_rate_hz: float = param("tactile image rate, 0 = no images", min=0.0, max=1000.0)
    jpeg_quality: int = param("JPEG quality of the tactile images", min=1, max=100)
    rotate_max_bytes: int = param("start a new file beyond this size, 0 = never", min=0)
    rotate_max_duration_s: float = param("start a new file after this, 0 = never", min=0.0)
    min_free_disk_bytes: int = param("free space needed to start motion", min=0)
    reserve_free_disk_bytes: int = param("logging stops below this free space", min=0)
    fsync: bool = param("fsync the file at every flush (power loss)")
    lossless_frames: bool = param("log every tactile frame as PNG (replay from pixels)")

    def validate(self) -> None:
        if self.reserve_free_disk_bytes > self.min_free_disk_bytes:
            raise ConfigError(
                f"reserve_free_disk_bytes = {self.reserve_free_disk_bytes} must be <= "
                f"min_free_disk_bytes = {self.min_free_disk_bytes}"
            )


def check_disk_budget(path: str | Path, settings: LogSettings) -> str:
    """'' when the log at ``path`` (a file or its directory) may start, else a one-line reason."""
    path = Path(path)
    directory = path.parent if path.suffix == ".mcap" else path
    existing = directory
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not os.access(existing, os.W_OK):
        return f"log disk budget: {existing} is not writable"
    free = shutil.disk_usage(existing).free
    if free < settings.min_free_disk_bytes:
        return (
            f"log disk budget: {_mb(free)} free on {existing} < "
            f"{_mb(settings.min_free_disk_bytes)} (min_free_disk_bytes)"
        )
    return ""


def _mb(n: int) -> str:
    return f"{n / 1e6:.0f} MB"


def rotated_path(path: Path, index: int) -> Path:
    """The ``index``-th file of a rotated log: 0 is ``path`` itself, then ``NAME-0001.mcap``."""
    if index == 0:
        return path
    return path.with_name(f"{path.stem}-{index:04d}{path.suffix or '.mcap'}")


def to_json_value(value: Any) -> Any:
    """``value`` with non-finite floats as None and numpy scalars/arrays as Python values."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: to_json_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json_value(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_json_value(value.tolist())
    if isinstance(value, np.generic):
        return to_json_value(value.item())
    return value


def _default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def dumps(message: Any) -> bytes:
    """Compact JSON bytes of ``message``; NaN and infinities are written as ``null``."""
    try:
        text = json.dumps(message, allow_nan=False, separators=(",", ":"), default=_default)
    except ValueError:  # a non-finite float somewhere: convert and retry
        text = json.dumps(
            to_json_value(message), allow_nan=False, separators=(",", ":"), default=_default
        )
    return text.encode()


def _stamp(log_time_ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(log_time_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def swabd_version() -> str:
    """The installed swabd version ("unknown" when running from a bare source tree)."""
    try:
        return importlib.metadata.version("swabd")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def rotvec_to_quaternion(rotvec: Any) -> dict[str, float]:
    """A rotation vector as a foxglove.Quaternion ``{x, y, z, w}``."""
    rx, ry, rz = (float(v) for v in rotvec)
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        return {"x": 0.5 * rx, "y": 0.5 * ry, "z": 0.5 * rz, "w": 1.0}
    s = math.sin(0.5 * angle) / angle
    return {"x": rx * s, "y": ry * s, "z": rz * s, "w": math.cos(0.5 * angle)}


class LogWriter:
    """One MCAP log: ``start()``, then ``log()``/``image()``/``pose()``/``event()``, ``finish()``.

    ``metadata`` maps record name -> {key: text} (docs/logging.md: config, calibration,
    software, host, session); every file of a rotated log carries it. ``cycle_fields`` (field
    -> "number"/"integer"/"boolean"/"string") defines ``swabd.Cycle``; default
    :data:`swabd.log.schemas.CYCLE_FIELDS`; a cycle record must have exactly these fields
    (the schema has ``additionalProperties: false``). An existing file is never overwritten
    unless ``overwrite`` is set (``start()`` raises ``FileExistsError``). ``block_when_full``
    makes a full queue wait for the writer instead of dropping: for a cycle driven by a stepped
    simulation clock, which has no deadline to keep; never for the real-time loop.

    ``log``, ``image``, ``pose`` and ``event`` never block and may be called before
    ``start()`` (records wait in the queue) and after ``finish()`` (ignored). They are meant
    for one producer thread (the cycle); another thread may call them too, at the price of a
    drop count that may be off by one under contention.
    """

    def __init__(
        self,
        path: str | Path,
        settings: LogSettings,
        metadata: dict[str, dict[str, str]],
        *,
        cycle_fields: dict[str, str] | None = None,
        overwrite: bool = False,
        block_when_full: bool = False,
    ) -> None:
        for name, record in metadata.items():
            bad = [k for k, v in record.items() if not isinstance(k, str) or not isinstance(v, str)]
            if bad:
                raise TypeError(f"log metadata {name!r}: values must be strings (key {bad[0]!r})")
        self.path = Path(path)
        self.settings = settings
        self._overwrite = overwrite
        self._block_when_full = block_when_full
        self._metadata = {name: dict(record) for name, record in metadata.items()}
        fields = schemas.CYCLE_FIELDS if cycle_fields is None else cycle_fields
        self._topics: dict[str, tuple[str, dict[str, Any]]] = {
            TOPIC_CYCLE: ("swabd.Cycle", schemas.flat_object_schema("swabd.Cycle", fields)),
            TOPIC_IMAGE: ("foxglove.CompressedImage", schemas.COMPRESSED_IMAGE),
            TOPIC_LOG: ("foxglove.Log", schemas.LOG),
            TOPIC_POSE: ("foxglove.PoseInFrame", schemas.POSE_IN_FRAME),
            TOPIC_INPUT: ("swabd.Input", schemas.INPUT),
        }
        if settings.lossless_frames:
            self._topics[TOPIC_FRAME] = ("swabd.TactileFrame", schemas.TACTILE_FRAME)
        self._queue: collections.deque[tuple[Any, ...]] = collections.deque()
        # Called before each unit of work in the writer thread; the real-time loop sets it to
        # RealTimeLoop.wait_for_slack, so the writer never holds the GIL near a deadline.
        self.gate: Callable[[], None] | None = None
        self._capacity = settings.queue_capacity_records
        self._capacity_bytes = settings.queue_capacity_bytes
        # producer-side counters (the cycle thread)
        self._enqueued_bytes = 0
        self._dropped = 0  # records dropped because the queue was full
        self._dropped_full_bytes = 0
        # writer-thread counters
        self._taken_bytes = 0  # bytes of records written or discarded by the writer thread
        self._dropped_writer = 0  # records discarded by the writer (serialising, disk budget)
        self._dropped_writer_bytes = 0
        self._closed = False  # no more records accepted
        self._stop = False  # the thread drains and finishes
        self._thread: threading.Thread | None = None
        self._finish_lock = threading.RLock()
        self._finished = False
        self._error = ""
        rate = settings.image_rate_hz
        self._image_period_ns = round(1e9 / rate) if rate > 0 else 0
        self._image_due_ns: int | None = None
        # writer-thread state
        self._writer: Writer | None = None
        self._stream: Any = None
        self._channels: dict[str, int] = {}
        self._file_index = 0
        self._file_start_ns: int | None = None
        self._paths: list[Path] = []
        self._last_time_ns = 0
        self._reported_dropped = 0
        self._last_drop_report = -math.inf
        self._written = 0
        self._bad_topics: set[str] = set()

    # ---- producer side: called by the control cycle -----------------------------------

    def log(
        self,
        topic: str,
        log_time_ns: int,
        sequence: int,
        message: dict[str, Any] | Callable[[], dict[str, Any]],
        *,
        pinned_bytes: int = 0,
    ) -> None:
        """Enqueue ``message`` on ``topic``: a dict (not copied: do not change it afterwards),
        or a zero-argument callable the writer thread calls to build it (over data that must
        not change afterwards either). ``pinned_bytes``: the large buffers it keeps alive
        (a cycle record's tactile frame), counted against ``queue_capacity_bytes``."""
        self._enqueue((_MESSAGE, topic, log_time_ns, sequence, message, pinned_bytes))

    def image(self, log_time_ns: int, sequence: int, bgr: np.ndarray) -> bool:
        """Enqueue a tactile frame (BGR uint8, not copied) if one is due at ``image_rate_hz``.

        The rate limit runs on ``log_time_ns`` (so it is reproducible in simulation): frames
        are accepted on a fixed schedule of 1 / image_rate_hz. Returns whether it was taken.
        The JPEG encoding happens in the writer thread.
        """
        period = self._image_period_ns
        if period == 0 or self._closed:
            return False
        due = self._image_due_ns
        if due is not None and log_time_ns < due:
            return False
        self._image_due_ns = (
            due + period if due is not None and log_time_ns - due < period else log_time_ns + period
        )
        self._enqueue((_IMAGE, TOPIC_IMAGE, log_time_ns, sequence, bgr, bgr.nbytes))
        return True

    def frame(
        self, log_time_ns: int, sequence: int, capture_time_s: float, bgr: np.ndarray
    ) -> None:
        """Enqueue one tactile frame for lossless logging (PNG-encoded in the writer thread):
        every frame, so ``swabd log replay --from-pixels`` can run perception from pixels."""
        self._enqueue(
            (_FRAME, TOPIC_FRAME, log_time_ns, sequence, (capture_time_s, bgr), bgr.nbytes)
        )

    def pose(self, log_time_ns: int, sequence: int, position_m: Any, rotvec_rad: Any) -> None:
        """Enqueue the arm's measured tool pose (base frame; orientation as a rotation vector,
        converted to a quaternion in the writer thread). Pass tuples or fresh arrays."""
        self._enqueue((_POSE, TOPIC_POSE, log_time_ns, sequence, (position_m, rotvec_rad), 0))

    def event(self, log_time_ns: int, level: int, message: str) -> None:
        """Enqueue a foxglove.Log event (``level``: :data:`swabd.log.schemas.INFO`, ...)."""
        self._enqueue((_EVENT, TOPIC_LOG, log_time_ns, 0, (level, message), 0))

    def _enqueue(self, record: tuple[Any, ...]) -> None:
        if self._closed:
            return
        queue = self._queue
        size = record[-1]
        if self._block_when_full:
            # stepped simulation: no deadline to keep, so wait for the writer instead of
            # dropping (never in the real-time loop)
            while (
                len(queue) >= self._capacity
                or (self.queued_bytes > 0 and self.queued_bytes + size > self._capacity_bytes)
            ) and (self._thread is not None and not self._stop):
                time.sleep(_POLL_S / 10)
        # drop the oldest until the record fits in both bounds (a record larger than the whole
        # byte bound is dropped itself)
        while len(queue) >= self._capacity or (
            size and self.queued_bytes + size > self._capacity_bytes
        ):
            try:
                self._count_full_drop(queue.popleft())
            except IndexError:
                break
        if size > self._capacity_bytes - self.queued_bytes:
            self._count_full_drop(record)
            return
        self._enqueued_bytes += size
        queue.append(record)

    def _count_full_drop(self, record: tuple[Any, ...]) -> None:
        """The producer dropped ``record`` (the queue was full): counted on its side."""
        self._dropped += 1
        self._dropped_full_bytes += record[-1]
        self._enqueued_bytes -= record[-1]

    @property
    def dropped(self) -> int:
        """Records dropped so far (queue full, or logging stopped by an error)."""
        return self._dropped + self._dropped_writer

    @property
    def dropped_bytes(self) -> int:
        """The frame bytes of the records dropped so far (as counted against the bound)."""
        return self._dropped_full_bytes + self._dropped_writer_bytes

    @property
    def queued_bytes(self) -> int:
        """Frame bytes the queued records (and the one being written) keep alive."""
        return self._enqueued_bytes - self._taken_bytes

    @property
    def error(self) -> str:
        """'' while the log is healthy, else why the writer stopped writing (one line)."""
        return self._error

    @property
    def paths(self) -> list[Path]:
        """The files written so far (more than one after rotation)."""
        return list(self._paths)

    @property
    def messages_written(self) -> int:
        return self._written

    # ---- life cycle ---------------------------------------------------------------------

    def start(self) -> None:
        """Open the first file (errors surface here, in the caller) and start the thread."""
        if self._thread is not None or self._finished:
            raise RuntimeError(f"log {self.path}: already started")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._open_file()
        self._thread = threading.Thread(target=self._run, name="swabd-log", daemon=True)
        self._thread.start()

    def finish(self) -> None:
        """Drain the queue, write the summary and footer, close. Idempotent, thread-safe."""
        with self._finish_lock:
            if self._finished:
                return
            self._closed = True
            self._stop = True
            if self._thread is not None:
                self._thread.join()
            self._finished = True

    def __enter__(self) -> LogWriter:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()

    # ---- writer thread ------------------------------------------------------------------

    def _run(self) -> None:
        # Flush a little early (polling, draining and compressing take a few ms), so that at
        # any instant everything enqueued more than flush_interval_s ago is on disk.
        period = max(self.settings.flush_interval_s - _FLUSH_MARGIN_S, _POLL_S)
        next_flush = time.monotonic() + period
        try:
            while True:
                stop = self._stop
                self._drain()
                now = time.monotonic()
                if now >= next_flush or stop:
                    self._report_drops(now, force=stop)
                    if stop:
                        self._drain()
                        break
                    self._flush()
                    self._check_disk()
                    next_flush = max(next_flush + period, now + _POLL_S)
                time.sleep(_POLL_S)
        except Exception as exc:  # disk error, etc.: stop writing, keep the cycle alive
            self._error = f"log {self._current_path()}: writing failed: {exc}"
        finally:
            self._close_file()
            if self._error:
                self._discard_queue()

    def _drain(self) -> None:
        queue = self._queue
        for _ in range(len(queue)):  # a snapshot, so a busy producer cannot starve the flush
            try:
                record = queue.popleft()
            except IndexError:
                return
            if self._writer is None:  # logging stopped (disk budget): count and discard
                self._count_writer_drop(record)
                continue
            gate = self.gate
            if gate is not None:
                gate()
            self._write(record)
            self._taken_bytes += record[-1]

    def _count_writer_drop(self, record: tuple[Any, ...]) -> None:
        """The writer thread dropped ``record``: counted on its side."""
        self._dropped_writer += 1
        self._dropped_writer_bytes += record[-1]
        self._taken_bytes += record[-1]

    def _discard_queue(self) -> None:
        while self._queue:
            try:
                self._count_writer_drop(self._queue.popleft())
            except IndexError:
                break

    def _write(self, record: tuple[Any, ...]) -> None:
        kind, topic, log_time_ns, sequence, payload, _ = record
        try:
            if kind == _MESSAGE:
                # a zero-argument callable is built here, in the writer thread: the cycle
                # hands over its immutable record instead of flattening it itself
                message = payload() if callable(payload) else payload
                if (
                    topic not in _FLAT_TOPICS
                    and isinstance(message, dict)
                    and "timestamp" not in message
                ):
                    message = {"timestamp": _stamp(log_time_ns), **message}
                data = dumps(message)
            elif kind == _IMAGE:
                data = dumps(self._image_message(log_time_ns, payload))
            elif kind == _POSE:
                data = dumps(self._pose_message(log_time_ns, *payload))
            elif kind == _FRAME:
                data = dumps(self._frame_message(sequence, *payload))
            else:
                level, text = payload
                data = dumps(self._log_message(log_time_ns, level, text))
        except Exception as exc:  # a record that cannot be built or serialised is dropped
            self._dropped_writer += 1
            self._dropped_writer_bytes += record[-1]
            if topic not in self._bad_topics:
                self._bad_topics.add(topic)
                self._write_event(ERROR, f"log: cannot serialise a {topic} record: {exc}")
            return
        self._add(topic, int(log_time_ns), int(sequence), data)

    def _add(self, topic: str, log_time_ns: int, sequence: int, data: bytes) -> None:
        s = self.settings
        if self._file_start_ns is None:
            self._file_start_ns = log_time_ns
        elif (
            s.rotate_max_duration_s > 0
            and log_time_ns - self._file_start_ns >= s.rotate_max_duration_s * 1e9
        ):
            self._rotate()
            self._file_start_ns = log_time_ns
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._register(topic)
        assert self._writer is not None
        self._writer.add_message(channel, log_time_ns, data, log_time_ns, sequence)
        self._written += 1
        self._last_time_ns = max(self._last_time_ns, log_time_ns)
        if s.rotate_max_bytes > 0 and self._stream.tell() >= s.rotate_max_bytes:
            self._rotate()

    def _image_message(self, log_time_ns: int, bgr: np.ndarray) -> dict[str, Any]:
        ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.settings.jpeg_quality])
        if not ok:
            raise ValueError(f"JPEG encoding failed for an image of shape {bgr.shape}")
        return {
            "timestamp": _stamp(log_time_ns),
            "frame_id": IMAGE_FRAME_ID,
            "data": base64.b64encode(jpeg.tobytes()).decode("ascii"),
            "format": "jpeg",
        }

    @staticmethod
    def _frame_message(sequence: int, capture_time_s: float, bgr: np.ndarray) -> dict[str, Any]:
        ok, png = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise ValueError(f"PNG encoding failed for an image of shape {bgr.shape}")
        return {
            "sequence": int(sequence),
            "capture_time_s": float(capture_time_s),
            "format": "png",
            "data": base64.b64encode(png.tobytes()).decode("ascii"),
        }

    @staticmethod
    def _pose_message(log_time_ns: int, position_m: Any, rotvec_rad: Any) -> dict[str, Any]:
        x, y, z = (float(v) for v in position_m)
        return {
            "timestamp": _stamp(log_time_ns),
            "frame_id": POSE_FRAME_ID,
            "pose": {
                "position": {"x": x, "y": y, "z": z},
                "orientation": rotvec_to_quaternion(rotvec_rad),
            },
        }

    @staticmethod
    def _log_message(log_time_ns: int, level: int, text: str) -> dict[str, Any]:
        return {
            "timestamp": _stamp(log_time_ns),
            "level": int(level),
            "message": str(text),
            "name": "swabd",
            "file": "",
            "line": 0,
        }

    def _write_event(self, level: int, text: str) -> None:
        """An event written by the writer thread itself, at the newest log time seen."""
        if self._writer is None:
            return
        data = dumps(self._log_message(self._last_time_ns, level, text))
        self._add(TOPIC_LOG, self._last_time_ns, 0, data)

    def _report_drops(self, now: float, *, force: bool) -> None:
        dropped = self.dropped
        if dropped == self._reported_dropped:
            return
        if not force and now - self._last_drop_report < _DROP_REPORT_INTERVAL_S:
            return
        self._reported_dropped = dropped
        self._last_drop_report = now
        self._write_event(
            WARNING,
            f"log queue full: {dropped} records dropped so far "
            f"({self.dropped_bytes / 1e6:.1f} MB of frames)",
        )

    # ---- files --------------------------------------------------------------------------

    def _current_path(self) -> Path:
        return rotated_path(self.path, self._file_index)

    def _open_file(self) -> None:
        path = self._current_path()
        try:
            stream = open(path, "wb" if self._overwrite else "xb")  # noqa: SIM115 - closed later
        except FileExistsError:
            raise FileExistsError(
                f"log {path}: file exists (a log is never overwritten unless asked to)"
            ) from None
        writer = Writer(
            stream,
            chunk_size=self.settings.chunk_size_bytes,
            compression=CompressionType.ZSTD,
            index_types=IndexType.ALL,
            use_statistics=True,
            use_summary_offsets=True,
        )
        writer.start(profile="", library=f"swabd {swabd_version()}")
        for name, record in self._metadata.items():
            writer.add_metadata(name, record)
        self._writer, self._stream = writer, stream
        self._channels = {}
        for topic in self._topics:
            if topic not in _ON_FIRST_MESSAGE:
                self._register(topic)
        stream.flush()
        self._paths.append(path)

    def _register(self, topic: str) -> int:
        assert self._writer is not None
        if topic in self._topics:
            name, schema = self._topics[topic]
            schema_id = self._writer.register_schema(
                name=name, encoding="jsonschema", data=schemas.schema_bytes(schema)
            )
        else:  # a topic docs/logging.md does not list: schemaless JSON
            schema_id = 0
        channel = self._writer.register_channel(
            topic=topic, message_encoding="json", schema_id=schema_id
        )
        self._channels[topic] = channel
        return channel

    def _flush(self) -> None:
        if self._writer is None:
            return
        self._writer.flush()
        if self.settings.fsync:
            os.fsync(self._stream.fileno())

    def _close_file(self) -> None:
        writer, stream = self._writer, self._stream
        self._writer = None
        if writer is None:
            return
        try:
            writer.finish()
            stream.flush()
            if self.settings.fsync:
                os.fsync(stream.fileno())
        finally:
            stream.close()

    def _rotate(self) -> None:
        self._close_file()
        self._file_index += 1
        self._open_file()

    def _check_disk(self) -> None:
        reserve = self.settings.reserve_free_disk_bytes
        if reserve <= 0 or self._writer is None:
            return
        free = shutil.disk_usage(self.path.parent).free
        if free < reserve:
            self._error = (
                f"log disk budget: {_mb(free)} free on {self.path.parent} < "
                f"{_mb(reserve)} (reserve_free_disk_bytes); logging stopped"
            )
            self._write_event(ERROR, self._error)
            self._close_file()


def install_sigterm_finish(writer: LogWriter) -> Callable[..., Any] | int | None:
    """On SIGTERM, ``writer.finish()`` and then the previous handler (the default one
    terminates the process as SIGTERM would have). Call from the main thread; returns the
    previous handler.

    The daemon, which must first end a sampling safely (and log that), should instead handle
    SIGTERM itself and call ``finish()`` once the arm is safe.
    """
    previous = signal.getsignal(signal.SIGTERM)

    def handler(signum: int, frame: Any) -> None:
        writer.finish()
        if callable(previous):
            previous(signum, frame)
        elif previous in (signal.SIG_DFL, None):
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)

    signal.signal(signal.SIGTERM, handler)
    return previous


def default_metadata(
    *,
    config_path: str | Path | None = None,
    calibration_path: str | Path | None = None,
    session: dict[str, Any] | None = None,
    grip_path: str | Path | None = None,
    reference: tuple[str | Path, str, dict[str, Any]] | None = None,
) -> dict[str, dict[str, str]]:
    """The metadata records of docs/logging.md, from the files and the running software."""
    meta: dict[str, dict[str, str]] = {}
    if config_path is not None:
        meta["config"] = {"path": str(config_path), "toml": Path(config_path).read_text()}
    if calibration_path is not None:
        meta["calibration"] = {"json": Path(calibration_path).read_text()}
    if grip_path is not None:  # GRIP centres the swab with it (replay needs it)
        meta["grip_calibration"] = {"path": str(grip_path), "json": Path(grip_path).read_text()}
    if reference is not None:  # the calibrated bare film every PREPARE capture is judged by
        path, sha256, made = reference  # (path, the loaded file's sha256, its provenance)
        meta["reference_calibration"] = {
            "path": str(path),
            "sha256": sha256,
            "provenance": json.dumps(made, sort_keys=True),
        }
    meta["software"] = {
        "swabd": swabd_version(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "opencv": cv2.__version__,
    }
    meta["host"] = {"hostname": platform.node(), "platform": platform.platform()}
    if session is not None:
        meta["session"] = {k: "" if v is None else str(v) for k, v in session.items()}
        meta["session"].setdefault(
            "started_utc", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        )
    return meta

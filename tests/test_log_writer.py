"""The MCAP log writer: round trip, no NaN, drop-oldest, rotation, finish, disk budget."""

from __future__ import annotations

import base64
import dataclasses
import json
import math
import os
import signal
import threading
import time
import weakref
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from swabd.app.registry import load_section
from swabd.core.config import ConfigError, parse_section
from swabd.log import schemas
from swabd.log.recover import is_complete
from swabd.log.schemas import ERROR, INFO, WARNING
from swabd.log.topics import TOPIC_CYCLE, TOPIC_FRAME, TOPIC_IMAGE, TOPIC_LOG, TOPIC_POSE
from swabd.log.writer import (
    LogSettings,
    LogWriter,
    check_disk_budget,
    dumps,
    install_sigterm_finish,
    rotvec_to_quaternion,
)

ROOT = Path(__file__).resolve().parents[1]
T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 8_000_000
FIELDS = {
    "cycle": "integer",
    "time_s": "number",
    "phase": "string",
    "force_n": "number",
    "blob_valid": "boolean",
}
META = {"config": {"path": "config.toml", "toml": "[cycle]\n"}, "host": {"hostname": "h"}}


def make_settings(**changes: object) -> LogSettings:
    base = LogSettings(
        queue_capacity_records=100_000,
        queue_capacity_bytes=1 << 34,
        chunk_size_bytes=1 << 20,
        flush_interval_s=1.0,
        image_rate_hz=10.0,
        jpeg_quality=80,
        rotate_max_bytes=0,
        rotate_max_duration_s=0.0,
        min_free_disk_bytes=0,
        reserve_free_disk_bytes=0,
        fsync=False,
        lossless_frames=False,
    )
    return dataclasses.replace(base, **changes)


def record(i: int, **changes: object) -> dict:
    return {
        "cycle": i,
        "time_s": i * 0.008,
        "phase": "sample",
        "force_n": 0.2,
        "blob_valid": True,
        **changes,
    }


def read_all(path: Path) -> list[tuple[str, int, int, dict]]:
    """(topic, log_time, sequence, decoded JSON) in file order."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        return [
            (channel.topic, message.log_time, message.sequence, json.loads(message.data))
            for _, channel, message in reader.iter_messages(log_time_order=False)
        ]


def metadata_of(path: Path) -> dict[str, dict[str, str]]:
    with open(path, "rb") as f:
        return {m.name: m.metadata for m in make_reader(f).iter_metadata()}


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    image = np.zeros((48, 64, 3), np.uint8)
    image[10:20, 20:30] = (200, 100, 50)
    writer = LogWriter(path, make_settings(), META, cycle_fields=FIELDS)
    writer.start()
    n = 300
    images = 0
    writer.event(T0_NS, INFO, "phase prepare")
    for i in range(n):
        t = T0_NS + i * PERIOD_NS
        writer.log(TOPIC_CYCLE, t, i, record(i))
        writer.pose(t, i, (0.1, 0.2, 0.3), (0.0, 0.0, math.pi / 2))
        images += writer.image(t, i, image)
    writer.finish()

    assert images == 24  # 10 Hz over 2.4 s of log time
    assert is_complete(path)
    assert writer.paths == [path] and writer.dropped == 0 and writer.error == ""
    messages = read_all(path)
    counts: dict[str, int] = {}
    for topic, *_ in messages:
        counts[topic] = counts.get(topic, 0) + 1
    assert counts == {TOPIC_CYCLE: n, TOPIC_POSE: n, TOPIC_IMAGE: 24, TOPIC_LOG: 1}
    times = [t for _, t, _, _ in messages]
    assert times == sorted(times)
    cycles = [(t, seq, m) for topic, t, seq, m in messages if topic == TOPIC_CYCLE]
    assert [seq for _, seq, _ in cycles] == list(range(n))
    assert all(m["cycle"] == seq and t == T0_NS + seq * PERIOD_NS for t, seq, m in cycles)
    assert cycles[5][2] == record(5)

    pose = next(m for topic, _, seq, m in messages if topic == TOPIC_POSE and seq == 1)
    assert pose["frame_id"] == "base"
    assert pose["timestamp"] == {"sec": 1_700_000_000, "nsec": PERIOD_NS}
    assert pose["pose"]["position"] == {"x": 0.1, "y": 0.2, "z": 0.3}
    assert pose["pose"]["orientation"]["w"] == pytest.approx(math.cos(math.pi / 4))

    jpeg = next(m for topic, *_, m in messages if topic == TOPIC_IMAGE)
    assert jpeg["format"] == "jpeg" and jpeg["frame_id"] == "tactile_camera"
    decoded = cv2.imdecode(np.frombuffer(base64.b64decode(jpeg["data"]), np.uint8), 1)
    assert decoded.shape == image.shape
    assert np.abs(decoded.astype(int) - image).mean() < 5

    event = next(m for topic, *_, m in messages if topic == TOPIC_LOG)
    assert event["level"] == INFO and event["message"] == "phase prepare"

    assert metadata_of(path) == META
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(messages)
    assert {s.name: s.encoding for s in summary.schemas.values()} == {
        "swabd.Cycle": "jsonschema",
        "foxglove.CompressedImage": "jsonschema",
        "foxglove.Log": "jsonschema",
        "foxglove.PoseInFrame": "jsonschema",
    }
    assert all(c.message_encoding == "json" for c in summary.channels.values())
    assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)


def test_non_finite_numbers_are_null_and_numpy_is_converted() -> None:
    message = {
        "a": math.nan,
        "b": math.inf,
        "c": -math.inf,
        "d": np.float32("nan"),
        "e": np.array([1.0, np.nan]),
        "f": np.int64(3),
        "g": np.bool_(True),
        "h": {"i": [np.float64("inf"), 2.5]},
        "j": np.float64(1.5),
    }
    text = dumps(message).decode()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {
        "a": None,
        "b": None,
        "c": None,
        "d": None,
        "e": [1.0, None],
        "f": 3,
        "g": True,
        "h": {"i": [None, 2.5]},
        "j": 1.5,
    }


def test_nan_in_a_cycle_record_is_written_as_null(tmp_path: Path) -> None:
    path = tmp_path / "nan.mcap"
    with LogWriter(path, make_settings(), {}, cycle_fields=FIELDS) as writer:
        writer.log(TOPIC_CYCLE, T0_NS, 0, record(0, force_n=math.nan, time_s=np.float64("inf")))
    (_, _, _, message), *_ = read_all(path)
    assert message["force_n"] is None and message["time_s"] is None
    assert b"NaN" not in path.read_bytes()


def test_full_queue_drops_the_oldest_and_counts_it(tmp_path: Path) -> None:
    path = tmp_path / "drops.mcap"
    writer = LogWriter(path, make_settings(queue_capacity_records=16), {}, cycle_fields=FIELDS)
    for i in range(40):  # the writer thread is not started: nothing is consumed
        writer.log(TOPIC_CYCLE, T0_NS + i * PERIOD_NS, i, record(i))
    assert writer.dropped == 24
    writer.start()
    writer.finish()
    messages = read_all(path)
    assert [seq for topic, _, seq, _ in messages if topic == TOPIC_CYCLE] == list(range(24, 40))
    warnings = [m for topic, *_, m in messages if topic == TOPIC_LOG]
    assert len(warnings) == 1
    assert warnings[0]["level"] == WARNING
    assert "24 records dropped" in warnings[0]["message"]


def test_a_stalled_disk_never_pins_more_than_the_byte_bound(tmp_path: Path) -> None:
    """Issue 12 item 17: with the sink blocked, queued frames stay within queue_capacity_bytes
    (measured on the frames still alive, the one in the blocked write included) and every
    dropped record and byte is counted."""
    frame_bytes = 480 * 640 * 3
    bound = 3 * frame_bytes + 1000  # the blocked write and two queued frames
    settings = make_settings(queue_capacity_bytes=bound, lossless_frames=True)
    path = tmp_path / "stall.mcap"
    writer = LogWriter(path, settings, {}, cycle_fields=FIELDS)
    entered, release = threading.Event(), threading.Event()

    def stalled_sink() -> None:
        entered.set()
        release.wait(10.0)

    writer.gate = stalled_sink
    alive: list[weakref.ref[np.ndarray]] = []

    def alive_bytes() -> int:
        return sum(a.nbytes for ref in alive if (a := ref()) is not None)

    def enqueue(i: int) -> None:
        image = np.full((480, 640, 3), i, np.uint8)
        alive.append(weakref.ref(image))
        writer.frame(T0_NS + i * PERIOD_NS, i, i * 0.008, image)

    writer.start()
    enqueue(0)
    assert entered.wait(10.0)  # frame 0 is in the blocked write
    for i in range(1, 10):
        enqueue(i)
        # 8 pose records and a cycle record pinning its frame between them: no bytes counted
        writer.pose(T0_NS + i * PERIOD_NS, i, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        assert alive_bytes() <= bound and writer.queued_bytes <= bound
    image = np.zeros((480, 640, 3), np.uint8)
    alive.append(weakref.ref(image))
    writer.log(TOPIC_CYCLE, T0_NS + 10 * PERIOD_NS, 10, record(10), pinned_bytes=image.nbytes)
    del image
    assert alive_bytes() <= bound and writer.queued_bytes <= bound
    release.set()
    writer.finish()
    # kept: frame 0 (in the write), then frames 9 and the cycle record 10 with their poses;
    # dropped oldest first: frames 1-8 and the poses 1-7 before frame 8
    assert writer.dropped == 8 + 7
    assert writer.dropped_bytes == 8 * frame_bytes
    messages = read_all(path)
    frames = [seq for topic, _, seq, _ in messages if topic == TOPIC_FRAME]
    assert frames == [0, 9]
    (warning,) = [m for topic, *_, m in messages if topic == TOPIC_LOG]
    assert "15 records" in warning["message"] and "7.4 MB" in warning["message"]


def test_rotation_by_size(tmp_path: Path) -> None:
    path = tmp_path / "big.mcap"
    settings = make_settings(chunk_size_bytes=4096, rotate_max_bytes=20_000)
    rng = np.random.default_rng(0)
    with LogWriter(path, settings, META, cycle_fields=FIELDS) as writer:
        for i in range(2000):
            writer.log(TOPIC_CYCLE, T0_NS + i * PERIOD_NS, i, record(i, force_n=rng.random()))
    paths = writer.paths
    assert len(paths) > 2
    assert paths[:3] == [path, tmp_path / "big-0001.mcap", tmp_path / "big-0002.mcap"]
    sequences = []
    for p in paths:
        assert is_complete(p)
        assert metadata_of(p) == META
        sequences += [seq for _, _, seq, _ in read_all(p)]
        assert p.stat().st_size < 20_000 + 3 * 4096
    assert sequences == list(range(2000))


def test_rotation_by_log_time(tmp_path: Path) -> None:
    path = tmp_path / "long.mcap"
    with LogWriter(path, make_settings(rotate_max_duration_s=1.0), {}, cycle_fields=FIELDS) as w:
        for i in range(300):  # 2.4 s of log time
            w.log(TOPIC_CYCLE, T0_NS + i * PERIOD_NS, i, record(i))
    assert len(w.paths) == 3
    first = [seq for _, _, seq, _ in read_all(w.paths[0])]
    assert first == list(range(125))  # [0 s, 1 s)


def test_finish_is_idempotent_and_later_records_are_ignored(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    writer = LogWriter(path, make_settings(), {}, cycle_fields=FIELDS)
    writer.finish()  # never started: nothing to do
    assert not path.exists()
    writer = LogWriter(path, make_settings(), {}, cycle_fields=FIELDS)
    writer.start()
    writer.log(TOPIC_CYCLE, T0_NS, 0, record(0))
    writer.finish()
    size = path.stat().st_size
    writer.finish()
    writer.log(TOPIC_CYCLE, T0_NS + 1, 1, record(1))
    writer.finish()
    assert path.stat().st_size == size
    assert len(read_all(path)) == 1
    with pytest.raises(RuntimeError):
        writer.start()
    with pytest.raises(FileExistsError, match="file exists"):
        LogWriter(path, make_settings(), {}, cycle_fields=FIELDS).start()
    again = LogWriter(path, make_settings(), {}, cycle_fields=FIELDS, overwrite=True)
    again.start()
    again.finish()
    assert read_all(path) == []


def test_unserialisable_record_is_dropped_with_an_error_event(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    with LogWriter(path, make_settings(), {}, cycle_fields=FIELDS) as writer:
        writer.log(TOPIC_CYCLE, T0_NS, 0, record(0))
        writer.log(TOPIC_CYCLE, T0_NS + 1, 1, record(1, phase=object()))
        writer.log(TOPIC_CYCLE, T0_NS + 2, 2, record(2))
    messages = read_all(path)
    assert [seq for topic, _, seq, _ in messages if topic == TOPIC_CYCLE] == [0, 2]
    (error,) = [m for topic, *_, m in messages if topic == TOPIC_LOG and m["level"] == ERROR]
    assert "cannot serialise" in error["message"]
    assert writer.dropped == 1


def test_disk_budget_reason(tmp_path: Path) -> None:
    assert check_disk_budget(tmp_path / "x.mcap", make_settings()) == ""
    assert check_disk_budget(tmp_path / "new" / "dir", make_settings()) == ""
    reason = check_disk_budget(tmp_path / "x.mcap", make_settings(min_free_disk_bytes=10**18))
    assert reason.startswith("log disk budget: ")
    assert str(tmp_path) in reason and "< 1000000000000 MB" in reason
    assert "\n" not in reason


def test_logging_stops_below_the_disk_reserve(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    settings = make_settings(flush_interval_s=0.1, reserve_free_disk_bytes=10**18)
    writer = LogWriter(path, settings, {}, cycle_fields=FIELDS)
    writer.start()
    writer.log(TOPIC_CYCLE, T0_NS, 0, record(0))
    deadline = time.monotonic() + 10.0
    while not writer.error and time.monotonic() < deadline:
        time.sleep(0.01)
    assert "log disk budget" in writer.error and "logging stopped" in writer.error
    writer.log(TOPIC_CYCLE, T0_NS + 1, 1, record(1))
    writer.finish()
    assert is_complete(path)
    messages = read_all(path)
    assert [seq for topic, _, seq, _ in messages if topic == TOPIC_CYCLE] == [0]
    assert writer.dropped == 1


def test_sigterm_finishes_the_log_and_chains(tmp_path: Path) -> None:
    path = tmp_path / "term.mcap"
    calls = []
    old = signal.signal(signal.SIGTERM, lambda signum, frame: calls.append(signum))
    try:
        writer = LogWriter(path, make_settings(), {}, cycle_fields=FIELDS)
        writer.start()
        writer.log(TOPIC_CYCLE, T0_NS, 0, record(0))
        install_sigterm_finish(writer)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)  # the handler runs in the main thread at the next bytecode
    finally:
        signal.signal(signal.SIGTERM, old)
    assert calls == [signal.SIGTERM]
    assert is_complete(path) and len(read_all(path)) == 1


def test_quaternion_of_a_rotation_vector() -> None:
    assert rotvec_to_quaternion((0, 0, 0)) == {"x": 0, "y": 0, "z": 0, "w": 1}
    q = rotvec_to_quaternion((0.0, math.pi, 0.0))
    assert q == pytest.approx({"x": 0.0, "y": 1.0, "z": 0.0, "w": 0.0}, abs=1e-12)


def test_flat_object_schema() -> None:
    schema = schemas.flat_object_schema("swabd.Cycle", FIELDS)
    assert schema["properties"]["force_n"] == {"type": ["number", "null"]}
    assert schema["properties"]["blob_valid"] == {"type": "boolean"}
    assert schema["required"] == list(FIELDS) and schema["additionalProperties"] is False
    with pytest.raises(ValueError, match=r"x\.bad: unknown field type 'float'"):
        schemas.flat_object_schema("x", {"bad": "float"})
    assert set(schemas.CYCLE_FIELDS.values()) <= set(schemas.FIELD_TYPES)
    assert schemas.CYCLE_FIELDS["cycle"] == "integer"
    assert "dropped_records" in schemas.CYCLE_FIELDS


def test_settings_come_from_config_toml() -> None:
    settings = load_section(ROOT / "config.toml", LogSettings)
    assert settings.chunk_size_bytes == 1 << 20
    assert settings.flush_interval_s == 1.0
    raw = dataclasses.asdict(settings)
    raw["reserve_free_disk_bytes"] = raw["min_free_disk_bytes"] + 1
    with pytest.raises(ConfigError, match="reserve_free_disk_bytes"):
        parse_section(LogSettings, raw, "log")

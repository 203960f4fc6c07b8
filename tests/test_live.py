"""The live feed (swabd/log/live.py): a bounded drop-oldest hand-off, newest-first delivery, and a
client that does not read never holds up the others."""

from __future__ import annotations

import dataclasses
import json
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swabd.app.registry import load, load_section
from swabd.calibration.files import load_force
from swabd.evaluation.simulate import Episode
from swabd.log.cycle_logger import CycleLogger
from swabd.log.live import LiveClient, LiveError, LiveFeed, LiveSettings, channel_table
from swabd.log.reader import LogReader
from swabd.log.schemas import INFO
from swabd.log.topics import TOPIC_CYCLE, TOPIC_IMAGE, TOPIC_LOG, TOPIC_POSE
from swabd.log.writer import LogWriter, dumps

from .conftest import ROOT

#: how long a test waits for the feed's thread (generous: the machine is shared)
WAIT_S = 20.0


def _settings(tmp_path: Path, **changes: object) -> LiveSettings:
    base = load_section(ROOT / "config.toml", LiveSettings)
    return dataclasses.replace(base, socket_path=str(tmp_path / "live.sock"), **changes)


class Gate:
    """The feed's gate, held on request: the test offers while the thread waits in it."""

    def __init__(self) -> None:
        self.hold, self.entered, self.go = threading.Event(), threading.Event(), threading.Event()

    def __call__(self) -> None:
        if self.hold.is_set():
            self.entered.set()
            assert self.go.wait(WAIT_S)
            self.hold.clear()


def _lines(client: LiveClient, topic: str, count: int) -> list[dict]:
    found = []
    while len(found) < count:
        item = json.loads(client.read_line())
        if item["topic"] == topic:
            found.append(item)
    return found


def test_a_client_gets_the_channel_table_then_the_newest_cycle(tmp_path: Path) -> None:
    feed = LiveFeed(_settings(tmp_path))
    gate = Gate()
    feed.gate = gate
    feed.start()
    client = LiveClient(feed.path, WAIT_S)
    try:
        client.connect()
        hello = json.loads(client.read_line())
        assert hello["channels"] == json.loads(json.dumps(channel_table()))
        assert set(hello["channels"]) == {TOPIC_CYCLE, TOPIC_IMAGE, TOPIC_LOG, TOPIC_POSE}
        gate.hold.set()
        assert gate.entered.wait(WAIT_S)  # the thread waits before taking the records
        image = np.zeros((48, 64, 3), np.uint8)
        for cycle in (1, 2, 3):
            pose = ((0.1, 0.2, 0.3), (0.0, 0.0, 0.0))
            feed.offer(10**18 + cycle, cycle, {"cycle": cycle}, image, pose)
        feed.event(10**18, INFO, "idle -> grip")
        gate.go.set()
        (cycle_line,) = _lines(client, TOPIC_CYCLE, 1)
    finally:
        client.close()
        feed.close()
    assert cycle_line["message"] == {"cycle": 3}  # the newest; 1 and 2 were passed over
    assert cycle_line["log_time_ns"] == 10**18 + 3
    assert feed.superseded == 2
    assert not os.path.exists(feed.path)  # its socket file removed at close


def test_events_poses_and_images_are_the_logs_messages(tmp_path: Path) -> None:
    feed = LiveFeed(_settings(tmp_path, image_rate_hz=30.0))
    feed.start()
    client = LiveClient(feed.path, WAIT_S)
    try:
        client.connect()
        client.read_line()  # the channel table
        feed.event(2 * 10**9, INFO, "idle -> grip")
        (event,) = _lines(client, TOPIC_LOG, 1)
        image = np.full((48, 64, 3), 128, np.uint8)
        feed.offer(3 * 10**9, 7, lambda: {"cycle": 7}, image, ((1.0, 2.0, 3.0), (0.0, 0.0, 0.0)))
        (pose,) = _lines(client, TOPIC_POSE, 1)
        (jpeg,) = _lines(client, TOPIC_IMAGE, 1)
    finally:
        client.close()
        feed.close()
    assert event["message"]["message"] == "idle -> grip" and event["message"]["level"] == INFO
    assert event["message"]["timestamp"] == {"sec": 2, "nsec": 0}
    assert pose["message"]["pose"]["position"] == {"x": 1.0, "y": 2.0, "z": 3.0}
    assert pose["message"]["pose"]["orientation"]["w"] == 1.0
    assert jpeg["message"]["format"] == "jpeg" and jpeg["message"]["data"]


def test_the_hand_off_keeps_at_most_queue_records_dropping_the_oldest(tmp_path: Path) -> None:
    settings = _settings(tmp_path)
    feed = LiveFeed(settings)  # not started: nothing takes the records
    for cycle in range(100):
        feed.offer(cycle, cycle, {"cycle": cycle}, None, None)
    for n in range(1000):
        feed.event(n, INFO, "event")
    assert feed.superseded == 100 - settings.queue_records
    assert feed.events_dropped == 1000 - settings.queue_events


def test_a_client_that_does_not_read_never_holds_up_the_others(tmp_path: Path) -> None:
    feed = LiveFeed(_settings(tmp_path, client_buffer_bytes=65536, cycle_rate_hz=125.0))
    feed.start()
    stuck, reader = LiveClient(feed.path, WAIT_S), LiveClient(feed.path, WAIT_S)
    padding = "x" * 20000  # 20 kB a message: the stuck client's buffers fill within ~20
    got: list[int] = []
    try:
        stuck.connect()
        reader.connect()
        reader.read_line()
        last = 300

        def read() -> None:
            while not got or got[-1] != last:
                item = json.loads(reader.read_line())
                if item["topic"] == TOPIC_CYCLE:
                    got.append(item["message"]["cycle"])

        thread = threading.Thread(target=read, daemon=True)
        thread.start()
        for cycle in range(1, last + 1):
            feed.offer(cycle, cycle, {"cycle": cycle, "padding": padding}, None, None)
            threading.Event().wait(0.004)
        thread.join(WAIT_S)
        missed = sum(c.missed for c in feed._clients.values())
    finally:
        stuck.close()
        reader.close()
        feed.close()
    assert got and got[-1] == last  # the reading client got the newest
    assert got == sorted(got)
    assert missed > 0  # the stuck one missed messages instead of holding up the thread


def test_a_path_that_is_not_a_socket_is_one_line(tmp_path: Path) -> None:
    settings = _settings(tmp_path)
    Path(settings.socket_path).write_text("not a socket")
    with pytest.raises(LiveError, match="exists and is not a socket"):
        LiveFeed(settings).start()


def test_the_feed_carries_the_logs_messages_from_the_cycle_logger(tmp_path: Path) -> None:
    """A simulated sampling through CycleLogger with a feed attached: the feed's newest cycle
    message is the log's last one, and its events are the log's last events."""
    config = load(ROOT / "config.toml")
    settings = _settings(tmp_path)
    feed = LiveFeed(settings)  # not started: the hand-off keeps the newest entries
    log_path = tmp_path / "sim.mcap"
    writer = LogWriter(log_path, config.log, {}, block_when_full=True)
    writer.start()
    limits = (config.safety.soft_force_limit_n, config.safety.hard_force_limit_n)
    logger = CycleLogger(writer, 10**18, limits)
    logger.feed = feed
    cycles = []

    def on_record(record: Any, _world: Any) -> None:
        logger.record(record)
        cycles.append(record.cycle)

    try:
        Episode(config, load_force(config), seed=1, index=0).run(on_record)
    finally:
        writer.finish()
    assert feed.superseded == len(cycles) - settings.queue_records  # the oldest fell out
    newest = None
    while feed._records:
        newest = feed._records.popleft()
    assert newest is not None
    t_ns, sequence, message, _, pose = newest
    reader = LogReader(log_path)
    last = list(reader.messages([TOPIC_CYCLE]))[-1]
    events = [m.json()["message"] for m in reader.messages([TOPIC_LOG])]
    assert sequence == cycles[-1] and pose is not None
    assert json.loads(dumps(message())) == last.json()  # the same builder, the same record
    assert t_ns == last.log_time_ns
    fed = [text for _, _, text in feed._events]
    assert fed and fed == events[-len(fed) :]

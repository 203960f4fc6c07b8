"""Durability: a SIGKILLed logger loses at most the last second; unfinished files recover."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from swabd.app.cli import main
from swabd.log.recover import (
    find_unfinished,
    is_complete,
    recover,
    recovered_path,
    scan,
)
from swabd.log.topics import TOPIC_CYCLE, TOPIC_LOG, TOPIC_POSE
from swabd.log.writer import LogWriter
from tests.test_log_writer import FIELDS, META, PERIOD_NS, T0_NS, make_settings, read_all, record

ROOT = Path(__file__).resolve().parents[1]

# A logger as the daemon will run it: real time, 125 Hz cycle records and poses, small images
# at 10 Hz, the [log] settings of config.toml (1 s flush, 1 MiB chunks). It writes a ledger of
# (sequence, log time) of every record it enqueued, so the test knows what must survive.
CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from swabd.app.registry import load_section
    from swabd.log.topics import TOPIC_CYCLE
    from swabd.log.writer import LogSettings, LogWriter
    from swabd.log.schemas import CYCLE_FIELDS

    settings = load_section(sys.argv[3], LogSettings)
    writer = LogWriter(sys.argv[1], settings, {"session": {"command": "test"}})
    writer.start()
    ledger = open(sys.argv[2], "w", buffering=1)
    values = {"number": 0.25, "integer": 1, "boolean": False, "string": "sample"}
    base = {k: values[v] for k, v in CYCLE_FIELDS.items()}
    image = np.full((120, 160, 3), 128, np.uint8)
    print("ready", flush=True)
    start = time.monotonic()
    i = 0
    while True:
        t = time.time_ns()
        writer.log(TOPIC_CYCLE, t, i, dict(base, cycle=i, time_s=time.monotonic() - start))
        writer.pose(t, i, (0.1, 0.0, 0.3), (0.0, 0.0, 0.1))
        writer.image(t, i, image)
        ledger.write(f"{i} {t}\\n")
        i += 1
        time.sleep(max(0.0, start + i * 0.008 - time.monotonic()))
    """
)


def test_sigkill_keeps_everything_older_than_one_second(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    ledger = tmp_path / "ledger.txt"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), str(ledger), str(ROOT / "config.toml")],
        stdout=subprocess.PIPE,
        env=env,
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == b"ready"
        time.sleep(3.0)
    finally:
        kill_ns = time.time_ns()
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert child.returncode == -signal.SIGKILL
    assert not is_complete(path)
    assert find_unfinished(tmp_path) == [path]

    logged: dict[int, int] = {}
    for line in ledger.read_text().splitlines():
        parts = line.split()
        if len(parts) == 2:  # the last line may be cut off by the kill
            logged[int(parts[0])] = int(parts[1])
    must_survive = {seq for seq, t in logged.items() if t < kill_ns - 1_000_000_000}
    assert len(must_survive) > 125  # the child really logged for more than a second

    report = recover(path)
    assert not report.complete and report.output == recovered_path(path)
    assert report.messages > 0 and report.chunks > 0
    assert is_complete(report.output) and path.exists()  # the original is kept
    assert find_unfinished(tmp_path) == []  # already recovered

    messages = read_all(report.output)
    cycles = {seq: t for topic, t, seq, _ in messages if topic == TOPIC_CYCLE}
    missing = sorted(must_survive - set(cycles))
    assert not missing, f"{len(missing)} records older than 1 s lost, first {missing[:5]}"
    assert all(cycles[seq] == logged[seq] for seq in cycles if seq in logged)
    assert {seq for topic, _, seq, _ in messages if topic == TOPIC_POSE} >= must_survive
    with open(report.output, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert set(meta) == {"session", "recovery"}
        assert meta["recovery"]["source"] == str(path)
        assert "recovered by swabd" in reader.get_header().library
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(messages)


def write_log(path: Path, n: int = 2000) -> None:
    settings = make_settings(chunk_size_bytes=8192)
    with LogWriter(path, settings, META, cycle_fields=FIELDS) as writer:
        for i in range(n):
            t = T0_NS + i * PERIOD_NS
            writer.log(TOPIC_CYCLE, t, i, record(i, force_n=i * 1e-3))
            if i % 500 == 0:
                writer.event(t, 2, f"event {i}")


def test_truncated_file_recovers_every_complete_chunk(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    write_log(full)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 6 // 10])
    result = scan(cut)
    assert not result.complete and result.reason.startswith("truncated")
    report = recover(cut)
    assert report.stopped_at == result.stopped_at < report.size
    assert "unfinished" in report.summary() and str(cut) in report.summary()
    recovered = read_all(report.output)
    seqs = [seq for topic, _, seq, _ in recovered if topic == TOPIC_CYCLE]
    assert seqs == list(range(len(seqs))) and 500 < len(seqs) < 2000
    original = {seq: m for topic, _, seq, m in read_all(full) if topic == TOPIC_CYCLE}
    assert all(original[seq] == m for topic, _, seq, m in recovered if topic == TOPIC_CYCLE)
    assert any(topic == TOPIC_LOG for topic, *_ in recovered)
    with open(report.output, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta.pop("recovery")["reason"] == result.reason
    assert meta == META


def test_corrupt_chunk_stops_recovery_there(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    write_log(full)
    data = bytearray(full.read_bytes())
    data = data[: len(data) * 8 // 10]  # unfinished
    middle = len(data) // 2
    data[middle : middle + 64] = bytes(64)  # zeroes in the middle (a torn write)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    report = recover(bad)
    assert report.stopped_at <= middle
    seqs = [seq for topic, _, seq, _ in read_all(report.output) if topic == TOPIC_CYCLE]
    assert seqs == list(range(len(seqs))) and len(seqs) > 0


def test_complete_file_is_left_alone(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    write_log(full, n=100)
    report = recover(full)
    assert report.complete and report.output is None and report.messages == 101
    assert "nothing to recover" in report.summary()
    assert not recovered_path(full).exists()
    assert find_unfinished(tmp_path) == []


def test_header_only_file_recovers_to_an_empty_log(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    write_log(full, n=10)
    early = tmp_path / "early.mcap"
    early.write_bytes(full.read_bytes()[:8])  # magic only: killed right after open
    report = recover(early)
    assert report.messages == 0 and is_complete(report.output)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "not an MCAP file (only 0 bytes)"),
        (b"\x89MC", "not an MCAP file (only 3 bytes)"),
        (b"hello, this is not an mcap file at all", "not an MCAP file (bad magic)"),
    ],
)
def test_garbage_gives_a_one_line_error(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "junk.mcap"
    path.write_bytes(content)
    with pytest.raises(ValueError) as info:
        recover(path)
    assert str(info.value) == f"{path}: {message}"
    with pytest.raises(ValueError, match="cannot open"):
        recover(tmp_path / "missing.mcap")


def test_recover_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    full = tmp_path / "full.mcap"
    write_log(full, n=50)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full.read_bytes()[:-100])
    assert main(["log", "recover", str(cut), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["complete"] is False and out["output"] == str(recovered_path(cut))
    assert out["messages"] > 0
    assert main(["log", "recover", str(full)]) == 0
    assert "nothing to recover" in capsys.readouterr().out

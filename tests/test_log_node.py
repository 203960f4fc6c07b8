"""Interoperability: the TypeScript MCAP implementation (Node.js) reads what swabd writes.

tests/node/read.mjs uses @mcap/core + @mcap/nodejs + @mcap/support (zstd) and ajv: it checks
message counts against the statistics, ordered log times, and that every message is JSON that
validates against its channel's JSON Schema. ``make test`` installs the npm packages into
tests/node/node_modules; without Node.js or those packages these tests are skipped.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from swabd.log.recover import recover
from swabd.log.schemas import CYCLE_FIELDS, ERROR, INFO
from swabd.log.topics import TOPIC_CYCLE, TOPIC_IMAGE, TOPIC_LOG, TOPIC_POSE
from swabd.log.writer import LogWriter, default_metadata
from tests.test_log_writer import PERIOD_NS, T0_NS, make_settings

ROOT = Path(__file__).resolve().parents[1]
NODE_DIR = ROOT / "tests" / "node"
PACKAGES = ("@mcap/core", "@mcap/nodejs", "@mcap/support", "ajv")


def _skip_reason() -> str:
    if shutil.which("node") is None:
        return "Node.js is not installed (node not on PATH)"
    missing = [p for p in PACKAGES if not (NODE_DIR / "node_modules" / p).is_dir()]
    if missing:
        return (
            f"npm packages {', '.join(missing)} not installed in tests/node "
            "(run `make test` or `npm install --prefix tests/node`)"
        )
    return ""


pytestmark = pytest.mark.skipif(bool(_skip_reason()), reason=_skip_reason() or "-")


def read_with_node(path: Path) -> dict:
    done = subprocess.run(
        ["node", str(NODE_DIR / "read.mjs"), str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.stdout, f"read.mjs printed nothing: {done.stderr}"
    summary = json.loads(done.stdout)
    assert (done.returncode == 0) == summary["ok"], done.stderr
    return summary


def cycle_record(i: int) -> dict:
    values = {"number": 0.125, "integer": 7, "boolean": True, "string": "sample"}
    record = {name: values[kind] for name, kind in CYCLE_FIELDS.items()}
    record.update(cycle=i, time_s=i * 0.008, force_n=math.nan if i % 7 == 0 else 0.2)
    record["meas_frame_seq"] = None if i % 5 == 0 else np.int64(i // 2)
    record["blob_valid"] = np.bool_(i % 2 == 0)
    record["arm_x_m"] = np.float32(0.25)
    record["t_total_us"] = math.inf
    return record


def write_session(path: Path, n: int) -> dict[str, int]:
    """A log like `swabd sim` writes, with the full swabd.Cycle schema; returns counts."""
    rng = np.random.default_rng(1)
    frame = rng.integers(100, 140, (120, 160, 3), dtype=np.uint8)
    metadata = default_metadata(
        config_path=ROOT / "config.toml",
        session={"command": "test", "seed": 1, "episode": 0},
    )
    counts = {TOPIC_CYCLE: 0, TOPIC_POSE: 0, TOPIC_IMAGE: 0, TOPIC_LOG: 0}
    settings = make_settings(chunk_size_bytes=64 * 1024)
    with LogWriter(path, settings, metadata) as writer:
        for i in range(n):
            t = T0_NS + i * PERIOD_NS
            if i % 100 == 0:
                writer.event(t, INFO if i else ERROR, f"phase {i // 100}")
                counts[TOPIC_LOG] += 1
            writer.log(TOPIC_CYCLE, t, i, cycle_record(i))
            writer.pose(t, i, (0.3, 0.01 * i, 0.3), (1.2, 1.2, 1.2))
            counts[TOPIC_CYCLE] += 1
            counts[TOPIC_POSE] += 1
            counts[TOPIC_IMAGE] += writer.image(t, i, frame)
    return counts


def test_node_reads_and_validates_a_swabd_log(tmp_path: Path) -> None:
    path = tmp_path / "session.mcap"
    counts = write_session(path, 1000)
    summary = read_with_node(path)
    assert summary["ok"], summary["errors"]
    assert {topic: c["count"] for topic, c in summary["channels"].items()} == counts
    assert all(c["invalid"] == 0 for c in summary["channels"].values())
    assert summary["messages"] == summary["stream_messages"] == sum(counts.values())
    assert summary["log_time_ordered"] and summary["file_order_sorted"]
    assert summary["statistics_match"]
    assert set(summary["metadata"]) == {"config", "software", "host", "session"}
    assert summary["channels"][TOPIC_IMAGE]["schema"] == "foxglove.CompressedImage"
    assert summary["channels"][TOPIC_POSE]["schema"] == "foxglove.PoseInFrame"
    assert summary["channels"][TOPIC_LOG]["schema"] == "foxglove.Log"
    assert summary["channels"][TOPIC_CYCLE]["schema"] == "swabd.Cycle"
    assert summary["chunks"] > 1


def test_node_reads_a_recovered_log(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    write_session(tmp_path / "full.mcap", 1000)
    data = (tmp_path / "full.mcap").read_bytes()
    path.write_bytes(data[: len(data) // 2])
    report = recover(path)
    summary = read_with_node(report.output)
    assert summary["ok"], summary["errors"]
    assert summary["messages"] == report.messages > 0


def test_node_check_rejects_a_record_that_breaks_its_schema(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    with LogWriter(path, make_settings(), {}) as writer:
        writer.log(TOPIC_CYCLE, T0_NS, 0, cycle_record(0))
        writer.log(TOPIC_CYCLE, T0_NS + 1, 1, {**cycle_record(1), "undeclared_field_m": 1.0})
        writer.log(TOPIC_CYCLE, T0_NS + 2, 2, {**cycle_record(2), "phase": 3})
    summary = read_with_node(path)
    assert not summary["ok"]
    assert summary["channels"][TOPIC_CYCLE]["invalid"] == 2
    assert any("seq 1" in e and "additional" in e for e in summary["errors"])

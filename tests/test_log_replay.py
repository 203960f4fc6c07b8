"""`swabd log replay`: a simulated sampling's log replays bit-identically through the cycle."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from swabd.app.registry import load, loads
from swabd.calibration.files import load_force
from swabd.evaluation.simulate import _run_one
from swabd.log.reader import LogError
from swabd.log.replay import replay
from swabd.log.topics import TOPIC_CYCLE


def test_sim_log_replays_bit_identically(sim_log: Path) -> None:
    report = replay(str(sim_log), loads)
    assert report.cycles > 1000
    assert report.identical, (report.max_difference, report.worst_field, report.mismatches)
    assert report.max_difference == 0.0


def rewrite(source: Path, target: Path, edit_metadata=None, edit_message=None) -> None:
    """Copy a log, optionally changing a metadata record or the cycle messages."""
    with open(source, "rb") as f_in, open(target, "wb") as f_out:
        reader = make_reader(f_in)
        writer = Writer(f_out)
        writer.start("swabd-test", "rewrite")
        channels: dict[int, int] = {}
        summary = reader.get_summary()
        assert summary is not None
        schema_ids = {
            sid: writer.register_schema(s.name, s.encoding, s.data)
            for sid, s in summary.schemas.items()
        }
        for cid, ch in summary.channels.items():
            channels[cid] = writer.register_channel(
                ch.topic, ch.message_encoding, schema_ids[ch.schema_id]
            )
        for record in reader.iter_metadata():
            data = dict(record.metadata)
            if edit_metadata is not None:
                data = edit_metadata(record.name, data)
            writer.add_metadata(record.name, data)
        for _schema, channel, message in reader.iter_messages():
            data = message.data
            if edit_message is not None and channel.topic == TOPIC_CYCLE:
                data = edit_message(message.sequence, data)
            writer.add_message(
                channels[channel.id],
                message.log_time,
                data,
                message.publish_time,
                message.sequence,
            )
        writer.finish()


def test_replay_sees_a_changed_controller(sim_log: Path, tmp_path: Path) -> None:
    def softer_gain(name: str, data: dict[str, str]) -> dict[str, str]:
        if name == "config":
            data["toml"] = data["toml"].replace(
                "gain_n_per_px = [0.5, 0.5, 0.3]", "gain_n_per_px = [0.45, 0.5, 0.3]"
            )
        return data

    changed = tmp_path / "changed.mcap"
    rewrite(sim_log, changed, edit_metadata=softer_gain)
    report = replay(str(changed), loads)
    assert not report.identical
    assert report.max_difference > 0.0


def test_log_without_metadata_is_a_clear_error(sim_log: Path, tmp_path: Path) -> None:
    bare = tmp_path / "bare.mcap"
    rewrite(sim_log, bare, edit_metadata=lambda name, data: {"note": "stripped"})
    with pytest.raises((LogError, ValueError)):
        replay(str(bare), loads)


def test_cli_replay_reports_identical(sim_log: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "swabd.app.cli", "log", "replay", str(sim_log)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert "bit-identical" in result.stdout


def test_replay_from_pixels_with_lossless_frames(tmp_path: Path) -> None:
    """With lossless frames logged, replay re-runs extraction too: still bit-identical."""
    config = load(Path(__file__).resolve().parents[1] / "config.toml")
    config = config.replace("log", lossless_frames=True)
    path = tmp_path / "lossless.mcap"
    assert _run_one((config, load_force(config), 6, 0, path, "")).success
    # the first 700 cycles cover the reference capture, the zero blob, approach and insert
    report = replay(str(path), loads, from_pixels=True, max_cycles=700)
    assert report.cycles == 700
    assert report.identical, (report.max_difference, report.worst_field, report.mismatches)


def test_from_pixels_needs_lossless_frames(sim_log: Path) -> None:
    with pytest.raises(LogError, match="no lossless frames"):
        replay(str(sim_log), loads, from_pixels=True)

"""`swabd log replay`: a simulated sampling's log replays bit-identically through the cycle; an
altered input is found at its cycle, with the fields it changed; a cut log is one line.

The daemon's logs (real time): tests/test_log_replay_daemon.py.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from swabd.app.registry import load, loads
from swabd.calibration.files import load_force
from swabd.evaluation.simulate import _run_one
from swabd.log.plot import plot_data
from swabd.log.reader import LogError, LogReader
from swabd.log.replay import replay
from swabd.log.topics import TOPIC_CYCLE


def test_sim_log_replays_bit_identically(sim_log: Path) -> None:
    report = replay(str(sim_log), loads)
    assert report.cycles > 1000
    assert report.identical, (report.max_difference, report.worst_field, report.mismatches)
    assert report.max_difference == 0.0


def rewrite(
    source: Path, target: Path, edit_metadata=None, edit_message=None, topic: str = TOPIC_CYCLE
) -> None:
    """Copy a log, optionally changing a metadata record or the messages of ``topic`` (an
    edit returning None drops the message)."""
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
            if edit_message is not None and channel.topic == topic:
                data = edit_message(message.sequence, data)
                if data is None:  # dropped
                    continue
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


def _alter_arm_x(at_cycle: int, by_m: float):
    def edit(sequence: int, data: bytes) -> bytes:
        if sequence != at_cycle:
            return data
        record = json.loads(data)
        record["arm_x_m"] += by_m
        return json.dumps(record).encode()

    return edit


def test_an_altered_input_is_the_first_divergence_with_its_fields(
    sim_log: Path, tmp_path: Path
) -> None:
    """One arm sample moved by 1 mm mid-sampling: the replay differs first at that very
    cycle, names what it changed (the nominal tip) with the recorded and replayed values,
    and, no logged input explaining it, calls it a regression."""
    at = 2000
    altered = tmp_path / "altered.mcap"
    rewrite(sim_log, altered, edit_message=_alter_arm_x(at, 1e-3))
    report = replay(str(altered), loads)
    assert not report.identical
    first = report.first
    assert first is not None and first.cycle == at
    assert first.cause == "regression" and not first.expected
    fields = {name: (recorded, replayed) for name, recorded, replayed in first.fields}
    assert "tip_x_m" in fields or "tip_z_m" in fields, fields
    assert "arm_x_m" not in fields  # the input itself is replayed as logged
    for recorded, replayed in fields.values():
        assert recorded != replayed
    line = first.line()
    assert line.startswith(f"first divergence at cycle {at} ") and "regression" in line


def test_cli_prints_the_first_divergence(sim_log: Path, tmp_path: Path) -> None:
    altered = tmp_path / "altered.mcap"
    rewrite(sim_log, altered, edit_message=_alter_arm_x(1500, 1e-3))
    result = subprocess.run(
        [sys.executable, "-m", "swabd.app.cli", "log", "replay", str(altered), "--json"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 1, result.stderr
    out = json.loads(result.stdout.splitlines()[-1])
    assert not out["identical"]
    first = out["first_divergence"]
    assert first["cycle"] == 1500 and first["cause"] == "regression"
    assert first["fields"] and all(f["recorded"] != f["replayed"] for f in first["fields"])


def test_a_cut_log_is_one_line(sim_log: Path, tmp_path: Path) -> None:
    data = sim_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogError) as caught:
        replay(str(cut), loads)
    message = str(caught.value)
    assert "\n" not in message and "truncated after" in message
    assert "replay needs a complete log" in message and "swabd log recover" in message
    result = subprocess.run(
        [sys.executable, "-m", "swabd.app.cli", "log", "replay", str(cut)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 2 and result.stdout == ""
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr


def test_a_dropped_record_is_an_expected_difference_where_it_is_missing(
    sim_log: Path, tmp_path: Path
) -> None:
    """Records the writer dropped (real time never waits for the disk): the replay stops at
    the gap, names it and calls it expected, not a regression."""
    gap = tmp_path / "gap.mcap"
    rewrite(sim_log, gap, edit_message=lambda seq, data: None if seq in (900, 901) else data)
    report = replay(str(gap), loads)
    first = report.first
    assert first is not None and first.cycle == 902 and first.fields == ()
    assert first.cause == "dropped_records" and first.expected
    assert "cycles 900..901, 2 records" in first.detail
    assert report.cycles == 900  # compared up to the gap, none after it


def test_the_plot_labels_each_sampling_area(sim_log: Path) -> None:
    """A full simulated sampling: one labelled span per area, in the configured order, inside
    SAMPLE, with no fault marked."""
    config = load(Path(__file__).resolve().parents[1] / "config.toml")
    data = plot_data(LogReader(sim_log))
    assert [a.area for a in data.areas] == list(config.sequencer.areas)
    sample = [b for b in data.bands if b.phase == "sample"]
    assert len(sample) == 1
    for area in data.areas:
        assert sample[0].start_s <= area.start_s < area.end_s <= sample[0].end_s
    assert data.marks == [] and data.misses == []

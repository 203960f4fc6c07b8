"""A real simulated sampling's log: what `swabd log info` and an independent reader see."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from swabd.app.loopback import FIELD_INDEX, read_cycles
from swabd.app.registry import load
from swabd.calibration.files import load_force
from swabd.core.faults import FaultCode
from swabd.evaluation.simulate import _run_one, summarise
from swabd.log.info import info
from swabd.log.recover import is_complete
from swabd.log.topics import TOPIC_CYCLE, TOPIC_IMAGE, TOPIC_LOG, TOPIC_POSE
from tests.test_log_node import _skip_reason, read_with_node

from .conftest import ROOT

NODE_READER = Path(__file__).resolve().parent / "node" / "read.mjs"


def test_info_summarises_the_sampling(sim_log_run) -> None:
    path, result = sim_log_run
    summary, warning = info(path)
    assert warning is None
    assert summary["status"] == "finished" and summary["indexed"]
    topics = {t["topic"]: t for t in summary["topics"]}
    cycles = topics[TOPIC_CYCLE]["count"]
    assert cycles == pytest.approx(result.sim_time_s / 0.008, abs=2)
    assert topics[TOPIC_CYCLE]["rate_hz"] == pytest.approx(125.0, rel=0.01)
    assert topics[TOPIC_IMAGE]["rate_hz"] == pytest.approx(10.0, rel=0.05)
    assert topics[TOPIC_POSE]["count"] > 0 and topics[TOPIC_LOG]["count"] > 10
    phases = [p["phase"] for p in summary["phases"]]
    assert phases[0] == "idle" and phases[-1] == "done"
    assert {"prepare", "grip", "approach", "insert", "sample", "retract"} <= set(phases)
    assert summary["peak_force_n"] <= 0.35
    assert summary["faults"] == [] and summary["dropped_records"] == 0
    assert summary["dropped_bytes"] == 0


def test_independent_reader_validates_every_message(sim_log) -> None:
    """The same file through @mcap/core + ajv (tests/node), when Node.js is installed."""
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    summary = read_with_node(sim_log)
    assert summary["ok"], summary["errors"]
    assert all(c["invalid"] == 0 for c in summary["channels"].values())
    assert summary["log_time_ordered"] and summary["statistics_match"]
    assert {"config", "calibration", "software", "host", "session"} <= set(summary["metadata"])


def test_plot_and_export_run_on_the_sampling(sim_log, tmp_path: Path) -> None:
    png = tmp_path / "plot.png"
    base = [sys.executable, "-m", "swabd.app.cli", "log"]
    done = subprocess.run([*base, "plot", str(sim_log), "-o", str(png)], capture_output=True)
    assert done.returncode == 0, done.stderr
    assert png.stat().st_size > 20_000
    out = tmp_path / "cycle.jsonl"
    done = subprocess.run(
        [*base, "export", str(sim_log), "--topic", TOPIC_CYCLE, "--jsonl", "-o", str(out)],
        capture_output=True,
    )
    assert done.returncode == 0, done.stderr
    rows = out.read_text().splitlines()
    assert json.loads(rows[0])["phase"] == "idle" and json.loads(rows[-1])["phase"] == "done"


def test_sigterm_finishes_the_log(tmp_path: Path) -> None:
    """SIGTERM during `swabd sim --log`: the file is finished (footer, index), not left open."""
    import signal
    import time

    path = tmp_path / "term.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "swabd.app.cli", "sim", "--episodes", "1", "--log", str(path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        cwd=Path(__file__).resolve().parents[1],
    )
    deadline = time.monotonic() + 30.0
    # logging is under way: 100 kB of records past the header and metadata (the config's text
    # alone is ~100 kB, so a fixed size was reached before the first cycle)
    start_size = None
    while start_size is None or path.stat().st_size < start_size + 100_000:
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
        if start_size is None and path.exists() and path.stat().st_size > 0:
            start_size = path.stat().st_size
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 128 + signal.SIGTERM
    assert is_complete(path)
    summary, warning = info(path)
    assert warning is None and summary["status"] == "finished"
    assert summary["messages"] > 100


def test_unfinished_logs_are_recovered_at_the_next_start(sim_log, tmp_path: Path) -> None:
    cut = tmp_path / "killed.mcap"
    data = sim_log.read_bytes()
    cut.write_bytes(data[: len(data) // 2])  # what SIGKILL / power loss leaves behind
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "swabd.app.cli",
            "sim",
            "--episodes",
            "1",
            "--log",
            str(tmp_path / "next.mcap"),
        ],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert done.returncode == 0, done.stderr
    assert "killed.mcap: unfinished" in done.stderr
    recovered = tmp_path / "killed.recovered.mcap"
    summary, _ = info(recovered)
    assert summary["status"] == "recovered" and summary["messages"] > 100


def test_the_latched_fault_code_travels_to_the_log_and_the_summary(tmp_path: Path) -> None:
    """A SIGTERM mid-sampling: the sequencer latches the operator's abort (no supervisor
    fault); its code is in every record from then on, and the summary counts the code."""
    config = load(ROOT / "config.toml")
    path = tmp_path / "sigterm.mcap"
    result = _run_one((config, load_force(config), 1, 0, path, "sigterm"))
    assert result.fault == "operator abort: SIGTERM" and result.fault_code is FaultCode.OPERATOR
    assert summarise([result])["faults"] == {"operator": 1}
    records = read_cycles(path)
    fault, latched, new = (FIELD_INDEX[k] for k in ("fault", "latched_code", "fault_code"))
    first = next(k for k, rec in enumerate(records) if rec[fault])
    assert first > 0 and all(rec[latched] == "" for rec in records[:first])
    assert all(rec[latched] == "operator" for rec in records[first:])
    assert all(rec[new] == "" for rec in records)  # not the supervisor's: no new fault code

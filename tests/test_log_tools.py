"""`swabd log info|plot|export` on synthetic logs written with the reference mcap writer.

Covers swabd/log/reader.py, info.py, plot.py, export.py and their commands in
swabd/app/log_commands.py.
"""

from __future__ import annotations

import csv
import io
import json
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from swabd.app.cli import main
from swabd.control.sequencer import Phase
from swabd.log.info import info
from swabd.log.plot import PHASE_COLOURS, plot_data
from swabd.log.reader import LogError, LogMessage, LogReader
from swabd.log.topics import TOPIC_CYCLE, TOPIC_IMAGE, TOPIC_LOG, TOPIC_POSE
from tests.logfixtures import (
    CYCLE_FIELDS,
    FAULT_AT_SAMPLE_CYCLE,
    FAULT_REASON,
    NOMINAL,
    PERIOD_S,
    SyntheticLog,
    write_synthetic_log,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, SyntheticLog]:
    d = tmp_path_factory.mktemp("logs")
    out = {
        "nominal": write_synthetic_log(d / "nominal.mcap"),
        "fault": write_synthetic_log(d / "fault.mcap", fault=True),
        "unfinished": write_synthetic_log(d / "unfinished.mcap", finish=False),
        "recovered": write_synthetic_log(d / "run.mcap", recovered=True),
        "small_chunks": write_synthetic_log(d / "small.mcap", chunk_size=16 * 1024),
    }
    return out


def _cut(src: Path, dst: Path, fraction: float = 0.5) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


def _info_json(capsys: pytest.CaptureFixture[str], path: Path) -> tuple[dict, str]:
    assert main(["log", "info", str(path), "--json"]) == 0
    out, err = capsys.readouterr()
    return json.loads(out.strip().splitlines()[-1]), err


# -- info ---------------------------------------------------------------------------------------


def test_info_nominal(logs: dict[str, SyntheticLog], capsys: pytest.CaptureFixture[str]) -> None:
    log = logs["nominal"]
    r, err = _info_json(capsys, log.path)
    assert err == ""
    assert r["status"] == "finished" and r["indexed"] and not r["truncated"]
    assert r["duration_s"] == pytest.approx(log.duration_s, abs=1e-9)
    counts = {t["topic"]: t["count"] for t in r["topics"]}
    assert counts == log.counts
    rates = {t["topic"]: t["rate_hz"] for t in r["topics"]}
    assert rates[TOPIC_CYCLE] == pytest.approx(125.0, rel=1e-3)
    assert rates[TOPIC_POSE] == pytest.approx(125.0, rel=1e-3)
    assert rates[TOPIC_IMAGE] == pytest.approx(5.0, rel=1e-3)
    assert [(p["phase"], p["cycles"]) for p in r["phases"]] == log.phases
    # durations: cycles x 8 ms, starts: cumulative
    start = 0.0
    for p, (_, n) in zip(r["phases"], log.phases, strict=True):
        assert p["start_s"] == pytest.approx(start, abs=1e-6)
        assert p["duration_s"] == pytest.approx(n * 0.008, abs=1e-6)
        start += n * 0.008
    assert r["final_phase"] == "done"
    assert r["peak_force_n"] == pytest.approx(log.peak_force_n, abs=1e-6)
    assert r["peak_force_n"] == pytest.approx(0.27, abs=1e-3)
    assert r["peak_force_phase"] == "sample"
    assert r["mean_sample_force_n"] == pytest.approx(log.mean_sample_force_n, abs=1e-6)
    assert r["sample_cycles"] == 150
    assert r["faults"] == []
    assert r["max_deadline_misses"] == 1
    assert r["dropped_records"] == 0 and r["dropped_bytes"] == 0
    assert set(r["metadata"]) >= {"config", "calibration", "software", "host", "session"}
    assert r["session"]["command"] == "sim"


def test_info_fault(logs: dict[str, SyntheticLog], capsys: pytest.CaptureFixture[str]) -> None:
    log = logs["fault"]
    r, _ = _info_json(capsys, log.path)
    assert [(p["phase"], p["cycles"]) for p in r["phases"]] == log.phases
    assert r["final_phase"] == "hold"
    assert r["peak_force_n"] == pytest.approx(0.55)
    reasons = {(f["source"], f["reason"]) for f in r["faults"]}
    assert (TOPIC_CYCLE, "hard_force_limit") in reasons
    assert (TOPIC_LOG, log.errors[0]) in reasons
    fault_time = next(f["time_s"] for f in r["faults"] if f["source"] == TOPIC_CYCLE)
    sample = next(p for p in r["phases"] if p["phase"] == "sample")
    assert fault_time == pytest.approx(sample["start_s"] + 80 * 0.008, abs=1e-6)
    assert r["max_deadline_misses"] == 3
    assert r["dropped_records"] == 2 and r["dropped_bytes"] == log.dropped_bytes == 1843200


def test_info_human_table(logs: dict[str, SyntheticLog], capsys: pytest.CaptureFixture[str]):
    assert main(["log", "info", str(logs["fault"].path)]) == 0
    out = capsys.readouterr().out
    assert "finished" in out
    assert TOPIC_CYCLE in out and "125.00" in out
    assert "safe_retract" in out and "hard_force_limit" in out
    assert "peak 0.550 N" in out
    assert "deadline misses max 3" in out and "dropped records 2 (1843200 bytes of frames)" in out


def test_info_json_has_no_nan(logs: dict[str, SyntheticLog]) -> None:
    r, warning = info(logs["nominal"].path)
    assert warning is None
    json.dumps(r, allow_nan=False)  # raises on NaN/Infinity


def test_recovered_and_unfinished(
    logs: dict[str, SyntheticLog], capsys: pytest.CaptureFixture[str]
) -> None:
    r, _ = _info_json(capsys, logs["recovered"].path)
    assert r["status"] == "recovered"
    by_header = logs["recovered"].path.with_name("other.mcap")
    write_synthetic_log(by_header, library="swabd (recovered by swabd)")
    assert info(by_header)[0]["status"] == "recovered"
    by_name = logs["recovered"].path.with_name("run.recovered.mcap")
    write_synthetic_log(by_name)
    assert info(by_name)[0]["status"] == "recovered"
    # unfinished: no summary, so the reader streams every record; nothing is lost
    log = logs["unfinished"]
    r, err = _info_json(capsys, log.path)
    assert r["status"] == "unfinished" and not r["indexed"]
    assert {t["topic"]: t["count"] for t in r["topics"]} == log.counts
    assert [(p["phase"], p["cycles"]) for p in r["phases"]] == log.phases
    assert r["peak_force_n"] == pytest.approx(log.peak_force_n, abs=1e-6)
    assert err.strip() == (
        f"swabd: {log.path}: truncated after {sum(log.counts.values())} messages; "
        "showing what could be read"
    )


def test_streamed_and_indexed_agree(logs: dict[str, SyntheticLog], tmp_path: Path) -> None:
    """A file whose footer has no summary is streamed; the numbers are the same."""
    src = logs["nominal"].path
    data = src.read_bytes()
    # rewrite the footer: summary_start = 0 (a valid MCAP without summary)
    footer_at = len(data) - 8 - 29
    patched = data[: footer_at + 9] + struct.pack("<QQI", 0, 0, 0) + data[-8:]
    nosum = tmp_path / "nosummary.mcap"
    nosum.write_bytes(patched)
    a, _ = info(src)
    b, warning = info(nosum)
    assert warning is None and b["status"] == "finished" and not b["indexed"]
    for key in ("duration_s", "topics", "phases", "peak_force_n", "mean_sample_force_n"):
        assert a[key] == b[key], key


@pytest.mark.parametrize("variant", ["nominal", "small_chunks"])
def test_truncated_file(
    variant: str,
    logs: dict[str, SyntheticLog],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    log = logs[variant]
    cut = _cut(log.path, tmp_path / "cut.mcap")
    r, err = _info_json(capsys, cut)
    lines = err.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"swabd: {cut}: truncated after ")
    assert lines[0].endswith("; showing what could be read")
    n = int(lines[0].split("truncated after ")[1].split()[0])
    assert r["status"] == "truncated" and r["truncated"]
    assert r["messages"] == n
    counts = {t["topic"]: t["count"] for t in r["topics"]}
    total = sum(log.counts.values())
    assert 0.2 * total < n < total  # a good part before the cut, not everything
    assert counts[TOPIC_CYCLE] > 100
    # what was read is a prefix: the phases start as written
    phases = [(p["phase"], p["cycles"]) for p in r["phases"]]
    assert phases[:-1] == log.phases[: len(phases) - 1]
    # export of the truncated file gives the same rows
    assert main(["log", "export", str(cut), "--topic", TOPIC_CYCLE, "--jsonl"]) == 0
    out, err = capsys.readouterr()
    assert len(out.splitlines()) == counts[TOPIC_CYCLE]
    assert "truncated after" in err


def test_cut_anywhere_never_raises(logs: dict[str, SyntheticLog], tmp_path: Path) -> None:
    src = logs["small_chunks"].path
    for fraction in (0.0005, 0.01, 0.3, 0.77, 0.999):
        cut = _cut(src, tmp_path / f"cut{fraction}.mcap", fraction)
        try:
            r, warning = info(cut)
        except LogError as exc:  # only for files too short to hold anything
            assert "truncated after 0 messages" in str(exc) or "not an MCAP" in str(exc)
            continue
        assert r["status"] == "truncated" and warning is not None


def test_corrupt_chunk(logs: dict[str, SyntheticLog], tmp_path: Path) -> None:
    data = bytearray(logs["unfinished"].path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = b"\x00" * 64
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    r, warning = info(bad)
    assert r["status"] == "truncated" and warning and "truncated after" in warning


# -- plot ---------------------------------------------------------------------------------------


def test_plot_png(logs: dict[str, SyntheticLog], tmp_path: Path) -> None:
    out = tmp_path / "fault.png"
    rc = main(["log", "plot", str(logs["fault"].path), "-o", str(out)])
    assert rc == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    width, height = struct.unpack(">II", data[16:24])
    assert (width, height) == (1400, 1200)
    out2 = tmp_path / "small.png"
    assert main(["log", "plot", str(logs["nominal"].path), "-o", str(out2), "--width", "800",
                 "--height", "600"]) == 0  # fmt: skip
    assert struct.unpack(">II", out2.read_bytes()[16:24]) == (800, 600)


def test_plot_marks_the_fault_labels_its_bands_and_the_deadline_misses(
    logs: dict[str, SyntheticLog],
) -> None:
    """The fault log: one fault mark with its code and reason where the spike latched it; the
    SAFE_RETRACT and HOLD bands after it say why; the late cycles are two runs (one miss at
    cycle 300, then 1, 2, 3 in a row from cycle 400)."""
    data = plot_data(LogReader(logs["fault"].path))
    label = f"force_hard: {FAULT_REASON}"
    assert [(m.kind, m.label) for m in data.marks] == [("fault", label)]
    spike_cycle = sum(n for _, n in NOMINAL[:6]) + FAULT_AT_SAMPLE_CYCLE  # up to SAMPLE
    assert data.marks[0].t_s == pytest.approx(spike_cycle * PERIOD_S)
    fault_bands = [b for b in data.bands if b.phase in ("safe_retract", "hold")]
    assert [b.phase for b in fault_bands] == ["safe_retract", "hold"]
    assert all(b.why == label for b in fault_bands)
    assert all(b.why == "" for b in data.bands if b not in fault_bands)
    assert [(round(m.t_s / PERIOD_S), m.misses) for m in data.misses] == [(300, 1), (400, 3)]
    nominal = plot_data(LogReader(logs["nominal"].path))
    assert nominal.marks == [] and all(b.why == "" for b in nominal.bands)


def test_a_record_that_is_not_json_is_a_log_error() -> None:
    message = LogMessage("/swabd/cycle", 0, 0, 7, b'{"cycle": 1,', "json", "swabd.Cycle")
    with pytest.raises(LogError, match=r"^topic /swabd/cycle, sequence 7: not valid JSON"):
        message.json()
    with pytest.raises(LogError, match="not valid JSON"):
        LogMessage("/swabd/cycle", 0, 0, 8, b"\xff\xfe", "json", "swabd.Cycle").json()


def test_every_phase_has_its_own_colour() -> None:
    # a phase without a colour would be drawn white, like a record without a phase ("?")
    assert set(PHASE_COLOURS) == set(Phase)
    assert len(set(PHASE_COLOURS.values())) == len(Phase)  # the bands tell phases apart


def test_plot_without_cycles_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    from mcap.writer import Writer

    path = tmp_path / "empty.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    assert main(["log", "plot", str(path), "-o", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no /swabd/cycle messages" in err[0]


# -- export -------------------------------------------------------------------------------------


def test_export_csv_cycle(logs: dict[str, SyntheticLog], tmp_path: Path) -> None:
    log = logs["nominal"]
    out = tmp_path / "cycle.csv"
    assert (
        main(["log", "export", str(log.path), "--topic", TOPIC_CYCLE, "--csv", "-o", str(out)]) == 0
    )
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == log.counts[TOPIC_CYCLE]
    header = out.open().readline().strip().split(",")
    assert header == ["log_time_ns", "sequence", *CYCLE_FIELDS]
    assert rows[0]["phase"] == "idle" and rows[-1]["phase"] == "done"
    assert [int(r["sequence"]) for r in rows] == list(range(len(rows)))
    assert max(float(r["force_n"]) for r in rows) == pytest.approx(log.peak_force_n)
    assert rows[0]["mouth_x_m"] == ""  # null -> empty cell
    assert rows[0]["arm_enabled"] == "false"


def test_export_csv_nested_and_images(
    logs: dict[str, SyntheticLog], capsys: pytest.CaptureFixture[str]
) -> None:
    log = logs["nominal"]
    assert main(["log", "export", str(log.path), "--topic", TOPIC_POSE]) == 0  # CSV is the default
    out = capsys.readouterr().out
    rows = list(csv.DictReader(io.StringIO(out)))
    assert len(rows) == log.counts[TOPIC_POSE]
    assert "pose.position.z" in rows[0] and "pose.orientation.w" in rows[0]
    assert main(["log", "export", str(log.path), "--topic", TOPIC_IMAGE, "--csv"]) == 0
    out, err = capsys.readouterr()
    rows = list(csv.DictReader(io.StringIO(out)))
    assert len(rows) == log.counts[TOPIC_IMAGE]
    assert rows[0]["data"].endswith("bytes elided>") and rows[0]["format"] == "jpeg"
    assert "elided" in err


def test_export_jsonl(logs: dict[str, SyntheticLog], tmp_path: Path) -> None:
    log = logs["fault"]
    out = tmp_path / "log.jsonl"
    assert (
        main(["log", "export", str(log.path), "--topic", TOPIC_LOG, "--jsonl", "-o", str(out)]) == 0
    )
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows) == log.counts[TOPIC_LOG]
    assert all({"log_time_ns", "sequence", "level", "message"} <= set(r) for r in rows)
    assert [r["log_time_ns"] for r in rows] == sorted(r["log_time_ns"] for r in rows)
    assert any(r["level"] == 4 and r["message"] == log.errors[0] for r in rows)
    out = tmp_path / "img.jsonl"
    assert (
        main(["log", "export", str(log.path), "--topic", TOPIC_IMAGE, "--jsonl", "-o", str(out)])
        == 0
    )
    import base64

    first = json.loads(out.read_text().splitlines()[0])
    assert base64.b64decode(first["data"])[:2] == b"\xff\xd8"  # the JPEG is kept in JSONL


def test_export_unknown_topic(logs: dict[str, SyntheticLog], capsys: pytest.CaptureFixture[str]):
    for path in (logs["nominal"].path, logs["unfinished"].path):
        assert main(["log", "export", str(path), "--topic", "/nope"]) == 2
        _, err = capsys.readouterr()
        assert err.count("\n") == 1 and "no topic /nope" in err and TOPIC_CYCLE in err


# -- errors through the CLI ---------------------------------------------------------------------


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "swabd.app.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=60,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )


def test_missing_file_subprocess(tmp_path: Path) -> None:
    p = _run("log", "info", "missing.mcap", cwd=tmp_path)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == ["swabd: missing.mcap: no such file"]
    assert p.stdout == ""


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "empty file"),
        (b"PK\x03\x04 not an mcap at all", "not an MCAP file"),
        (b"\x89MCAP", "truncated after 0 messages"),
    ],
)
def test_unreadable_files(
    content: bytes, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    for argv in (
        ["log", "info", str(path)],
        ["log", "plot", str(path), "-o", str(tmp_path / "x.png")],
        ["log", "export", str(path), "--topic", TOPIC_CYCLE],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err and str(path) in err


def test_directory_and_unwritable_output(
    logs: dict[str, SyntheticLog], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["log", "info", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err
    out = tmp_path / "no" / "such" / "dir.csv"
    assert (
        main(["log", "export", str(logs["nominal"].path), "--topic", TOPIC_CYCLE, "-o", str(out)])
        == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot write" in err


def test_every_log_subcommand_takes_config(logs: dict[str, SyntheticLog], tmp_path: Path):
    path = str(logs["nominal"].path)
    cfg = ["--config", str(tmp_path / "unused.toml")]
    assert main(["log", "info", path, *cfg]) == 0
    assert main(["log", "plot", path, "-o", str(tmp_path / "a.png"), *cfg]) == 0
    assert (
        main(["log", "export", path, "--topic", TOPIC_LOG, "-o", str(tmp_path / "a.csv"), *cfg])
        == 0
    )

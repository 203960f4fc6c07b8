"""`swabd soak`: a short one (two samplings, ~50 s). The report's structure and that the
samplings were carried out; no timing, fault or memory thresholds (this VM is shared)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from swabd.config import load
from swabd.soak import run_soak, vm_rss_mib

ROOT = Path(__file__).resolve().parents[1]


def test_a_short_soak_reports_what_the_issue_asks_for(tmp_path: Path) -> None:
    config = load(ROOT / "config.toml").replace("daemon", log_dir=str(tmp_path / "logs"))
    lines: list[str] = []
    report = run_soak(config, minutes=10.0, seed=1, max_samplings=2, progress=lines.append)
    json.dumps(report, allow_nan=False)  # the last stdout line is this, as strict JSON
    assert report["stopped_early"] == "", report
    assert report["samplings"] == 2 and len(lines) == 2
    assert report["daemon_exit"] == 0
    assert isinstance(report["faults"], dict) and report["ended_in_mouth"] >= 0
    assert report["done_without_fault"] + sum(report["faults"].values()) >= 2
    assert report["successes"] is not None and 0 <= report["successes"] <= 2
    assert report["scoring_error"] == ""
    assert report["summary"]["episodes"] == 2  # every sampling scored like `swabd sim`
    assert report["cycles"] > 0 and report["missed_deadlines"] >= 0
    assert set(report["period_error_ms"]) == {"p50", "p99", "p999", "max"}
    assert all(v is not None for v in report["period_error_ms"].values())
    rss = report["rss_mib"]
    assert rss["start"] > 0.0 and rss["end"] > 0.0
    assert rss["growth"] == round(rss["end"] - rss["start"], 2)
    assert len(rss["per_sampling"]) == 2 and rss["per_sampling"][0] == rss["start"]
    assert rss["growth_second_half"] == round(rss["end"] - rss["per_sampling"][1], 2)
    assert Path(report["log"]).exists()


def test_vm_rss_reads_this_process() -> None:
    assert vm_rss_mib(os.getpid()) > 1.0

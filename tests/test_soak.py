"""`swabd soak`: a short one (two samplings, ~50 s). The report's structure and that the
samplings were carried out; no timing, fault or memory thresholds (this VM is shared)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from swabd.app.loopback import FIELD_INDEX, FIELDS
from swabd.app.registry import load
from swabd.app.soak import STALL_WINDOW_S, fault_after_stall, run_soak, vm_rss_mib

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
    assert 0 <= report["faults_after_stall"] <= sum(report["faults"].values())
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


def _records(misses: dict[int, int], fault_at: int | None, n: int = 100) -> list[tuple]:
    """n cycle records 8 ms apart; ``misses``: record -> consecutive deadline misses."""
    records = []
    for k in range(n):
        values = dict.fromkeys(FIELDS)
        values.update(time_s=0.008 * k, deadline_misses=misses.get(k, 0), fault_code="")
        if fault_at is not None and k >= fault_at:
            values["fault_code"] = "arm_stale"  # latched from its first cycle on
        records.append(tuple(values[name] for name in FIELDS))
    assert len(FIELD_INDEX) == len(FIELDS)
    return records


def test_a_fault_right_after_a_missed_deadline_is_counted_as_after_a_stall() -> None:
    within = round(STALL_WINDOW_S / 0.008) - 1  # cycles
    assert fault_after_stall(_records({50: 12}, fault_at=50))  # the cycle after the stall
    assert fault_after_stall(_records({50: 3}, fault_at=50 + within))
    assert not fault_after_stall(_records({10: 3}, fault_at=50 + within))  # long before
    assert not fault_after_stall(_records({}, fault_at=50))  # no stall at all
    assert not fault_after_stall(_records({60: 5}, fault_at=50))  # the stall came after it
    assert not fault_after_stall(_records({50: 12}, fault_at=None))  # no fault

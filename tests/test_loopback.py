"""Real time, real drivers, real process boundaries: `hal_sim serve` + `swabd run` (~25 s each)."""

from __future__ import annotations

from pathlib import Path

import pytest

from swabd.config import load
from swabd.loopback import run_loopback

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def config(tmp_path: Path):
    return load(ROOT / "config.toml").replace("daemon", log_dir=str(tmp_path / "logs"))


def test_a_full_sampling_in_real_time_through_the_drivers(config) -> None:
    """Up to three attempts: this shared VM sometimes stalls every thread for ~70 ms, and the
    supervisor must then fault on the consecutive deadline misses. An attempt may fail only
    that way, and only safely (latched, retracted out of the mouth); one must succeed."""
    for _attempt in range(3):
        result = run_loopback(config, seed=3, timeout_s=60.0)
        if result["success"]:
            break
        assert "deadline misses" in result["fault"], result
        assert result["final_phase"] == "hold" and result["tip_depth_m"] < 0.0, result
    assert result["success"], result
    assert result["daemon_exit"] == 0
    assert set(result["surfaces_touched"]) == {"left", "right", "posterior"}
    assert result["peak_force_n"] <= config.safety.soft_force_limit_n
    assert result["log_status"] == "finished" and result["dropped_records"] == 0
    assert result["tip_depth_m"] < 0.0  # retracted out of the mouth


def test_sigterm_during_sampling_retracts_and_exits_cleanly(config) -> None:
    result = run_loopback(config, seed=4, timeout_s=60.0, sigterm_in="sample")
    assert result["daemon_exit"] == 0
    assert result["final_phase"] == "hold"  # SAFE_RETRACT, then HOLD: nothing moves
    assert result["log_status"] == "finished"
    assert result["tip_depth_m"] < 0.0  # the swab is out of the mouth

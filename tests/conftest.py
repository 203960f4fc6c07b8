"""Shared fixtures: one logged simulated sampling for the log tests (run once per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from swabd.app.registry import load
from swabd.calibration.files import load_force
from swabd.evaluation.simulate import EpisodeResult, _run_one

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def sim_log_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, EpisodeResult]:
    """`swabd sim --seed 5 --log PATH` for one episode: the log and the episode's result."""
    config = load(ROOT / "config.toml")
    path = tmp_path_factory.mktemp("simlog") / "episode.mcap"
    result = _run_one((config, load_force(config), 5, 0, path, ""))
    assert result.success, result.fault
    return path, result


@pytest.fixture(scope="session")
def sim_log(sim_log_run: tuple[Path, EpisodeResult]) -> Path:
    return sim_log_run[0]

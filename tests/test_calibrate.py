"""The force-gauge calibration procedure on the simulated rig: images and gauge readings only."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from swabd.calibrate import calibrate
from swabd.config import load
from swabd.simulate import load_calibration

ROOT = Path(__file__).resolve().parents[1]


def test_calibration_fits_the_rig_within_target() -> None:
    config = load(ROOT / "config.toml")
    report = calibrate(config, seed=11)
    assert report.calibration.samples == 160  # as the paper's 160 gauge readings
    assert report.validation_samples > 50
    assert report.validation_mae_n < 0.02  # the design's target (paper: 0.052 N)
    # the fit recovers the camera mounting as an orthogonal map
    m = report.calibration.image_to_tool
    assert np.allclose(m @ m.T, np.eye(2), atol=1e-9)


def test_shipped_calibration_agrees_with_a_fresh_fit() -> None:
    config = load(ROOT / "config.toml")
    shipped = load_calibration(config)
    fresh = calibrate(config, seed=23).calibration
    assert np.allclose(shipped.image_to_tool, fresh.image_to_tool, atol=0.02)
    for a, b in zip(shipped.axes, fresh.axes, strict=True):
        for t in (5.0, 20.0, 40.0):
            if a.t_min_px <= t <= a.t_max_px or a.t_min_px <= -t <= a.t_max_px:
                tt = t if a.t_min_px <= t <= a.t_max_px else -t
                assert abs(a.force_n(tt) - b.force_n(tt)) < 0.01

"""Force calibration: fitting the image rotation and per-axis quadratics, range flags, storage."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swabd.sensing.force import CalibrationSample, ForceCalibration, fit

# A sensor whose image is rotated 90° and flipped relative to the tool frame.
IMAGE_FROM_TOOL = np.array([[0.0, -1.0], [-1.0, 0.0]])


def true_force(t_px: float, a1: float = 0.004, a2: float = 6e-5) -> float:
    return a1 * t_px + a2 * t_px * abs(t_px)


def synthetic_samples(rng: np.random.Generator) -> list[CalibrationSample]:
    samples = []
    for axis in range(3):
        for sign in (1.0, -1.0) if axis < 2 else (-1.0,):
            for t in np.linspace(2.0, 60.0, 20):
                force = sign * true_force(t) + rng.normal(0.0, 0.002)
                if axis < 2:
                    tool = np.zeros(2)
                    tool[axis] = sign * t
                    du, dv = IMAGE_FROM_TOOL @ tool + rng.normal(0.0, 0.1, 2)
                    samples.append(CalibrationSample(axis, force, (du, dv, 0.0)))
                else:
                    samples.append(CalibrationSample(axis, force, (0.0, 0.0, t)))
    return samples


@pytest.fixture
def calibration() -> ForceCalibration:
    return fit(synthetic_samples(np.random.default_rng(3)), 19.0, "synthetic")


def test_fit_recovers_rotation_and_curve(calibration: ForceCalibration) -> None:
    assert np.allclose(calibration.image_to_tool @ IMAGE_FROM_TOOL, np.eye(2), atol=0.01)
    for axis in calibration.axes:
        assert axis.rms_error_n < 0.004
        assert axis.force_n(40.0) == pytest.approx(true_force(40.0), abs=0.005)


def test_tactile_offset_points_along_the_force(calibration: ForceCalibration) -> None:
    zero = (320.0, 240.0, 15.0)
    du, dv = IMAGE_FROM_TOOL @ np.array([30.0, 0.0])
    t = calibration.tactile_offset_px(320.0 + du, 240.0 + dv, 15.0, zero)
    assert t[0] == pytest.approx(30.0, abs=0.3)
    assert abs(t[1]) < 0.3
    # the blob grows when the tip is pushed back: force along -z
    t = calibration.tactile_offset_px(320.0, 240.0, 25.0, zero)
    assert t[2] == pytest.approx(-10.0)


def test_estimate_and_over_range(calibration: ForceCalibration) -> None:
    inside = calibration.estimate(np.array([30.0, -20.0, -5.0]), margin_px=2.0)
    assert not inside.over_range
    assert inside.force_n[0] == pytest.approx(true_force(30.0), abs=0.005)
    assert inside.force_n[1] == pytest.approx(-true_force(20.0), abs=0.005)
    beyond = calibration.estimate(np.array([80.0, 0.0, 0.0]), margin_px=2.0)
    assert beyond.over_range and beyond.over_range_axes == "x"
    assert beyond.force_n[0] > inside.force_n[0]  # flagged, never clipped or zeroed
    pulled = calibration.estimate(np.array([0.0, 0.0, 10.0]), margin_px=2.0)
    assert pulled.over_range_axes == "z"  # tension was never calibrated


def test_inverse_gives_the_offset_for_a_force(calibration: ForceCalibration) -> None:
    for axis in range(3):
        for force in (0.05, 0.22, -0.22):
            t = calibration.offset_for_force_px(axis, force)
            assert calibration.axes[axis].force_n(t) == pytest.approx(force, abs=1e-9)


def test_save_load_round_trip(calibration: ForceCalibration, tmp_path: Path) -> None:
    path = tmp_path / "cal.json"
    calibration.save(path)
    loaded = ForceCalibration.load(path)
    assert np.array_equal(loaded.image_to_tool, calibration.image_to_tool)
    assert loaded.axes == calibration.axes


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"format": "swabd-force-calibration/1", "image_to', "invalid force calibration"),
        ('{"format": "other"}', "unknown format"),
        ("", "invalid force calibration"),
    ],
)
def test_corrupt_file_is_a_clear_error(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "cal.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        ForceCalibration.load(path)
    assert str(path) in str(info.value)


def test_non_increasing_fit_is_rejected() -> None:
    samples = [CalibrationSample(0, 0.01 * i, (float(i), 0.0, 0.0)) for i in range(1, 6)]
    samples += [CalibrationSample(1, 0.01 * i, (0.0, float(i), 0.0)) for i in range(1, 6)]
    # radius shrinking while the tip is pushed back: a broken sensor or a wrong sign
    samples += [CalibrationSample(2, -0.01 * i, (0.0, 0.0, -float(i))) for i in range(1, 6)]
    with pytest.raises(ValueError, match="not increasing"):
        fit(samples, 19.0, "x")

"""`swabd calibrate`: the paper's force-gauge calibration, on the simulated rig.

The procedure a technician follows on the real device, step by step: photograph the bare
film (reference), grip the swab and photograph it unloaded (zero-force blob), then load the
tip with a gauge along each tool axis over the working range and record (blob, gauge force)
pairs — 160 of them, like the paper — and fit :mod:`swabd.force`'s model. A second, held-out
set of readings measures the accuracy of the fit over 0.05-0.35 N. Only images and gauge
readings are used: nothing is read from the simulator's internals.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from swabd.config import Config
from swabd.force import AXES, CalibrationSample, ForceCalibration, fit
from swabd.tactile import (
    BlobMeasurement,
    ContactExtractor,
    ContactStatus,
    ReferenceBuilder,
    ZeroBlob,
    ZeroBlobBuilder,
)

#: Loads per direction: x+, x-, y+, y- and z (pushed back) -> 5 x 32 = 160 samples.
LOADS_PER_DIRECTION = 32
MAX_LOAD_N = 0.45  # beyond the hard limit's neighbourhood of interest, inside the film's range
MIN_LOAD_N = 0.01
VALIDATION_RANGE_N = (0.05, 0.35)
DIRECTIONS = ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0), (2, -1.0))


@dataclass(frozen=True)
class CalibrationReport:
    calibration: ForceCalibration
    validation_mae_n: float
    validation_max_error_n: float
    validation_samples: int


def _measure(extractor: ContactExtractor, frame) -> BlobMeasurement:
    m = extractor.extract(frame)
    if m.status is not ContactStatus.CONTACT:
        raise ValueError(f"calibration frame {frame.sequence}: no contact blob ({m.reason})")
    return m


def _offset(m: BlobMeasurement, zero: ZeroBlob) -> tuple[float, float, float]:
    return (m.x_px - zero.x_px, m.y_px - zero.y_px, m.r_px - zero.r_px)


def calibrate(config: Config, seed: int) -> CalibrationReport:
    from hal_sim.rig import CalibrationRig

    rng = np.random.default_rng(seed)
    rig = CalibrationRig(config.sim, rng)
    tactile = config.tactile
    builder = ReferenceBuilder(tactile)
    while not builder.add(rig.bare_film()):
        pass
    reference = builder.result({"source": "hal_sim rig"})
    extractor = ContactExtractor(tactile, reference)
    zero_builder = ZeroBlobBuilder(tactile)
    while not zero_builder.add(_measure(extractor, rig.apply_force("x", 0.0).frame)):
        pass
    if zero_builder.unstable_reason():
        raise ValueError(f"calibration: {zero_builder.unstable_reason()}")
    zero = zero_builder.result()

    def readings(count: int, jitter: bool) -> list[CalibrationSample]:
        samples = []
        for axis, sign in DIRECTIONS:
            loads = np.linspace(MIN_LOAD_N, MAX_LOAD_N, count)
            if jitter:
                loads = rng.uniform(MIN_LOAD_N, MAX_LOAD_N, count)
            for load in loads:
                reading = rig.apply_force(AXES[axis], sign * float(load))
                m = _measure(extractor, reading.frame)
                samples.append(CalibrationSample(axis, reading.gauge_force_n, _offset(m, zero)))
        return samples

    calibration = fit(
        readings(LOADS_PER_DIRECTION, jitter=False),
        config.sim.rig.gripper_kpa,
        f"hal_sim rig, seed {seed}, {LOADS_PER_DIRECTION * len(DIRECTIONS)} gauge readings",
    )
    errors = []
    lo, hi = VALIDATION_RANGE_N
    for sample in readings(LOADS_PER_DIRECTION, jitter=True):
        if not lo <= abs(sample.force_n) <= hi:
            continue
        t = calibration.tactile_from_offset(*sample.offset_px)
        estimate = calibration.estimate(t, config.force.range_margin_px)
        errors.append(abs(float(estimate.force_n[sample.axis]) - sample.force_n))
    return CalibrationReport(calibration, statistics.fmean(errors), max(errors), len(errors))


def run_cli(config: Config, seed: int, out: str | None) -> int:
    report = calibrate(config, seed)
    path = Path(out) if out else Path(config.force.calibration_file)
    if not path.is_absolute() and not out:
        path = config.path.resolve().parent / path
    path.parent.mkdir(parents=True, exist_ok=True)
    report.calibration.save(path)
    cal = report.calibration
    print(f"force calibration written to {path} ({cal.source})")
    for name, axis in zip(AXES, cal.axes, strict=True):
        print(
            f"  {name}: F = {axis.a1_n_per_px:.5f} t + {axis.a2_n_per_px2:.3e} t|t|  "
            f"valid {axis.t_min_px:.1f}..{axis.t_max_px:.1f} px  rms {axis.rms_error_n:.4f} N"
        )
    print(
        f"  held-out check over {VALIDATION_RANGE_N[0]}-{VALIDATION_RANGE_N[1]} N: "
        f"mean abs error {report.validation_mae_n:.4f} N, "
        f"max {report.validation_max_error_n:.4f} N "
        f"({report.validation_samples} readings)"
    )
    return 0

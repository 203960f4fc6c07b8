"""`swabd calibrate force`: the paper's force-gauge calibration, from a CSV or the simulated rig.

The procedure a technician follows on the device: photograph the bare film (reference), grip
the swab and photograph it unloaded (zero-force blob), then load the tip with a gauge along
one tool axis at a time over the working range (the paper: 160 readings, tip offsets 10-45 mm
at 19 kPa, ~0.05-0.35 N) and record the blob's offset from the zero blob with each gauge
reading. Those rows are the CSV this module reads (docs/calibration.md, "Samples CSV"):

    axis,force_n,dx_px,dy_px,dr_px,gripper_kpa
    x,0.1234,-0.52,-31.40,0.03,19.0

``axis`` the loaded tool axis (x, y or z), ``force_n`` the gauge reading on the tip along it
(signed; pushing the tip back is negative z), ``dx_px``/``dy_px`` the blob centre's offset
along the image u (columns) and v (rows) axes, ``dr_px`` the radius change, ``gripper_kpa`` the
gripper pressure during the reading. An optional ``swab`` column names the swab each reading
was taken on (one swab differs from the next: its rear end, its seating; each swab's offsets
are from its own zero blob). Lines starting with ``#`` are comments.

The fit (:func:`swabd.sensing.force.fit`) is judged on readings it has not seen: a second file
(``--holdout``) or, with one file, cross-validation: one swab left out per fold when the file
names two or more swabs (the error a swab the fit has not seen meets, as every sampling's
swab is), else k-fold; the mean and the largest error of the loaded axis over
``validation_range_n`` must stay within ``[calibration.force]``, or the fit is refused and
nothing is written. The report gives the error per swab, too.
"""

from __future__ import annotations

import csv
import io
import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from swabd.calibration.common import CalibrationConfig, sha256_file, write_atomic
from swabd.calibration.settings import ForceFitSettings
from swabd.core.errors import DataError
from swabd.core.hal import TactileFrame
from swabd.sensing.blob import BlobMeasurement, ContactStatus
from swabd.sensing.force import AXES, CalibrationSample, ForceCalibration, fit
from swabd.sensing.tactile import (
    ReferenceBuilder,
    TactileSettings,
    ZeroBlob,
    ZeroBlobBuilder,
)
from swabd.sensing.tactile_fcn import extractor_factory

COLUMNS = ("axis", "force_n", "dx_px", "dy_px", "dr_px", "gripper_kpa")
#: columns a samples CSV may have besides COLUMNS
OPTIONAL_COLUMNS = ("swab",)
#: The directions loads are applied along: x+, x-, y+, y- and z (pushed back).
DIRECTIONS = ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0), (2, -1.0))


@dataclass(frozen=True)
class SampleSet:
    """The readings of one CSV (or one rig run) and where they came from."""

    samples: list[CalibrationSample]
    gripper_kpa: float
    source: str  # the file name, or the rig run
    sha256: str = ""  # of the file ("" for a rig run)


@dataclass(frozen=True)
class CalibrationReport:
    calibration: ForceCalibration
    validation_mae_n: float
    validation_max_error_n: float
    validation_samples: int
    method: str  # how the held-out errors were obtained
    per_axis: dict[str, tuple[float, float, int]]  # axis -> (mean, max, count)
    per_swab: dict[str, tuple[float, float, int]]  # swab -> (mean, max, count); {}: unnamed


# -- CSV ---------------------------------------------------------------------------------------
def read_samples(path: str | Path, max_pressure_spread_kpa: float) -> SampleSet:
    """The readings of a samples CSV; DataError with one line naming the row and column (also
    when their gripper pressures spread by more than ``max_pressure_spread_kpa``)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise DataError(f"{path}: cannot read samples: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    header: list[str] | None = None
    header_line = 0
    samples: list[CalibrationSample] = []
    pressures: list[tuple[float, int]] = []
    try:
        rows = list(csv.reader(io.StringIO(text)))
    except csv.Error as exc:
        raise DataError(f"{path}: not CSV: {exc}") from None
    for line, row in enumerate(rows, start=1):
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        cells = [c.strip() for c in row]
        if header is None:
            header, header_line = cells, line
            for name in header:
                if name not in COLUMNS + OPTIONAL_COLUMNS:
                    raise DataError(
                        f"{path} line {line}: unknown column {name!r} (columns: "
                        f"{', '.join(COLUMNS)}; optional: {', '.join(OPTIONAL_COLUMNS)})"
                    )
            for name in COLUMNS:
                if name not in header:
                    raise DataError(f"{path} line {line}: missing column {name!r}")
            if len(set(header)) != len(header):
                raise DataError(f"{path} line {line}: a column is named twice")
            continue
        if len(cells) != len(header):
            raise DataError(
                f"{path} line {line}: {len(cells)} fields, the header (line {header_line}) "
                f"has {len(header)}"
            )
        values = dict(zip(header, cells, strict=True))
        axis = values["axis"].lower()
        if axis not in AXES:
            raise DataError(f"{path} line {line}: column axis: {values['axis']!r} is not x, y or z")
        numbers = {name: _number(path, line, name, values[name]) for name in COLUMNS[1:]}
        swab = values.get("swab", "")
        if "swab" in values and not swab:
            raise DataError(f"{path} line {line}: column swab: empty (name the swab)")
        samples.append(
            CalibrationSample(
                AXES.index(axis),
                numbers["force_n"],
                (numbers["dx_px"], numbers["dy_px"], numbers["dr_px"]),
                swab,
            )
        )
        pressures.append((numbers["gripper_kpa"], line))
    if header is None:
        raise DataError(f"{path}: no header line (expected {','.join(COLUMNS)})")
    if not samples:
        raise DataError(f"{path}: no samples after the header")
    first, first_line = pressures[0]
    for kpa, line in pressures:
        if abs(kpa - first) > max_pressure_spread_kpa:
            raise DataError(
                f"{path} line {line}: column gripper_kpa: {kpa} differs from {first} "
                f"(line {first_line}): one calibration is made at one gripper pressure"
            )
    mean_kpa = statistics.fmean(k for k, _ in pressures)
    return SampleSet(samples, mean_kpa, str(path), sha256_file(path))


def _number(path: Path, line: int, column: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise DataError(f"{path} line {line}: column {column}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise DataError(f"{path} line {line}: column {column}: {text!r} is not finite")
    return value


def write_samples(path: Path, data: SampleSet, comments: list[str]) -> None:
    out = io.StringIO()
    for comment in comments:
        out.write(f"# {comment}\n")
    writer = csv.writer(out, lineterminator="\n")
    named = any(s.swab for s in data.samples)
    writer.writerow(COLUMNS + OPTIONAL_COLUMNS if named else COLUMNS)
    kpa = f"{data.gripper_kpa:.2f}"
    for s in data.samples:
        du, dv, dr = s.offset_px
        row = (AXES[s.axis], f"{s.force_n:.6f}", f"{du:.4f}", f"{dv:.4f}", f"{dr:.4f}", kpa)
        writer.writerow((*row, s.swab) if named else row)
    write_atomic(path, out.getvalue().encode())


# -- the simulated rig --------------------------------------------------------------------------
class GaugeReading(Protocol):
    """One reading of the rig: the sensor image and the gauge's force on the tip (N)."""

    @property
    def frame(self) -> TactileFrame: ...

    @property
    def gauge_force_n(self) -> float: ...


class GaugeRig(Protocol):
    """A gripped swab whose tip a gauge loads along a tool axis (``hal_sim.rig.CalibrationRig``,
    built by ``swabd calibrate force``)."""

    def bare_film(self) -> TactileFrame: ...

    def apply_force(self, axis: str, force_n: float) -> GaugeReading: ...

    def new_swab(self) -> None:
        """Take the gripped swab out, grip a fresh one."""


class RigSession:
    """Swabs on the simulated gauge rig: the reference, then per swab its zero blob and
    readings.

    Only images and gauge readings are used: nothing is read from the simulator's internals.
    ``rng`` is the one the rig was built with (the random loads continue its stream). The swab
    the rig holds at the start is swab 1; each further swab is gripped fresh, numbered on.
    """

    def __init__(
        self,
        tactile: TactileSettings,
        rig: GaugeRig,
        rng: np.random.Generator,
        gripper_kpa: float,
        seed: int,
        progress: Callable[[str], None],
    ) -> None:
        self.seed = seed
        self.rng = rng
        self.rig = rig
        self.gripper_kpa = gripper_kpa
        self.progress = progress
        builder = ReferenceBuilder(tactile)
        while not builder.add(self.rig.bare_film()):
            pass
        self.tactile = tactile
        # the configured extractor ([tactile] extractor): the calibration maps *its* blobs
        self.extractor = extractor_factory(tactile)(builder.result({"source": "hal_sim rig"}))
        self.swab = 1  # the swab the rig holds
        self._used = False  # whether it has been read (then the next readings take a new one)
        self.zero: ZeroBlob = self._zero()
        progress(f"rig seed {seed}: reference and swab 1's zero blob captured")

    def _zero(self) -> ZeroBlob:
        zero_builder = ZeroBlobBuilder(self.tactile)
        while not zero_builder.add(self._measure(self.rig.apply_force("x", 0.0).frame)):
            pass
        if zero_builder.unstable_reason():
            raise DataError(f"calibration: swab {self.swab}: {zero_builder.unstable_reason()}")
        return zero_builder.result()

    def _fresh_swab(self) -> None:
        """Grip a new swab and take its zero blob (unless the held one is still unread)."""
        if self._used:
            self.rig.new_swab()
            self.swab += 1
            self.zero = self._zero()
        self._used = True

    def _measure(self, frame: TactileFrame) -> BlobMeasurement:
        m = self.extractor.extract(frame)
        if m.status is not ContactStatus.CONTACT:
            raise DataError(f"calibration frame {frame.sequence}: no contact blob ({m.reason})")
        return m

    def readings(
        self,
        per_direction: int,
        load_range_n: tuple[float, float],
        jitter: bool,
        swabs: int = 1,
    ) -> SampleSet:
        """``per_direction`` loads in ``load_range_n`` along each of DIRECTIONS, evenly spaced
        or uniform random, spread over ``swabs`` fresh swabs (every ``swabs``-th load of each
        direction on one swab, so each spans the range)."""
        least_n, largest_n = load_range_n
        if not 1 <= swabs <= per_direction:
            raise DataError(f"{swabs} swabs for {per_direction} loads per direction")
        samples = []
        total = per_direction * len(DIRECTIONS)
        kind = "random" if jitter else "evenly spaced"
        loads = {}
        for axis, sign in DIRECTIONS:
            loads[axis, sign] = (
                self.rng.uniform(least_n, largest_n, per_direction)
                if jitter
                else np.linspace(least_n, largest_n, per_direction)
            )
        first = self.swab + (1 if self._used else 0)
        for k in range(swabs):
            self._fresh_swab()
            for axis, sign in DIRECTIONS:
                for load in loads[axis, sign][k::swabs]:
                    reading = self.rig.apply_force(AXES[axis], sign * float(load))
                    m = self._measure(reading.frame)
                    z = self.zero
                    offset = (m.x_px - z.x_px, m.y_px - z.y_px, m.r_px - z.r_px)
                    samples.append(
                        CalibrationSample(axis, reading.gauge_force_n, offset, str(self.swab))
                    )
            self.progress(f"{len(samples)}/{total} {kind} gauge readings (swab {self.swab})")
        which = f"swab {first}" if swabs == 1 else f"swabs {first}-{self.swab}"
        source = f"hal_sim rig, seed {self.seed}, {total} {kind} gauge readings on {which}"
        return SampleSet(samples, self.gripper_kpa, source)


# -- fit and validation -------------------------------------------------------------------------
def _errors(
    calibration: ForceCalibration,
    samples: list[CalibrationSample],
    margin_px: float,
    range_n: tuple[float, ...],
) -> list[tuple[int, str, float]]:
    """(axis, swab, |estimate - gauge|) of the loaded axis, for readings inside ``range_n``."""
    lo, hi = range_n
    out = []
    for s in samples:
        if lo <= abs(s.force_n) <= hi:
            t = calibration.tactile_from_offset(*s.offset_px)
            estimate = calibration.estimate(t, margin_px)
            out.append((s.axis, s.swab, abs(float(estimate.force_n[s.axis]) - s.force_n)))
    return out


def _folds(data: SampleSet, k: int) -> tuple[list[list[int]], str]:
    """The cross-validation's test folds (sample indices) and how they were made: one swab per
    fold when the readings name two or more swabs, else every k-th reading."""
    swabs = sorted({s.swab for s in data.samples})
    if len(swabs) >= 2:
        folds = [[i for i, s in enumerate(data.samples) if s.swab == w] for w in swabs]
        return folds, f"leave-one-swab-out cross-validation ({len(swabs)} swabs)"
    folds = [[i for i in range(len(data.samples)) if i % k == fold] for fold in range(k)]
    return folds, f"{k}-fold cross-validation"


def _summary(errors: list[tuple[int, str, float]]) -> tuple[float, float, int]:
    values = [e[-1] for e in errors]
    return statistics.fmean(values), max(values), len(values)


def _check_counts(data: SampleSet, settings: ForceFitSettings) -> None:
    counts = [sum(1 for s in data.samples if s.axis == a) for a in range(3)]
    short = [
        f"{AXES[a]} has {counts[a]}" for a in range(3) if counts[a] < settings.min_samples_per_axis
    ]
    if short:
        raise DataError(
            f"{data.source}: too few samples: need {settings.min_samples_per_axis} per axis "
            f"([calibration.force] min_samples_per_axis), {', '.join(short)}"
        )


def fit_and_validate(
    config: CalibrationConfig,
    data: SampleSet,
    holdout: SampleSet | None,
    progress: Callable[[str], None],
) -> CalibrationReport:
    """Fit ``data``; judge it on ``holdout`` or, without one, by k-fold cross-validation."""
    s = config.calibration.force
    margin = config.force.range_margin_px
    _check_counts(data, s)
    try:
        calibration = fit(data.samples, data.gripper_kpa, data.source)
    except ValueError as exc:
        raise DataError(f"{data.source}: cannot fit: {exc}") from None
    if holdout is not None:
        errors = _errors(calibration, holdout.samples, margin, s.validation_range_n)
        method = f"held-out readings ({holdout.source})"
    else:
        folds, method = _folds(data, s.cv_folds)
        errors = []
        for n, fold in enumerate(folds, start=1):
            test_set = set(fold)
            train = [x for i, x in enumerate(data.samples) if i not in test_set]
            test = [data.samples[i] for i in fold]
            try:
                partial = fit(train, data.gripper_kpa, data.source)
            except ValueError as exc:
                raise DataError(f"{data.source}: fold {n}/{len(folds)} cannot fit: {exc}") from None
            errors += _errors(partial, test, margin, s.validation_range_n)
            progress(f"cross-validation fold {n}/{len(folds)}")
    lo, hi = s.validation_range_n
    if not errors:
        raise DataError(f"no held-out readings within {lo}-{hi} N to judge the fit on")
    mean, worst, count = _summary(errors)
    per_axis = {}
    for a, name in enumerate(AXES):
        mine = [e for e in errors if e[0] == a]
        if mine:
            per_axis[name] = _summary(mine)
    swabs = sorted({e[1] for e in errors if e[1]}, key=_swab_order)
    per_swab = {w: _summary([e for e in errors if e[1] == w]) for w in swabs}
    return CalibrationReport(calibration, mean, worst, count, method, per_axis, per_swab)


def _swab_order(name: str) -> tuple[int, str]:
    """Swabs named by numbers in numeric order, others after them by name."""
    return (int(name), "") if name.isdigit() else (1 << 62, name)


def refusal(config: CalibrationConfig, report: CalibrationReport, data: SampleSet) -> str:
    """'' when the fit may be written, else the one-line reason it is refused."""
    s = config.calibration.force
    if report.validation_mae_n > s.max_mean_error_n:
        return (
            f"mean error {report.validation_mae_n:.4f} N > {s.max_mean_error_n} N "
            "([calibration.force] max_mean_error_n)"
        )
    if report.validation_max_error_n > s.max_error_n:
        return (
            f"max error {report.validation_max_error_n:.4f} N > {s.max_error_n} N "
            "([calibration.force] max_error_n)"
        )
    grip = config.sequencer
    if abs(data.gripper_kpa - grip.gripper_kpa) > grip.pressure_tolerance_kpa:
        return (
            f"samples taken at {data.gripper_kpa:.1f} kPa but [sequencer] gripper_kpa = "
            f"{grip.gripper_kpa}: the force scales with the gripper pressure"
        )
    return ""


def print_report(report: CalibrationReport, range_n: tuple[float, ...]) -> None:
    cal = report.calibration
    for name, axis in zip(AXES, cal.axes, strict=True):
        print(
            f"  {name}: F = {axis.a1_n_per_px:.5f} t + {axis.a2_n_per_px2:.3e} t|t|  "
            f"valid {axis.t_min_px:.1f}..{axis.t_max_px:.1f} px  rms {axis.rms_error_n:.4f} N"
        )
    axes = ", ".join(
        f"{name} {mean:.4f}/{worst:.4f}" for name, (mean, worst, _) in report.per_axis.items()
    )
    print(
        f"  {report.method} over {range_n[0]}-{range_n[1]} N: "
        f"mean abs error {report.validation_mae_n:.4f} N, "
        f"max {report.validation_max_error_n:.4f} N ({report.validation_samples} readings; "
        f"mean/max per axis: {axes})"
    )
    if report.per_swab:
        swabs = ", ".join(
            f"{name} {mean:.4f}/{worst:.4f}" for name, (mean, worst, _) in report.per_swab.items()
        )
        print(f"  mean/max per swab: {swabs}")

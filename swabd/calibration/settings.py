"""[calibration]: where the calibration files live and how the calibration tools judge them.

The force calibration's file stays in ``[force] calibration_file`` (the simulator, the log and
the daemon read it from there); this section holds the other two files and the procedures'
settle and acceptance rules (docs/calibration.md).
"""

from __future__ import annotations

from swabd.core.config import ConfigError, param, settings_class


@settings_class
class ReferenceCalibrationSettings:
    """[calibration.reference]: `swabd calibrate reference` and the daemon's PREPARE check."""

    vacuum_settle_s: float = param("sensor vacuum inside its band this long first", min=0.0)
    stable_frames: int = param("consecutive frames that must agree before averaging", min=2)
    frame_change_max_fraction: float = param(
        "largest spread of a block's brightness over those frames (relative)", min=0.0, max=0.5
    )
    block_px: int = param("side of the blocks whose mean brightness is compared", min=4, max=256)
    timeout_s: float = param("the whole capture must finish within this", min=0.1)
    check_max_gain_change_fraction: float = param(
        "PREPARE check: largest lighting gain change vs the calibrated reference", min=0, max=10
    )
    check_change_fraction: float = param(
        "PREPARE check: change of a pixel (of the film's mean level) that counts", min=0.0, max=1
    )
    check_max_changed_fraction: float = param(
        "PREPARE check: fraction of the film allowed to have changed", min=0.0, max=1.0
    )
    check_max_spot_area_px2: float = param(
        "PREPARE check: largest connected changed patch", min=0.0, max=1e7
    )


@settings_class
class ForceFitSettings:
    """[calibration.force]: acceptance of `swabd calibrate force`."""

    validation_range_n: tuple[float, float] = param("forces the accuracy is judged over")
    max_mean_error_n: float = param("refuse a fit whose mean held-out error is above", min=0.0)
    max_error_n: float = param("refuse a fit whose largest held-out error is above", min=0.0)
    cv_folds: int = param("cross-validation folds when no held-out file is given", min=2, max=50)
    min_samples_per_axis: int = param("fewest samples along each tool axis", min=3, max=10000)
    max_pressure_spread_kpa: float = param(
        "readings of one samples CSV may differ in gripper pressure by this much", min=0.0
    )

    def validate(self) -> None:
        lo, hi = self.validation_range_n
        if not 0.0 <= lo < hi:
            raise ConfigError(f"validation_range_n = [{lo}, {hi}]: need 0 <= low < high")
        if self.max_error_n < self.max_mean_error_n:
            raise ConfigError("max_error_n must be >= max_mean_error_n")


@settings_class
class ForceCollectSettings:
    """[calibration.force_collect]: `swabd calibrate force --collect` on the device."""

    loads_per_direction: int = param("loads along each of x+, x-, y+, y-, z", min=2, max=200)
    load_range_n: tuple[float, float] = param("smallest and largest load, N")
    swabs: int = param("the readings are spread over this many swabs", min=1, max=50)
    frames_per_reading: int = param("frames whose blob is averaged per reading", min=1, max=100)
    frame_timeout_s: float = param("a new camera frame within this, or fail", min=0.05)
    gauge_port: str = param("the force gauge's serial port (empty: typed in)")
    gauge_baud: int = param("its baud rate", min=300, max=1000000)
    gauge_line_pattern: str = param("regex of a reading line; group 'force' is the number")
    gauge_unit_n: float = param("N per unit of the gauge's number", min=1e-9)
    gauge_timeout_s: float = param("a reading line within this after asking, or fail", min=0.05)

    def validate(self) -> None:
        lo, hi = self.load_range_n
        if not 0.0 < lo < hi:
            raise ConfigError(f"load_range_n = [{lo}, {hi}]: need 0 < low < high")
        if self.swabs > self.loads_per_direction:
            raise ConfigError(
                f"swabs = {self.swabs}: must be <= loads_per_direction = "
                f"{self.loads_per_direction} (each swab takes loads along every direction)"
            )


@settings_class
class GripCalibrationSettings:
    """[calibration.grip]: `swabd calibrate grip` (the paper's tactile gripping calibration)."""

    tolerance_px: float = param("centred when the zero blob is this close to the centre", min=0)
    max_attempts: int = param("grips (the first one included) before giving up", min=1, max=20)
    nominal_px_per_mm: float = param(
        "first guess of the blob's travel per mm of swab placement", min=0.1, max=100.0
    )
    max_shift_mm: float = param("largest gripper shift of one adjustment", min=0.01, max=20.0)
    max_no_contact_frames: int = param("frames without a blob after gripping before failing", min=1)
    max_reference_rejects: int = param("invalid bare-film frames before giving up", min=1)


@settings_class
class CalibrationSettings:
    """[calibration] (nested tables carry no bounds of their own: a plain annotation)."""

    reference_file: str = param("calibrated bare-film reference (empty: no PREPARE check)")
    grip_file: str = param("grip calibration (empty: none)")
    reference: ReferenceCalibrationSettings
    force: ForceFitSettings
    force_collect: ForceCollectSettings
    grip: GripCalibrationSettings

"""The calibration files the daemon loads at start-up, each checked against the configuration.

A file of the wrong kind, version or shape, or made for other settings, is one DataError line
naming the file (the command line prints it and exits 2) before any device is opened.
:func:`load_force` is the one loader of the force calibration (the daemon, the simulations,
the grip calibration); it refuses a file made at another gripper pressure than
``[sequencer] gripper_kpa``, as ``swabd calibrate force`` refuses to fit such samples.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from swabd.calibration.common import CalibrationConfig, config_relative
from swabd.calibration.grip import GripCalibration
from swabd.calibration.reference import CalibratedReference, ReferenceCheck
from swabd.control.sequencer import GripCentring
from swabd.core.errors import DataError
from swabd.sensing.force import ForceCalibration


@dataclass(frozen=True)
class DaemonCalibrations:
    force: ForceCalibration
    reference_check: ReferenceCheck | None  # None: [calibration] reference_file = ""
    grip: GripCalibration | None  # None: [calibration] grip_file = ""


def force_file(config: CalibrationConfig) -> Path:
    """The force calibration's path ([force] calibration_file, relative to config.toml)."""
    return config_relative(config, config.force.calibration_file)


def load_force(config: CalibrationConfig) -> ForceCalibration:
    """The configured force calibration; ValueError naming the file if it cannot be read or
    was made at another gripper pressure (the force scales with it)."""
    path = force_file(config)
    force = ForceCalibration.load(path)
    grip = config.sequencer
    if abs(force.gripper_kpa - grip.gripper_kpa) > grip.pressure_tolerance_kpa:
        raise DataError(
            f"{path}: made at {force.gripper_kpa} kPa, but [sequencer] gripper_kpa = "
            f"{grip.gripper_kpa}: the force scales with the pressure; recalibrate"
        )
    return force


def reference_file(config: CalibrationConfig) -> Path | None:
    """The calibrated bare film's path (None: [calibration] reference_file = "")."""
    c = config.calibration
    return config_relative(config, c.reference_file) if c.reference_file else None


def load_reference_check(config: CalibrationConfig) -> ReferenceCheck | None:
    path = reference_file(config)
    if path is None:
        return None
    c = config.calibration
    reference = CalibratedReference.load(path)
    try:
        return ReferenceCheck(reference, config.tactile, c.reference)
    except DataError as exc:
        raise DataError(f"{path}: {exc}") from None


def grip_file(config: CalibrationConfig) -> Path | None:
    """The grip calibration's path (None: [calibration] grip_file = "")."""
    c = config.calibration
    return config_relative(config, c.grip_file) if c.grip_file else None


def load_grip(config: CalibrationConfig) -> GripCalibration | None:
    c = config.calibration
    if not c.grip_file:
        return None
    path = config_relative(config, c.grip_file)
    grip = GripCalibration.load(path)
    cu, cv = config.tactile.sensing_centre_px
    if abs(grip.centre_px[0] - cu) > 0.5 or abs(grip.centre_px[1] - cv) > 0.5:
        raise DataError(
            f"{path}: made for the sensing centre {list(grip.centre_px)}, [tactile] "
            f"sensing_centre_px = {[cu, cv]}: re-run `swabd calibrate grip`"
        )
    return grip


def load_daemon_calibrations(config: CalibrationConfig) -> DaemonCalibrations:
    return DaemonCalibrations(load_force(config), load_reference_check(config), load_grip(config))


def grip_centring(config: CalibrationConfig, grip: GripCalibration | None) -> GripCentring | None:
    """What the daemon's GRIP phase centres the swab with (None: no grip calibration)."""
    if grip is None:
        return None
    settings = config.calibration.grip
    return GripCentring(
        shift_for_offset_mm=grip.shift_for_offset_mm,
        tolerance_px=settings.tolerance_px,
        max_attempts=settings.max_attempts,
        max_shift_mm=settings.max_shift_mm,
    )

"""The rules across the control sections: what the task asks for stays inside what the
supervisor allows.

Each section checks its own keys (their absolute bounds in ``param(min=, max=)``, and its own
rules in ``validate``); these rules join two sections, so they run once all are parsed (the
section registry's ``Config.validate``, swabd/app/registry.py). A configuration that breaks
one is refused with one line naming both keys, e.g.::

    sequencer.target_force_n = 0.4: must be below safety.soft_force_limit_n = 0.35

Without them a sampling could be configured to press harder than the back-off allows, to
insert deeper than the workspace, or to move faster than the speed fault: the supervisor
would then fault (or back off) every sampling, or a smoother cap would not cap.
"""

from __future__ import annotations

from typing import Protocol

from swabd.control.motion import MotionSettings
from swabd.control.safety import SafetySettings
from swabd.control.sequencer import SequencerSettings
from swabd.core.config import ConfigError


class LimitSections(Protocol):
    """The sections these rules read (the app's ``Config`` has them all)."""

    @property
    def safety(self) -> SafetySettings: ...
    @property
    def sequencer(self) -> SequencerSettings: ...
    @property
    def motion(self) -> MotionSettings: ...
    @property
    def arm(self) -> ArmLimits: ...


class ArmLimits(Protocol):
    """The arm's own limits ([arm], drivers/piper.py's PiperSettings)."""

    @property
    def speed_percent(self) -> int: ...
    @property
    def tcp_max_speed_mps(self) -> float: ...
    @property
    def tcp_max_accel_mps2(self) -> float: ...
    @property
    def motion_limit_margin(self) -> float: ...


def arm_tcp_limits(arm: ArmLimits) -> tuple[float, float]:
    """The arm's own TCP (speed m/s, acceleration m/s^2) as it runs: its limits at 100 %
    scaled by its speed percentage (the rule below and the supervisor's tracking model)."""
    scale = arm.speed_percent / 100.0
    return arm.tcp_max_speed_mps * scale, arm.tcp_max_accel_mps2 * scale


def check_limits(config: LimitSections) -> None:
    """Raise ConfigError (one line, both keys named) for the first rule ``config`` breaks."""
    safety, sequencer, motion = config.safety, config.sequencer, config.motion
    # forces: target < soft < hard (soft < hard is [safety]'s own rule)
    if not sequencer.target_force_n < safety.soft_force_limit_n:
        raise ConfigError(
            f"sequencer.target_force_n = {sequencer.target_force_n}: must be below "
            f"safety.soft_force_limit_n = {safety.soft_force_limit_n}"
        )
    # depths: INSERT looks for the wall only inside the workspace; the stand-offs (in front of
    # the lips) are inside it too
    _at_most(
        "sequencer.max_insert_depth_m",
        sequencer.max_insert_depth_m,
        "safety.max_depth_m",
        safety.max_depth_m,
    )
    for key in ("standoff_m", "safe_retract_standoff_m"):
        _at_most(
            f"sequencer.{key}", getattr(sequencer, key), "-safety.min_depth_m", -safety.min_depth_m
        )
    # speeds: outside the mouth within the outside limit, inside within the inside limit
    for key in ("approach_speed_mps", "regrip_speed_mps"):
        _at_most(
            f"sequencer.{key}",
            getattr(sequencer, key),
            "safety.speed_limit_outside_mps",
            safety.speed_limit_outside_mps,
        )
    for key in (
        "insert_speed_mps",
        "insert_slow_speed_mps",
        "stroke_speed_mps",
        "transfer_speed_mps",
    ):
        _at_most(
            f"sequencer.{key}",
            getattr(sequencer, key),
            "safety.speed_limit_inside_mps",
            safety.speed_limit_inside_mps,
        )
    # the smoother's absolute cap: no command it lets through is one the supervisor faults
    _at_most(
        "motion.max_linear_velocity_mps",
        motion.max_linear_velocity_mps,
        "safety.speed_limit_outside_mps",
        safety.speed_limit_outside_mps,
    )
    # the arm follows the planned trajectory: its own limits, scaled by its speed percentage,
    # exceed the smoother's by the margin (else it lags and the tracking check trips)
    arm = config.arm
    speed_mps, accel_mps2 = arm_tcp_limits(arm)
    for arm_key, arm_limit, scaled, motion_key, motion_limit in (
        (
            "tcp_max_speed_mps",
            arm.tcp_max_speed_mps,
            speed_mps,
            "max_linear_velocity_mps",
            motion.max_linear_velocity_mps,
        ),
        (
            "tcp_max_accel_mps2",
            arm.tcp_max_accel_mps2,
            accel_mps2,
            "max_linear_acceleration_mps2",
            motion.max_linear_acceleration_mps2,
        ),
    ):
        needed = arm.motion_limit_margin * motion_limit
        if scaled < needed * (1.0 - 1e-9):
            raise ConfigError(
                f"arm.speed_percent = {arm.speed_percent}: the arm's {arm_key} = {arm_limit} "
                f"scaled to {scaled:g} is below arm.motion_limit_margin = "
                f"{arm.motion_limit_margin} x motion.{motion_key} = {motion_limit} "
                f"({needed:g}): the arm could not follow the planned trajectory"
            )
    # pressures: the setpoints lie inside the bands the supervisor faults outside of
    for key, band in (
        ("gripper_kpa", "gripper_band_kpa"),
        ("sensor_vacuum_kpa", "sensor_band_kpa"),
    ):
        value, (lo, hi) = getattr(sequencer, key), getattr(safety, band)
        if not lo <= value <= hi:
            raise ConfigError(
                f"sequencer.{key} = {value}: must lie in safety.{band} = [{lo}, {hi}]"
            )


def _at_most(key: str, value: float, limit_key: str, limit: float) -> None:
    if value > limit:
        raise ConfigError(f"{key} = {value}: must not exceed {limit_key} = {limit}")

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

"""Simulated sampling-position detection: the true mouth pose plus a detection error.

Stands in for the RGB-D lip-landmark detector (a later issue) behind the same
:class:`swabd.hal.MouthLocator` interface. The error is drawn once per episode (a detector
is wrong consistently for one face, not independently every frame) and the detection becomes
available ``latency_s`` after it is first asked for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from swabd.config import param
from swabd.hal import MouthPose

if TYPE_CHECKING:
    from .world import SimWorld


@dataclass(frozen=True)
class LocatorSettings:
    """[sim.locator]"""

    position_error_std_mm: float = param("detection error of the lips' centre, per axis", min=0)
    direction_error_std_deg: float = param("detection error of the insertion direction", min=0)
    latency_s: float = param("time from the request to the detection", min=0.0, max=5.0)


class SimMouthLocator:
    def __init__(self, world: SimWorld, settings: LocatorSettings, rng: np.random.Generator):
        truth = world.mouth_pose_world()
        self.true_point_m = np.asarray(truth.position_m, dtype=float)
        self.true_axis = np.asarray(truth.insertion_axis, dtype=float)
        self.position_error_m = rng.normal(0.0, settings.position_error_std_mm * 1e-3, 3)
        tilt = math.radians(settings.direction_error_std_deg)
        axis = self.true_axis + rng.normal(0.0, tilt, 3)
        self.detected_axis = axis / np.linalg.norm(axis)
        self.settings = settings
        self._requested_at = math.nan

    def locate(self, time_s: float) -> MouthPose | None:
        if math.isnan(self._requested_at):
            self._requested_at = time_s
        ready_at = self._requested_at + self.settings.latency_s
        if time_s < ready_at:
            return None
        return MouthPose(self.true_point_m + self.position_error_m, self.detected_axis, ready_at)

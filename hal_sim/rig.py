"""Force-gauge calibration rig: the paper's DYDW-005 experiment, in simulation.

A swab is gripped at a fixed pressure (19 kPa in the paper), no patient; the rig pushes the
swab tip with a known force (or to a known offset) along a tool axis and returns only what a
real rig gives: the tactile image and the gauge reading with the gauge's noise. The core's
force calibration must be fitted from these alone, never from the simulator's internals.

The swab's placement in the gripper is drawn once per rig (like one real grip), so the
zero-force blob is not at the sensing centre exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from swabd.config import param
from swabd.hal import TactileFrame

from .renderer import BlobTruth, TactileRenderer
from .swab import SensorOptics, SwabMechanics

if TYPE_CHECKING:
    from .settings import SimSettings

AXES = ("x", "y", "z")


@dataclass(frozen=True)
class RigSettings:
    """[sim.rig]: the calibration rig."""

    gripper_kpa: float = param("gripper pressure during calibration", min=1.0, max=40.0)
    gauge_noise_n: float = param("force gauge noise (std)", min=0.0, max=0.1)
    reading_interval_s: float = param("rig time between readings (lighting drifts)", min=0.0)


@dataclass(frozen=True)
class RigReading:
    """One measurement: the sensor image and the gauge's force on the tip (tool axis, N)."""

    frame: TactileFrame
    axis: str
    gauge_force_n: float


class CalibrationRig:
    """Applies known tip loads to a gripped swab and photographs the film."""

    def __init__(self, settings: SimSettings, rng: np.random.Generator) -> None:
        s = settings
        self._s = s
        self._rng = rng
        self.swab = SwabMechanics(s.swab, s.gripper, s.film)
        self.swab.set_pressure(s.rig.gripper_kpa)
        self._optics = SensorOptics(s.sensor_optics, s.renderer.sensing_centre_px)
        self._renderer = TactileRenderer(s.renderer, rng)
        off = s.patient.swab_offset_max_mm * 1e-3
        self._placement = (float(rng.uniform(-off, off)), float(rng.uniform(-off, off)))
        self._jitter = s.sensor_optics.blob_jitter_px
        self._sequence = 0
        self._time_s = 0.0

    def bare_film(self) -> TactileFrame:
        """A frame of the film with no swab on it (the reference is taken from these)."""
        return self._frame(None)

    def apply_force(self, axis: str, force_n: float) -> RigReading:
        """Load the tip with ``force_n`` along tool ``axis`` (signed; z < 0 pushes it back)."""
        return self._reading(axis, force_n)

    def apply_offset(self, axis: str, offset_mm: float) -> RigReading:
        """Displace the tip laterally by ``offset_mm`` (the paper's protocol), x or y only."""
        if axis not in ("x", "y"):
            raise ValueError(f"axis {axis!r}: offsets are lateral (x or y)")
        d = abs(offset_mm) * 1e-3
        force = math.copysign(self.swab.lateral_force(d)[0], offset_mm)
        return self._reading(axis, force)

    def _reading(self, axis: str, force_n: float) -> RigReading:
        if axis not in AXES:
            raise ValueError(f"axis {axis!r}: must be one of {AXES}")
        sw = self.swab
        lat_x = lat_y = 0.0
        delta = 0.0
        if axis == "z":
            delta = self._axial_delta(-force_n)
        else:
            d = math.copysign(sw.lateral_deflection(abs(force_n)), force_n)
            lat_x, lat_y = (d, 0.0) if axis == "x" else (0.0, d)
        blob = None
        radius = sw.contact_radius_m(delta)
        if radius is not None:
            rx, ry = sw.rear_end_offset_m(lat_x, lat_y)
            u, v = self._optics.to_image(self._placement[0] + rx, self._placement[1] + ry)
            j = self._jitter
            blob = BlobTruth(
                u + j * float(self._rng.standard_normal()),
                v + j * float(self._rng.standard_normal()),
                radius * self._optics.px_per_m,
            )
        frame = self._frame(blob)
        gauge = force_n + self._s.rig.gauge_noise_n * float(self._rng.standard_normal())
        return RigReading(frame=frame, axis=axis, gauge_force_n=gauge)

    def _frame(self, blob: BlobTruth | None) -> TactileFrame:
        self._time_s += self._s.rig.reading_interval_s
        self._sequence += 1
        image = self._renderer.render(blob, self._time_s)
        return TactileFrame(image=image, sequence=self._sequence, capture_time_s=self._time_s)

    def _axial_delta(self, push_n: float) -> float:
        """Backward displacement at which the swab resists ``push_n`` (Newton, monotone)."""
        d = 0.0
        for _ in range(50):
            f, k, _ = self.swab.axial_resistance(d)
            if k <= 0.0:
                break
            step = (f - push_n) / k
            d -= step
            if abs(step) < 1e-12:
                break
        return d

"""Randomised simulated patients: where the mouth is, how the throat is shaped, how it feels.

A patient is drawn once per episode from the ranges in ``[sim.patient]`` with the caller's
generator, so an episode is reproducible from its seed. Nominal placement: the patient sits in
front of the arm facing it, the mouth at ``mouth_nominal_world_m``; for zero tilt the insertion
axis (throat z) is world +x, the patient's right (throat x) is world +y (the patient faces
-x) and up (throat y) is world +z. The head may be tilted about the throat's x axis (nodding)
and y axis (turning).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .settings import SimSettings
from .throat import ThroatGeometry

#: world <- throat for an untilted patient (columns: throat x, y, z in world).
NOMINAL_WORLD_FROM_THROAT = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class Patient:
    """One simulated patient (truth; the core never sees this)."""

    mouth_position_world_m: tuple[float, float, float]
    tilt_x_rad: float
    tilt_y_rad: float
    throat_depth_m: float
    wall_half_width_m: float
    tongue_height_m: float
    stiffness_factor: float
    friction_coefficient: float
    swab_offset_tool_m: tuple[float, float]
    sensor_noise_factor: float
    sensor_drift_factor: float

    def world_from_throat(self) -> np.ndarray:
        """Rotation world <- throat: nominal, then tilt about throat x, then throat y."""
        cx, sx = math.cos(self.tilt_x_rad), math.sin(self.tilt_x_rad)
        cy, sy = math.cos(self.tilt_y_rad), math.sin(self.tilt_y_rad)
        rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
        ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
        return NOMINAL_WORLD_FROM_THROAT @ rx @ ry

    def throat_geometry(self, settings: SimSettings) -> ThroatGeometry:
        t = settings.throat
        k = t.tissue_stiffness_n_per_mm * 1e3 * self.stiffness_factor
        return ThroatGeometry(
            depth_m=self.throat_depth_m,
            wall_half_width_m=self.wall_half_width_m,
            tongue_height_m=self.tongue_height_m,
            palate_height_m=t.palate_height_mm * 1e-3,
            lip_depth_m=t.lip_depth_mm * 1e-3,
            opening_half_width_m=t.opening_half_width_mm * 1e-3,
            opening_half_height_m=t.opening_half_height_mm * 1e-3,
            pillar_length_m=t.pillar_length_mm * 1e-3,
            stiffness_n_per_m=k,
            damping_n_s_per_m=t.tissue_damping_n_s_per_mm * 1e3 * self.stiffness_factor,
            stick_stiffness_n_per_m=k * t.stick_stiffness_ratio,
            friction_coefficient=self.friction_coefficient,
        )


def random_patient(settings: SimSettings, rng: np.random.Generator) -> Patient:
    """Draw a patient from ``settings.patient``; the same generator state gives the same one."""
    p = settings.patient

    def uniform(bounds: tuple[float, ...], scale: float = 1.0) -> float:
        return float(rng.uniform(bounds[0], bounds[1])) * scale

    off = p.mouth_offset_max_mm * 1e-3
    mouth = tuple(float(c + rng.uniform(-off, off)) for c in p.mouth_nominal_world_m)
    tilt = math.radians(p.tilt_max_deg)
    tilt_x, tilt_y = (float(v) for v in rng.uniform(-tilt, tilt, size=2))
    lo, hi = p.stiffness_factor
    stiffness = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    swab = p.swab_offset_max_mm * 1e-3
    sx, sy = (float(v) for v in rng.uniform(-swab, swab, size=2))
    return Patient(
        mouth_position_world_m=(mouth[0], mouth[1], mouth[2]),
        tilt_x_rad=tilt_x,
        tilt_y_rad=tilt_y,
        throat_depth_m=uniform(p.throat_depth_mm, 1e-3),
        wall_half_width_m=uniform(p.wall_half_width_mm, 1e-3),
        tongue_height_m=uniform(p.tongue_height_mm, 1e-3),
        stiffness_factor=stiffness,
        friction_coefficient=uniform(p.friction_coefficient),
        swab_offset_tool_m=(sx, sy),
        sensor_noise_factor=uniform(p.sensor_noise_factor),
        sensor_drift_factor=uniform(p.sensor_drift_factor),
    )


def nominal_patient(settings: SimSettings) -> Patient:
    """The centre of every range (for tests and demos)."""
    p = settings.patient

    def mid(bounds: tuple[float, ...], scale: float = 1.0) -> float:
        return 0.5 * (bounds[0] + bounds[1]) * scale

    m = p.mouth_nominal_world_m
    return Patient(
        mouth_position_world_m=(m[0], m[1], m[2]),
        tilt_x_rad=0.0,
        tilt_y_rad=0.0,
        throat_depth_m=mid(p.throat_depth_mm, 1e-3),
        wall_half_width_m=mid(p.wall_half_width_mm, 1e-3),
        tongue_height_m=mid(p.tongue_height_mm, 1e-3),
        stiffness_factor=math.sqrt(p.stiffness_factor[0] * p.stiffness_factor[1]),
        friction_coefficient=mid(p.friction_coefficient),
        swab_offset_tool_m=(0.0, 0.0),
        sensor_noise_factor=mid(p.sensor_noise_factor),
        sensor_drift_factor=mid(p.sensor_drift_factor),
    )

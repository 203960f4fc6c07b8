"""Swab, gripper and sensor-film mechanics (quasi-static): tip force <-> tip deflection <-> blob.

The swab is a rigid stick held at its grip point by two soft pneumatic fingers. Its rear end
rests on the sensor film with a small preload. Everything here is in the tool frame
(docs/architecture.md): z along the swab towards the tip, x the device's left, y its up.

* Lateral: a tip force F bends the swab about the grip point (rotational compliance of the
  fingers). Measured as tip force vs tip offset d at 19 kPa the paper fits a quadratic
  (hardening), ``F = k1*d + k2*d^2``; here radially (the two fingers are modelled as isotropic),
  stiffness proportional to gripper pressure (paper, Fig. "relationship" A). The rear end moves
  opposite to the tip by the lever ratio a/b.
* Axial: a push on the tip moves the swab back by delta: the finger pads shear (stiffness
  proportional to pressure, saturating at the axial holding force, beyond which the swab slips
  in the grip and stays slipped) and the rear end indents the film (hardening) on top of the
  preload. The blob radius grows with the total indentation (contact-area model
  ``r^2 = r0^2 + c*delta_total``).
* Below the seating pressure the fingers do not hold the swab: it carries no load and is not
  on the film (no blob).

* Placement (:class:`SwabPlacement`): where a grip seats the swab between the fingers, and how
  a release, a shift of the open gripper and a regrip move it (the gripping calibration).

Limits: the shaft is rigid (a real shaft bends ~4 mm at 0.35 N, an order below the pivot
rotation the paper measures); gravity and the swab's inertia are neglected (~1 g); lateral and
axial are uncoupled; the film has no lateral friction on the rear end.
"""

from __future__ import annotations

import math

import numpy as np

from .settings import FilmSettings, GripperSettings, SensorOpticsSettings, SwabSettings


def _quadratic_inverse(k1: float, k2: float, force: float) -> float:
    """The d >= 0 with k1*d + k2*d^2 = force (force >= 0)."""
    if k2 <= 0.0:
        return force / k1
    return 2.0 * force / (k1 + math.sqrt(k1 * k1 + 4.0 * k2 * force))


class SwabMechanics:
    """The swab's quasi-static compliance at the current gripper pressure (SI units).

    ``set_pressure`` is called whenever the gripper pressure changes; the lateral and axial
    laws are then evaluated with plain floats (the physics loop calls them several times per
    substep).
    """

    def __init__(self, swab: SwabSettings, gripper: GripperSettings, film: FilmSettings) -> None:
        self.a_m = swab.rear_lever_m
        self.b_m = swab.front_lever_m
        self.lever_ratio = self.a_m / self.b_m
        self._gripper = gripper
        self._k1_ref = gripper.lateral_k1_n_per_mm * 1e3  # N/m
        self._k2_ref = gripper.lateral_k2_n_per_mm2 * 1e6  # N/m^2
        self._kf1 = film.k1_n_per_mm * 1e3
        self._kf2 = film.k2_n_per_mm2 * 1e6
        self.preload_n = film.preload_n
        self.preload_indentation_m = _quadratic_inverse(self._kf1, self._kf2, film.preload_n)
        self._r0_sq = (film.contact_radius0_mm * 1e-3) ** 2
        self._c = film.contact_growth_mm * 1e-3
        self.min_vacuum_kpa = film.min_vacuum_kpa
        self.slip_m = 0.0  # permanent axial slip of the swab in the grip (positive: pushed back)
        self.seated = False
        self.k1 = self.k2 = self.k_shear = self.hold_n = 0.0
        self.rest_delta_m = 0.0
        self.set_pressure(0.0)

    def set_pressure(self, gripper_kpa: float) -> None:
        """Scale the finger stiffness with pressure (paper: force ~ linear in pressure)."""
        g = self._gripper
        seated = gripper_kpa >= g.seating_pressure_kpa and gripper_kpa > 0.0
        if not seated:
            self.slip_m = 0.0  # a loose swab re-seats against the film when gripped again
        self.seated = seated
        scale = gripper_kpa / g.reference_pressure_kpa if seated else 0.0
        self.k1 = self._k1_ref * scale
        self.k2 = self._k2_ref * scale
        self.k_shear = g.axial_shear_stiffness_n_per_mm * 1e3 * scale
        self.hold_n = g.axial_hold_n_per_kpa * gripper_kpa if seated else 0.0
        self.rest_delta_m = self._rest_delta() if self.slip_m != 0.0 else 0.0

    # --- lateral ------------------------------------------------------------------------
    def lateral_force(self, deflection_m: float) -> tuple[float, float]:
        """Tip force magnitude (N) for a radial tip deflection, and its derivative (N/m)."""
        return (
            (self.k1 + self.k2 * deflection_m) * deflection_m,
            self.k1 + 2.0 * self.k2 * deflection_m,
        )

    def lateral_deflection(self, force_n: float) -> float:
        """Inverse of :meth:`lateral_force` (m)."""
        return _quadratic_inverse(self.k1, self.k2, force_n) if self.k1 > 0.0 else 0.0

    # --- axial --------------------------------------------------------------------------
    def film_force(self, indentation_m: float) -> tuple[float, float]:
        """Film reaction (N) at a total indentation and its derivative; zero once lifted."""
        if indentation_m <= 0.0:
            return 0.0, 0.0
        return (
            (self._kf1 + self._kf2 * indentation_m) * indentation_m,
            self._kf1 + 2.0 * self._kf2 * indentation_m,
        )

    def axial_resistance(self, delta_m: float) -> tuple[float, float, bool]:
        """Force (N) resisting a backward swab displacement delta, its slope, shear saturated.

        At delta = rest_delta the resistance is zero (the preload is internal).
        """
        f_film, k_film = self.film_force(self.preload_indentation_m + delta_m)
        shear = self.k_shear * (delta_m - self.slip_m)
        saturated = abs(shear) > self.hold_n
        if saturated:
            shear = math.copysign(self.hold_n, shear)
            return f_film - self.preload_n + shear, k_film, True
        return f_film - self.preload_n + shear, k_film + self.k_shear, False

    def commit_axial(self, delta_m: float) -> None:
        """After a converged step: let the swab slip if the pads' shear exceeded the hold."""
        if self.k_shear <= 0.0:
            return
        shear = self.k_shear * (delta_m - self.slip_m)
        if abs(shear) > self.hold_n:
            self.slip_m = delta_m - math.copysign(self.hold_n, shear) / self.k_shear
            self.rest_delta_m = self._rest_delta()

    def _rest_delta(self) -> float:
        """Axial displacement with the tip free (non-zero only after a slip)."""
        d = 0.0
        for _ in range(30):
            f, k = self.axial_resistance(d)[:2]
            if k <= 0.0:
                break
            step = f / k
            d -= step
            if abs(step) < 1e-12:
                break
        return d

    # --- film contact -------------------------------------------------------------------
    def rear_end_offset_m(self, tip_dx_m: float, tip_dy_m: float) -> tuple[float, float]:
        """Rear-end displacement on the film (tool x, y) for a lateral tip deflection."""
        return -self.lever_ratio * tip_dx_m, -self.lever_ratio * tip_dy_m

    def contact_radius_m(self, delta_m: float) -> float | None:
        """Radius of the rear end's contact patch; None if the rear end is off the film."""
        total = self.preload_indentation_m + delta_m
        if not self.seated or total <= 0.0:
            return None
        return math.sqrt(self._r0_sq + self._c * total)


class SensorOptics:
    """Maps tool-frame rear-end offsets (m) to image pixels: scale, rotation, v flip."""

    def __init__(self, settings: SensorOpticsSettings, centre_px: tuple[float, ...]) -> None:
        s = settings.px_per_mm * 1e3
        th = math.radians(settings.mount_rotation_deg)
        flip = -1.0 if settings.mirror_v else 1.0
        self.px_per_m = s
        self._m = (
            s * math.cos(th),
            -s * math.sin(th),
            flip * s * math.sin(th),
            flip * s * math.cos(th),
        )
        self.centre_u, self.centre_v = float(centre_px[0]), float(centre_px[1])

    def to_image(self, dx_m: float, dy_m: float) -> tuple[float, float]:
        m = self._m
        return (
            self.centre_u + m[0] * dx_m + m[1] * dy_m,
            self.centre_v + m[2] * dx_m + m[3] * dy_m,
        )


class SwabPlacement:
    """Where the swab sits between the fingers (tool x, y, m), and how a regrip moves it.

    The paper's gripping calibration: the swab waits in its holder at a fixed position, but
    every grip places it a little off the gripper's centre. With the gripper open the swab
    stays in the holder; moving the open gripper by ``shift`` and closing it again leaves the
    swab at ``offset - gain * shift + noise``: ``gain`` (near 1, drawn once per device) is how
    faithfully the fingers' closing realises a commanded shift, ``noise`` (per grip) where the
    pads' friction happens to seat the swab.
    """

    def __init__(
        self,
        offset_m: tuple[float, float],
        gain: float,
        noise_m: float,
        rng: np.random.Generator,
    ) -> None:
        self.offset_m = (float(offset_m[0]), float(offset_m[1]))
        self._gain = gain
        self._noise_m = noise_m
        self._rng = rng

    def regrip(self, shift_m: tuple[float, float]) -> None:
        """The gripper, opened, moved by ``shift_m`` (tool x, y) and closed again."""
        n = self._noise_m
        self.offset_m = (
            self.offset_m[0] - self._gain * shift_m[0] + n * float(self._rng.standard_normal()),
            self.offset_m[1] - self._gain * shift_m[1] + n * float(self._rng.standard_normal()),
        )

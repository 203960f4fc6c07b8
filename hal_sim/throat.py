"""Mouth and throat tissue: geometry and penalty contact of the swab TIP with each surface.

Throat frame (docs/architecture.md): origin at the lips' centre, z along the insertion axis
into the mouth, y up, x = y × z: the patient's right. Metres inside the code.

Surfaces (each a half-space or box corner, so penetration and normal are a few float ops):

* ``teeth``: the lips/teeth slab 0 <= z <= lip depth, open inside an ellipse (half-width,
  half-height); outside it the tip meets the face (from the front) or the ellipse's rim.
* ``tongue`` (y = tongue height < 0) and ``palate`` (y = palate height > 0) behind the teeth.
* ``right`` / ``left``: the pharyngeal walls (tonsillar pillars) at x = +w / -w over the last
  ``pillar_length`` before the posterior wall; their front faces are part of the box.
* ``posterior``: the posterior pharyngeal wall, the plane z = D.

Tissue law per surface: normal force ``k*pen + c*d(pen)/dt`` (never pulling), and Coulomb
friction regularised by a tangential stick spring (the tissue's shear compliance): the tip
drags an anchor point; the tangential force is ``-k_s*(tip - anchor)`` capped at ``mu*f_n``,
and while capped the anchor slides along, so the force opposes the sliding and never exceeds
Coulomb's bound. Unlike velocity-regularised friction this stays stable with a very soft swab
at any time step (it is a position-level law). Limits: only the tip touches (not the shaft);
surfaces are flat; tissue is linear.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: index 3 is the wall at x = +w (the patient's right), index 4 the one at x = -w (left)
SURFACES: tuple[str, ...] = ("teeth", "tongue", "palate", "right", "left", "posterior")


@dataclass(frozen=True, slots=True)
class ThroatGeometry:
    """One patient's throat (metres) and tissue (SI)."""

    depth_m: float
    wall_half_width_m: float
    tongue_height_m: float
    palate_height_m: float
    lip_depth_m: float
    opening_half_width_m: float
    opening_half_height_m: float
    pillar_length_m: float
    stiffness_n_per_m: float
    damping_n_s_per_m: float
    stick_stiffness_n_per_m: float
    friction_coefficient: float


class Throat:
    """Penetration and outward normal of the tip against every surface (plain floats)."""

    def __init__(self, geometry: ThroatGeometry) -> None:
        self.g = geometry
        g = geometry
        self._pillar_start = g.depth_m - g.pillar_length_m
        self._inv_a2 = 1.0 / g.opening_half_width_m**2
        self._inv_b2 = 1.0 / g.opening_half_height_m**2

    def penetrations(self, x: float, y: float, z: float) -> list[tuple[int, float, tuple]]:
        """Active contacts at tip (x, y, z): (surface index, penetration m, outward normal)."""
        g = self.g
        out: list[tuple[int, float, tuple]] = []
        if z < 0.0:
            return out  # in front of the face
        if z <= g.lip_depth_m:
            rho_sq = x * x * self._inv_a2 + y * y * self._inv_b2
            if rho_sq > 1.0:
                rho = math.sqrt(rho_sq)
                gx, gy = x * self._inv_a2 / rho, y * self._inv_b2 / rho
                gn = math.sqrt(gx * gx + gy * gy)
                pen_rim = (rho - 1.0) / gn
                if z < pen_rim:  # nearer the face than the rim: pushed back out of the face
                    out.append((0, z, (0.0, 0.0, -1.0)))
                else:
                    out.append((0, pen_rim, (-gx / gn, -gy / gn, 0.0)))
            return out
        pen = g.tongue_height_m - y
        if pen > 0.0:
            out.append((1, pen, (0.0, 1.0, 0.0)))
        pen = y - g.palate_height_m
        if pen > 0.0:
            out.append((2, pen, (0.0, -1.0, 0.0)))
        pen_front = z - self._pillar_start
        if pen_front > 0.0:
            w = g.wall_half_width_m
            pen = x - w
            if pen > 0.0:
                if pen_front < pen:
                    out.append((3, pen_front, (0.0, 0.0, -1.0)))
                else:
                    out.append((3, pen, (-1.0, 0.0, 0.0)))
            pen = -w - x
            if pen > 0.0:
                if pen_front < pen:
                    out.append((4, pen_front, (0.0, 0.0, -1.0)))
                else:
                    out.append((4, pen, (1.0, 0.0, 0.0)))
        pen = z - g.depth_m
        if pen > 0.0:
            out.append((5, pen, (0.0, 0.0, -1.0)))
        return out

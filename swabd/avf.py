"""AVF controller: adaptive incremental PID on the tactile error + admittance (paper eq. 3-6).

The tactile error ``e(n) = t_c(n) - t_d(n)`` (tool frame, image pixels, signed so that with
positive gains the virtual force points where the arm should move, see docs/architecture.md)
drives a single-neuron adaptive PID that produces the virtual force ``f``; an admittance model
``M xdd + D xd + S (x - x_d) = f`` turns ``f`` into the commanded Cartesian velocity.

Discrete ordering within one step ``n`` (the paper's eq. 3 and eq. 4 reference each other at
the same index, which is implicit; we resolve it as Algorithm 1 lists the updates, weights
first, then force):

1. ``z_i(n)`` from ``e(n), e(n-1), e(n-2)``.
2. eq. 4 with the force that was applied during the last interval, ``f(n-1)``, because the
   error ``z_i(n)`` is that force's result: ``w_i(n) = clamp(w_i(n-1) + v_i (u(n) - f(n-1))
   f(n-1) z_i(n))``. The paper does not bound the weights; we clamp each to configured
   bounds and report which ones hit a bound.
3. eq. 3 on the PID part ``p``: ``p(n) = p(n-1) + K sum_i w_i(n) z_i(n)``;
   ``f(n) = f_o(n) + p(n)`` (so a new offset ``f_o`` moves ``f`` at once, as eq. 2 says).
   ``f`` is bounded per axis; when it saturates, ``p`` is set back to ``f(n) - f_o(n)``, which
   is the classic anti-windup of the incremental (velocity-form) PID.
4. eq. 5 ``xdd(n) = M^-1 (f(n) - D xd(n) - S (x(n) - x_d))`` and eq. 6
   ``xd(n+1) = xd(n) + xdd(n) dt`` with the measured dt clamped to the configured range.

Completion residual: the paper's ``||M xdd + D xd + S (x - x_d) - f||`` is identically zero
when xdd comes from eq. 5 (it is reported as ``paper_residual``, for the record only). The
``residual`` we return is the static-equilibrium residual ``||f(n) - S (x(n) - x_d)||`` (N),
i.e. ``||M xdd + D xd||``: the force the spring does not balance, which drives motion. It is
zero only when the arm has settled under the current force (xd = xdd = 0) and, with the
integral term active, when the tactile error has vanished.

The first steps after :meth:`AvfController.reset` treat the missing history as equal to the
first error (``e(-1) = e(-2) = e(0)``), so ``z1 = z3 = 0`` on the first step and only the
integral term acts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from swabd.config import ConfigError, param


@dataclass(frozen=True, slots=True)
class AvfSettings:
    """Gains, adaptive-weight bounds and admittance parameters, per tool-frame axis (x, y, z)."""

    gain_n_per_px: tuple[float, ...] = param(
        "K in eq. 3: virtual force per pixel of weighted error", min=0.0, max=10.0, length=3
    )
    w1_initial: tuple[float, ...] = param(
        "initial weight of z1 = e(n)-e(n-1) (proportional action)", min=0.0, max=100.0, length=3
    )
    w2_initial: tuple[float, ...] = param(
        "initial weight of z2 = e(n) (integral action)", min=0.0, max=100.0, length=3
    )
    w3_initial: tuple[float, ...] = param(
        "initial weight of z3 = e(n)-2e(n-1)+e(n-2) (derivative action)",
        min=0.0,
        max=100.0,
        length=3,
    )
    w1_bounds: tuple[float, ...] = param("[min, max] of w1", min=0.0, max=100.0, length=2)
    w2_bounds: tuple[float, ...] = param("[min, max] of w2", min=0.0, max=100.0, length=2)
    w3_bounds: tuple[float, ...] = param("[min, max] of w3", min=0.0, max=100.0, length=2)
    w1_learning_rate_per_n2_px: tuple[float, ...] = param("v1 in eq. 4", min=0.0, max=1.0, length=3)
    w2_learning_rate_per_n2_px: tuple[float, ...] = param("v2 in eq. 4", min=0.0, max=1.0, length=3)
    w3_learning_rate_per_n2_px: tuple[float, ...] = param("v3 in eq. 4", min=0.0, max=1.0, length=3)
    force_limit_n: tuple[float, ...] = param("bound on |f| per axis", min=0.0, max=20.0, length=3)
    mass_kg: tuple[float, ...] = param("M in eq. 5 (diagonal)", min=0.001, max=100.0, length=3)
    damping_n_s_per_m: tuple[float, ...] = param(
        "D in eq. 5 (diagonal)", min=0.0, max=10000.0, length=3
    )
    stiffness_n_per_m: tuple[float, ...] = param(
        "S in eq. 5 (diagonal)", min=0.0, max=10000.0, length=3
    )
    dt_min_s: float = param("lower clamp of the measured step", min=0.0001, max=0.1)
    dt_max_s: float = param("upper clamp of the measured step", min=0.0001, max=0.1)

    def validate(self) -> None:
        """Reject settings that make bounds empty or eq. 6 (explicit Euler) unstable."""
        if self.dt_min_s > self.dt_max_s:
            raise ConfigError(f"dt_min_s = {self.dt_min_s} must be <= dt_max_s = {self.dt_max_s}")
        for name in ("w1", "w2", "w3"):
            lo, hi = getattr(self, f"{name}_bounds")
            if lo > hi:
                raise ConfigError(f"{name}_bounds = [{lo}, {hi}]: min must be <= max")
            for axis, w0 in enumerate(getattr(self, f"{name}_initial")):
                if not lo <= w0 <= hi:
                    raise ConfigError(
                        f"{name}_initial[{axis}] = {w0} must lie within {name}_bounds [{lo}, {hi}]"
                    )
        for axis, (m, d) in enumerate(zip(self.mass_kg, self.damping_n_s_per_m, strict=True)):
            # xd(n+1) = (1 - D dt / M) xd(n) + ...: keep the factor in (-1, 1] at dt_max_s.
            if d * self.dt_max_s / m >= 2.0:
                raise ConfigError(
                    f"damping_n_s_per_m[{axis}] * dt_max_s / mass_kg[{axis}] = "
                    f"{d * self.dt_max_s / m:.3g}: must be < 2 (eq. 6 would diverge)"
                )


@dataclass(frozen=True, slots=True)
class AvfOutput:
    """One AVF step; arrays are fresh copies the caller may keep."""

    virtual_force_n: np.ndarray  # (3,) f(n), after the bound
    acceleration_mps2: np.ndarray  # (3,) xdd(n), eq. 5
    velocity_mps: np.ndarray  # (3,) xd(n+1), eq. 6: the commanded velocity
    residual: float  # ||f(n) - S (x(n) - x_d)|| (N): completion test, see module doc
    paper_residual: float  # ||M xdd + D xd + S (x - x_d) - f|| as the paper writes it (~0)
    weights: np.ndarray  # (3, 3) rows w1, w2, w3; columns x, y, z
    weights_clamped: bool  # some weight update left its bounds this step
    weights_at_bound: np.ndarray  # (3, 3) bool: which weights were clamped this step
    force_saturated: bool  # some axis of f hit force_limit_n this step
    dt_s: float  # the clamped step used in eq. 6


class AvfController:
    """Adaptive virtual-force controller; all arrays preallocated, one :meth:`step` per cycle."""

    def __init__(self, settings: AvfSettings) -> None:
        self.settings = settings
        s = settings
        self._k = np.array(s.gain_n_per_px, dtype=float)
        self._w0 = np.array([s.w1_initial, s.w2_initial, s.w3_initial], dtype=float)
        self._w_lo = np.array(
            [[s.w1_bounds[0]] * 3, [s.w2_bounds[0]] * 3, [s.w3_bounds[0]] * 3], dtype=float
        )
        self._w_hi = np.array(
            [[s.w1_bounds[1]] * 3, [s.w2_bounds[1]] * 3, [s.w3_bounds[1]] * 3], dtype=float
        )
        self._v = np.array(
            [
                s.w1_learning_rate_per_n2_px,
                s.w2_learning_rate_per_n2_px,
                s.w3_learning_rate_per_n2_px,
            ],
            dtype=float,
        )
        self._f_max = np.array(s.force_limit_n, dtype=float)
        self._f_min = -self._f_max
        self._m = np.array(s.mass_kg, dtype=float)
        self._d = np.array(s.damping_n_s_per_m, dtype=float)
        self._s = np.array(s.stiffness_n_per_m, dtype=float)
        # State.
        self._w = self._w0.copy()
        self._p = np.zeros(3)  # PID part of f: f = f_o + p
        self._f = np.zeros(3)  # f(n-1)
        self._xd = np.zeros(3)  # xd(n): the velocity commanded last step
        self._e1 = np.zeros(3)  # e(n-1)
        self._e2 = np.zeros(3)  # e(n-2)
        self._fresh = True
        # Scratch.
        self._z = np.zeros((3, 3))  # rows z1, z2, z3
        self._g = np.zeros(3)  # (u - f(n-1)) f(n-1)
        self._w_new = np.zeros((3, 3))
        self._spring = np.zeros(3)
        self._xdd = np.zeros(3)
        self._tmp = np.zeros(3)
        self._tmp2 = np.zeros(3)
        self._mask = np.zeros((3, 3), dtype=bool)
        self._sat = np.zeros(3, dtype=bool)

    @property
    def virtual_force_n(self) -> np.ndarray:
        """The last virtual force f (copy)."""
        return self._f.copy()

    def reset(
        self,
        position_m: np.ndarray,
        velocity_mps: np.ndarray,
        desired_position_m: np.ndarray,
        f_offset_n: np.ndarray,
    ) -> None:
        """Start bumplessly from the current state (e.g. when leaving the position controller).

        Weights return to their initial values, the error history is cleared, and the PID part
        is chosen so that f = D xd + S (x - x_d), i.e. xdd = 0 at this state: the commanded
        velocity continues where the previous controller left it.
        """
        self._w[:] = self._w0
        self._xd[:] = velocity_mps
        np.subtract(position_m, desired_position_m, out=self._spring)
        np.multiply(self._s, self._spring, out=self._f)
        np.multiply(self._d, self._xd, out=self._tmp)
        self._f += self._tmp
        np.subtract(self._f, f_offset_n, out=self._p)
        self._e1[:] = 0.0
        self._e2[:] = 0.0
        self._fresh = True

    def step(
        self,
        error_px: np.ndarray,
        f_offset_n: np.ndarray,
        desired_output_n: np.ndarray,
        position_m: np.ndarray,
        desired_position_m: np.ndarray,
        dt_s: float,
    ) -> AvfOutput:
        """One control step: eq. 4, eq. 3, eq. 5, eq. 6 in that order (see module doc).

        Raises ValueError (before touching any state) if an input is not finite: the caller
        must not feed an invalid tactile error; the safety supervisor owns that case.
        """
        # One finiteness test for all inputs (inf - inf is nan, so a sum catches every case).
        total = (
            sum(error_px.tolist())
            + sum(f_offset_n.tolist())
            + sum(desired_output_n.tolist())
            + sum(position_m.tolist())
            + sum(desired_position_m.tolist())
            + dt_s
        )
        if not math.isfinite(total):
            raise ValueError("AVF step: non-finite input")
        s = self.settings
        dt = min(max(dt_s, s.dt_min_s), s.dt_max_s)
        e, e1, e2, z = error_px, self._e1, self._e2, self._z
        if self._fresh:  # no history yet: e(n-1) = e(n-2) = e(n), so z1 = z3 = 0
            e1[:] = e
            e2[:] = e
            self._fresh = False
        # z1 = e(n) - e(n-1), z2 = e(n), z3 = e(n) - 2 e(n-1) + e(n-2)
        np.subtract(e, e1, out=z[0])
        z[1] = e
        np.subtract(z[0], e1, out=z[2])
        z[2] += e2
        # eq. 4: w_i(n) = w_i(n-1) + v_i ⊙ (u(n) - f(n-1)) ⊙ f(n-1) ⊙ z_i(n), then our bounds
        f = self._f
        np.subtract(desired_output_n, f, out=self._g)
        self._g *= f
        w_new = self._w_new
        np.multiply(self._v, z, out=w_new)
        w_new *= self._g
        w_new += self._w
        np.minimum(w_new, self._w_hi, out=self._w)
        np.maximum(self._w, self._w_lo, out=self._w)
        np.not_equal(w_new, self._w, out=self._mask)
        weights_clamped = bool(self._mask.any())
        # eq. 3 (on the PID part): p(n) = p(n-1) + K ⊙ Σ_i w_i(n) ⊙ z_i(n)
        np.multiply(self._w, z, out=w_new)
        np.add(w_new[0], w_new[1], out=self._tmp)
        self._tmp += w_new[2]
        self._tmp *= self._k
        self._p += self._tmp
        # eq. 2: f(n) = f_o(n) + p(n), bounded; anti-windup keeps p consistent with the bound
        np.add(f_offset_n, self._p, out=self._tmp)
        np.minimum(self._tmp, self._f_max, out=f)
        np.maximum(f, self._f_min, out=f)
        force_saturated = bool(np.not_equal(f, self._tmp, out=self._sat).any())
        if force_saturated:
            np.subtract(f, f_offset_n, out=self._p)
        # eq. 5: xdd(n) = M^-1 (f(n) - D xd(n) - S (x(n) - x_d))
        spring = self._spring
        np.subtract(position_m, desired_position_m, out=spring)
        spring *= self._s
        xdd = self._xdd
        np.multiply(self._d, self._xd, out=xdd)
        xdd += spring
        np.subtract(f, xdd, out=xdd)
        xdd /= self._m
        # Residuals (before xd advances, so they use xd(n) as written in Algorithm 1).
        np.multiply(self._m, xdd, out=self._tmp)
        np.multiply(self._d, self._xd, out=self._tmp2)
        self._tmp += self._tmp2
        self._tmp += spring
        self._tmp -= f
        paper_residual = math.hypot(*self._tmp.tolist())
        np.subtract(f, spring, out=self._tmp)
        residual = math.hypot(*self._tmp.tolist())
        # eq. 6: xd(n+1) = xd(n) + xdd(n) Δt
        np.multiply(xdd, dt, out=self._tmp)
        self._xd += self._tmp
        # Shift the error history.
        e2[:] = e1
        e1[:] = e
        return AvfOutput(
            virtual_force_n=f.copy(),
            acceleration_mps2=xdd.copy(),
            velocity_mps=self._xd.copy(),
            residual=residual,
            paper_residual=paper_residual,
            weights=self._w.copy(),
            weights_clamped=weights_clamped,
            weights_at_bound=self._mask.copy(),
            force_saturated=force_saturated,
            dt_s=dt,
        )

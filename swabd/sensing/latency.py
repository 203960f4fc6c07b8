"""The tactile offset now, from the last frame and the arm's motion since it was exposed.

A frame shows the film ``[tactile] camera_latency_s`` (35-50 ms with a UVC camera) before it
reaches the cycle, and the cycle uses it for up to another frame period. Extrapolating the
blob's own filtered rate over that horizon (the constant-velocity Kalman filter) amplifies its
noise and runs on through every change the controller makes: with a 40 ms camera it read
0.34 N for a true 0.22 N at a fast onset, lifted the swab off with a soft-limit back-off, and
went on predicting a force of 0.29 N for a contact that had ended (docs/simulator.md, "Camera
timing").

The arm is measured fresh (~10 ms) and the cause of nearly every change: in contact the
tactile offset t follows the tool's own displacement, Δt = -G Δp_tool (the film and the tissue
in series; G per tool axis, `[tactile] predictor_px_per_mm`, fitted from closed-loop samplings:
1.0 px/mm laterally, R² 0.85, 1.2 px/mm axially, R² 0.57 across the tissue's stiffness). So the
state at the frame's exposure is carried forward by the arm's displacement since then: a Smith
predictor around the AVF, whose model is that gain. Two rules keep a wrong gain harmless:

- an axis out of contact (|t| below ``predictor_contact_px``) is not predicted: a free tip's
  offset does not follow the arm, and the AVF must not push against a contact it invented;
- a prediction never crosses zero: a contact can end, it cannot pull.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from swabd.core.hal import ArmState
from swabd.core.transforms import rotvec_to_matrix

#: arm samples kept: 64 cycles (0.5 s at 125 Hz), far more than the latency plus a frame gap
HISTORY = 64


class ArmMotionPredictor:
    """A fixed ring of the arm's measured TCP positions and the prediction they give."""

    def __init__(self, gain_px_per_mm: tuple[float, float, float], contact_px: float) -> None:
        self._gain_px_per_m = np.array(gain_px_per_mm, dtype=float) * 1e3
        self._contact_px = contact_px
        self._times = np.full(HISTORY, -math.inf)
        self._positions = np.zeros((HISTORY, 3))
        self._next = 0
        self._count = 0
        self._rotation = np.eye(3)  # the newest tool orientation (world from tool)

    def forget(self) -> None:
        """No history (a new task, or a link that broke)."""
        self._times.fill(-math.inf)
        self._count = 0

    def observe(self, arm: ArmState | None) -> None:
        """This cycle's arm sample (a repeated or older stamp, or a non-finite one, is ignored)."""
        if arm is None or not math.isfinite(arm.capture_time_s):
            return
        if self._count and arm.capture_time_s <= self._times[(self._next - 1) % HISTORY]:
            return
        if not (np.isfinite(arm.position_m).all() and np.isfinite(arm.rotvec_rad).all()):
            return
        self._times[self._next] = arm.capture_time_s
        self._positions[self._next] = arm.position_m
        self._next = (self._next + 1) % HISTORY
        self._count = min(self._count + 1, HISTORY)
        self._rotation = rotvec_to_matrix(arm.rotvec_rad)

    def displacement_tool_m(
        self, since_s: float, until_s: float = math.inf
    ) -> NDArray[np.float64] | None:
        """The TCP's displacement from ``since_s`` to ``until_s`` (its newest sample when
        later), in the newest tool frame (m); None without samples spanning ``since_s``."""
        if self._count < 2 or not (math.isfinite(since_s) and since_s <= until_s):
            return None
        oldest = (self._next - self._count) % HISTORY
        if not self._times[oldest] <= since_s:
            return None  # older than the history: no prediction rather than a guess
        result: NDArray[np.float64] = self._rotation.T @ (
            self._position_at(until_s) - self._position_at(since_s)
        )
        return result

    def _position_at(self, time_s: float) -> NDArray[np.float64]:
        """The TCP position at ``time_s`` (within the history), linearly interpolated."""
        k = (self._next - 1) % HISTORY
        if time_s >= self._times[k]:
            newest: NDArray[np.float64] = self._positions[k]
            return newest
        # walk back to the two samples around it (a short walk: ~50 ms back)
        while self._times[(k - 1) % HISTORY] > time_s:
            k = (k - 1) % HISTORY
        before = (k - 1) % HISTORY
        t0, t1 = self._times[before], self._times[k]
        w = (time_s - t0) / (t1 - t0)
        result: NDArray[np.float64] = self._positions[before] * (1.0 - w) + self._positions[k] * w
        return result

    def predict(
        self, tactile_px: NDArray[np.float64], since_s: float, until_s: float = math.inf
    ) -> NDArray[np.float64]:
        """t carried forward from ``since_s`` (a frame's exposure) to ``until_s`` (default:
        the newest arm sample) by the arm's motion."""
        moved = self.displacement_tool_m(since_s, until_s)
        if moved is None:
            return tactile_px
        out = tactile_px.copy()
        for i in range(3):
            t = float(tactile_px[i])
            if not abs(t) >= self._contact_px:
                continue  # out of contact on this axis (or NaN): as measured
            p = t - float(self._gain_px_per_m[i] * moved[i])
            out[i] = p if p * t > 0.0 else 0.0  # never across zero: a contact cannot pull
        return out

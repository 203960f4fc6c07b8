"""The arm's and the pumps' true dynamics, and the arm commands as the arm model's inputs.

:class:`ArmModel` and :class:`PumpModel` are stepped by the world in its physics substeps
(``hal_sim.world``), and in real time by the simulated arm driver (``hal_sim.sim_arm``), the
Piper emulator and the pump MCU emulator; they know no world and no clock of their own: the
caller steps them to a time. :class:`ArmCommands` turns the ``swabd.core.hal.Arm`` commands
into :class:`ArmModel` queue entries, for every arm built on the model.

Limits: the arm is Cartesian (no joints, no singularities); a commanded pose is followed by a
P-law on position (lag ~ 1/gain) and a first-order law on orientation; the pumps' firmware
ceiling clamps the setpoints (the serial protocol and heartbeat timeout are emulated elsewhere).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Literal, cast

import numpy as np
from numpy.typing import NDArray

from swabd.core.transforms import matrix_to_rotvec, rotvec_to_matrix

from .settings import ArmSettings, PumpSettings

Vector3 = tuple[float, float, float]
#: A pose command's payload: the TCP position and the world <- tool rotation matrix.
PoseTarget = tuple[Vector3, NDArray[np.float64]]
ArmCommandKind = Literal["enable", "stop", "velocity", "pose", "estop_descent", "power_cut"]
#: None for enable and stop, a velocity for "velocity", a PoseTarget for "pose".
ArmPayload = Vector3 | PoseTarget | None


class ArmModel:
    """The arm's true TCP motion. Plain floats in the hot path."""

    def __init__(self, settings: ArmSettings) -> None:
        s = settings
        self.s = s
        self.position = list(s.home_position_m)
        self.velocity = [0.0, 0.0, 0.0]
        self.rotation = rotvec_to_matrix(np.array(s.home_rotvec_rad))
        self.rotvec = matrix_to_rotvec(self.rotation)
        self.orientation_version = 0  # bumped whenever the orientation changes
        self.enabled = False
        self._lo = s.workspace_min_m
        self._hi = s.workspace_max_m
        self._queue: deque[tuple[float, ArmCommandKind, ArmPayload]] = deque()
        self._mode = "hold"
        self._v_cmd: Vector3 = (0.0, 0.0, 0.0)
        self._v_cmd_time = -math.inf
        self._p_target: Vector3 = s.home_position_m
        self._r_target: NDArray[np.float64] | None = None
        # (target bytes, orientation_version) of the last target found reached: the same
        # target again, with the orientation unchanged since, is reached (the check would find
        # the very same error), so a pose stream holding its orientation costs no solve
        self._reached: tuple[bytes, int] | None = None
        self.workspace_clamped = False
        # TCP limits: [sim.arm]'s until a controller sets its own (set_limits)
        self._vmax = s.max_speed_mps
        self._amax = s.max_accel_mps2
        self._brake = False
        # the emulated Piper without holding torque (never in the stepped simulation):
        # "" holds, "estop_descent" sinks slowly, "power_cut" falls (disabled)
        self._sag = ""
        self._alpha_dt, self._alpha = math.nan, 0.0  # 1 - exp(-dt / tau) of the last dt

    def queue(self, apply_time_s: float, kind: ArmCommandKind, payload: ArmPayload) -> None:
        self._queue.append((apply_time_s, kind, payload))

    def set_limits(self, max_speed_mps: float, max_accel_mps2: float) -> None:
        """The controller's own TCP limits (the Piper's, scaled by its speed percentage); a pose
        target is then followed as a rate-limited follower that brakes to stop at the target
        (speed at most sqrt(2 a |error|))."""
        self._vmax = max_speed_mps
        self._amax = max_accel_mps2
        self._brake = True

    def _apply(self, kind: ArmCommandKind, payload: ArmPayload, time_s: float) -> None:
        if kind == "enable":
            self.enabled = True
            self._mode = "hold"
            if self._sag == "power_cut":  # powered again: holds (an e-stop descent goes on)
                self._sag = ""
                self.velocity = [0.0, 0.0, 0.0]
        elif kind in ("estop_descent", "power_cut"):
            self._sag = kind
            self._mode = "hold"
            self._r_target = None
            self.velocity = [0.0, 0.0, 0.0]
            if kind == "power_cut":
                self.enabled = False
        elif kind == "stop":
            self._mode = "hold"
        elif kind == "velocity":
            self._mode = "velocity"
            self._v_cmd = cast(Vector3, payload)  # ArmPayload: "velocity" carries a Vector3
            self._v_cmd_time = time_s
        elif kind == "pose":
            position, rotation = cast(PoseTarget, payload)  # ArmPayload: "pose" carries one
            self._mode = "pose"
            self._p_target = position
            reached = self._reached
            same = (
                reached is not None
                and reached[1] == self.orientation_version
                and reached[0] == rotation.tobytes()
            )
            self._r_target = None if same else rotation

    def step(self, t1: float, dt: float) -> None:
        q = self._queue
        while q and q[0][0] <= t1:
            apply_time, kind, payload = q.popleft()
            self._apply(kind, payload, apply_time)
        v = self.velocity
        if self._sag:
            self._step_sag(dt)
            return
        if not self.enabled:
            v[0] = v[1] = v[2] = 0.0
            return
        s = self.s
        vmax = self._vmax
        p = self.position
        if self._mode == "velocity" and t1 - self._v_cmd_time <= s.command_timeout_s:
            tx, ty, tz = self._v_cmd
        elif self._mode == "pose":
            g = s.pose_gain_per_s
            pt = self._p_target
            tx, ty, tz = g * (pt[0] - p[0]), g * (pt[1] - p[1]), g * (pt[2] - p[2])
            if self._brake:  # never faster than it can stop at the target: v^2 = 2 a |e|
                error_m = math.sqrt(tx * tx + ty * ty + tz * tz) / g
                vmax = min(vmax, math.sqrt(2.0 * self._amax * error_m))
        else:
            tx = ty = tz = 0.0
        n = math.sqrt(tx * tx + ty * ty + tz * tz)
        if n > vmax:
            f = vmax / n
            tx, ty, tz = tx * f, ty * f, tz * f
        if dt != self._alpha_dt:  # the substep is nearly always the same: computed once
            self._alpha_dt, self._alpha = dt, 1.0 - math.exp(-dt / s.velocity_time_constant_s)
        alpha = self._alpha
        dx, dy, dz = alpha * (tx - v[0]), alpha * (ty - v[1]), alpha * (tz - v[2])
        dn = math.sqrt(dx * dx + dy * dy + dz * dz)
        amax = self._amax * dt
        if dn > amax:
            f = amax / dn
            dx, dy, dz = dx * f, dy * f, dz * f
        v[0] += dx
        v[1] += dy
        v[2] += dz
        clamped = False
        lo, hi = self._lo, self._hi
        for i in range(3):
            x = p[i] + v[i] * dt
            if x < lo[i]:
                x, clamped = lo[i], True
                v[i] = max(v[i], 0.0)
            elif x > hi[i]:
                x, clamped = hi[i], True
                v[i] = min(v[i], 0.0)
            p[i] = x
        self.workspace_clamped = clamped
        if self._r_target is not None:
            self._step_orientation(self._r_target, dt)

    def _step_sag(self, dt: float) -> None:
        """Straight down in z ([sim.arm]'s e-stop descent or power-cut fall), to the floor."""
        s, v, p = self.s, self.velocity, self.position
        v[0] = v[1] = 0.0
        if self._sag == "estop_descent":
            v[2] = -s.estop_descent_speed_mps
        else:
            v[2] = max(v[2] - s.power_cut_accel_mps2 * dt, -s.power_cut_max_speed_mps)
        p[2] += v[2] * dt
        if p[2] <= self._lo[2]:
            p[2] = self._lo[2]
            v[2] = 0.0

    def _step_orientation(self, target: NDArray[np.float64], dt: float) -> None:
        s = self.s
        err = matrix_to_rotvec(target @ self.rotation.T)
        angle = float(np.linalg.norm(err))
        if angle < 1e-9:
            self._r_target = None
            self._reached = (target.tobytes(), self.orientation_version)
            return
        step = min(
            angle * (1.0 - math.exp(-dt / s.orientation_time_constant_s)),
            s.max_angular_speed_radps * dt,
        )
        self.rotation = rotvec_to_matrix(err * (step / angle)) @ self.rotation
        self.rotvec = matrix_to_rotvec(self.rotation)
        self.orientation_version += 1


class PumpModel:
    """Two first-order pressure circuits; the firmware clamps setpoints to its ceilings."""

    def __init__(self, settings: PumpSettings) -> None:
        self.s = settings
        self.gripper_kpa = 0.0
        self.sensor_kpa = 0.0
        self.gripper_setpoint_kpa = 0.0
        self.sensor_setpoint_kpa = 0.0
        self._queue: deque[tuple[float, float, float]] = deque()
        self._alpha_dt, self._alphas = math.nan, (0.0, 0.0)  # the factors of the last dt

    def queue(self, apply_time_s: float, gripper_kpa: float, sensor_kpa: float) -> None:
        self._queue.append((apply_time_s, gripper_kpa, sensor_kpa))

    def step(self, t1: float, dt: float) -> None:
        s = self.s
        q = self._queue
        while q and q[0][0] <= t1:
            _, g, v = q.popleft()
            # Firmware: never above its ceiling, never positive vacuum, never deeper than limit.
            self.gripper_setpoint_kpa = min(max(g, 0.0), s.gripper_ceiling_kpa)
            self.sensor_setpoint_kpa = max(min(v, 0.0), s.sensor_vacuum_limit_kpa)
        if dt != self._alpha_dt:  # the substep is nearly always the same: computed once
            self._alpha_dt = dt
            self._alphas = (
                1.0 - math.exp(-dt / s.gripper_time_constant_s),
                1.0 - math.exp(-dt / s.sensor_time_constant_s),
            )
        a_grip, a_sensor = self._alphas
        self.gripper_kpa += (self.gripper_setpoint_kpa - self.gripper_kpa) * a_grip
        self.sensor_kpa += (self.sensor_setpoint_kpa - self.sensor_kpa) * a_sensor


class ArmCommands:
    """The Arm commands as ``ArmModel`` queue entries; a subclass's ``_queue(kind, payload)``
    decides when each applies (its transport delay) and refuses them unless ACTIVE."""

    _queue: Callable[[ArmCommandKind, ArmPayload], None]
    #: the last pose command's rotation vector (bytes) and its matrix: a pose stream mostly
    #: holds its orientation, and the matrix is a pure function of the vector (read-only)
    _pose_rotation: tuple[bytes, NDArray[np.float64]] = (b"", np.eye(3))

    def enable(self) -> None:
        self._queue("enable", None)

    def stop(self) -> None:
        self._queue("stop", None)

    def reset_emergency_stop(self) -> None:
        """The model has no emergency stop to clear: it holds where it is."""
        self._queue("stop", None)

    def command_velocity(self, velocity_mps: np.ndarray) -> None:
        v = velocity_mps
        self._queue("velocity", (float(v[0]), float(v[1]), float(v[2])))

    def command_pose(self, position_m: np.ndarray, rotvec_rad: np.ndarray) -> None:
        p = position_m
        target = (float(p[0]), float(p[1]), float(p[2]))
        rotvec = np.array(rotvec_rad, dtype=float)
        key = rotvec.tobytes()
        if key != self._pose_rotation[0]:
            self._pose_rotation = (key, rotvec_to_matrix(rotvec))
        self._queue("pose", (target, self._pose_rotation[1]))

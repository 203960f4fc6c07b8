"""The AgileX Piper's controller as the simulator models it, and a CAN bus on a stepped clock.

:class:`PiperController` is what the arm does with the frames it receives and what it sends
back, with no thread and no clock of its own: the Piper emulator of ``swabd sim-serve``
(``hal_sim.piper_emulator``, real time, python-can) and the stepped simulation (``swabd sim``,
:class:`SteppedPiper`, simulated time) both drive one. It takes the control frames (0x150
emergency stop / resume, 0x151 modes and speed percentage, 0x152-0x154 end-pose target, 0x471
motor enable), hands what they ask to an :class:`~hal_sim.dynamics.ArmModel` after
``[sim.arm] controller_delay_s``, sets the model's TCP limits to ``tcp_limits`` (the arm's at
100 %: [arm] tcp_max_speed_mps, tcp_max_accel_mps2) times 0x151's speed percentage, and packs
the feedback swabd reads: end-pose 0x2A2-0x2A4 per feedback tick (the frames' own
quantisation: 0.001 mm, 0.001 deg), arm status 0x2A1 and low-speed driver info 0x261-0x266
every ``status_interval_feedbacks`` ticks.

:class:`SteppedPiper` puts the controller on a simulated CAN bus (:class:`SteppedCanBus`:
frames serialised one after another at the bus's bit rate, each its worst-case stuffed length,
arbitrated by identifier as CAN does) behind a USB-CAN adapter latency each way
(``adapter_latency_s``). Its host side (:attr:`SteppedPiper.host`) is a python-can bus, so the
daemon's own driver (``drivers.piper.PiperArm``, stepped mode) sends and parses the very frames
it sends to and reads from the real arm. The world steps it in its physics substeps
(``SimWorld.attach_piper``): the frames due reach the controller before each substep, and each
feedback tick's sample (the model's pose at the tick) goes out as frames after it.

Limits: the controller is the Cartesian ``ArmModel`` (no joints, no inverse kinematics, no
singularities); a target is applied at the first physics substep at or after it is due, so
within ``[sim] physics_dt_s`` of its exact instant; the bus carries only the frames modelled
here (the real arm sends ~3000 frames/s, the SDK's Q&A; these ~740 use ~10 % of the bus);
error frames and retransmissions are not modelled.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import can
import numpy as np
from numpy.typing import NDArray

from protocols import piper as pp

from .dynamics import ArmModel
from .settings import ArmSettings

#: MOVE modes in which the arm follows end-pose targets
_POSE_MODES = (pp.MOVE_P, pp.MOVE_L, pp.MOVE_CPV)


def frame_time_s(dlc: int, bitrate_bps: float) -> float:
    """A standard (11-bit) data frame's time on the bus at its worst-case bit stuffing.

    34 + 8 dlc bits are stuffed (start of frame to CRC), at worst one stuff bit per 4 after the
    first; 13 are not (CRC delimiter, ACK slot and delimiter, 7 end-of-frame, 3 interframe
    space): 135 bits for 8 data bytes (Davis et al., "Controller Area Network (CAN)
    schedulability analysis: refuted, revisited and revised", Real-Time Systems 35, 2007, eq. 1).
    """
    stuffed = 34 + 8 * dlc
    return (stuffed + 13 + (stuffed - 1) // 4) / bitrate_bps


class PiperController:
    """The Piper's controller: control frames in, ``ArmModel`` commands and feedback frames out.

    ``receive(msg, time_s)`` takes one frame as it arrives (``time_s`` on the model's clock);
    ``feedback_frames(position)`` packs one feedback tick's frames. What the arm accepts (as the
    real one): an end-pose target only when 0x152, 0x153, 0x154 arrived in that order, the motors
    are enabled, the last 0x151 chose CAN control with MOVE P, L or CPV, and no emergency stop is
    latched. The emergency stop (0x150 = 0x01) latches and is a damped descent; its reset (0x150
    = 0x02, the SDK's ``ResetPiper``) and a disable (0x471 flag 0x01) cut the motors' power.
    ``enables_to_ignore`` (tests) makes it miss that many 0x471 enables."""

    def __init__(
        self, settings: ArmSettings, model: ArmModel, tcp_limits: tuple[float, float]
    ) -> None:
        """``tcp_limits``: the arm's TCP speed (m/s) and acceleration (m/s^2) at 100 %."""
        self.s = settings
        self.model = model
        self._tcp_speed_mps, self._tcp_accel_mps2 = tcp_limits
        self._delay_s = settings.controller_delay_s
        self._status_every = settings.status_interval_feedbacks
        self.ctrl_mode = pp.CTRL_MODE_STANDBY
        self.move_mode = pp.MOVE_P
        self.speed_percent = -1  # none received yet: the model's own limits
        self.motors_enabled = False
        self.estop = False
        self.enables_to_ignore = 0
        self._pose_parts: list[tuple[float, float]] = []
        self._target_position: tuple[float, float, float] | None = None
        # the last target's angles and their matrix (a stream mostly holds its orientation)
        self._rotation: tuple[tuple[float, float, float], NDArray[np.float64]] = (
            (math.nan, math.nan, math.nan),
            np.eye(3),
        )
        self._euler: tuple[int, tuple[float, float, float]] = (-1, (0.0, 0.0, 0.0))
        self._tick = 0
        self.counts = {"received": 0, "rejected": 0, "bad": 0}

    # --- frames in --------------------------------------------------------------------
    def receive(self, msg: can.Message, time_s: float) -> None:
        """One frame from the host, arrived at ``time_s``; what it asks applies after the
        controller's delay."""
        if msg.is_error_frame or msg.is_extended_id:
            return
        self.counts["received"] += 1
        fid = msg.arbitration_id
        apply_s = time_s + self._delay_s
        try:
            if fid in pp.END_POSE_CTRL_IDS:
                self._on_pose_part(msg, apply_s)
            elif fid == pp.ID_MOTION_CTRL_2:
                m = pp.unpack_motion_ctrl_2(msg)
                self.ctrl_mode, self.move_mode = m.ctrl_mode, m.move_mode
                if m.speed_percent != self.speed_percent:
                    self.speed_percent = m.speed_percent
                    scale = max(m.speed_percent, 1) / 100.0  # 0 % would never arrive
                    self.model.set_limits(self._tcp_speed_mps * scale, self._tcp_accel_mps2 * scale)
            elif fid == pp.ID_MOTOR_ENABLE:
                motor, enable = pp.unpack_motor_enable(msg)
                if motor in (pp.MOTOR_ALL, 0xFF):
                    if enable and self.enables_to_ignore > 0:
                        self.enables_to_ignore -= 1
                    else:
                        self._set_enabled(enable, apply_s)
            elif fid == pp.ID_MOTION_CTRL_1:
                e = pp.unpack_motion_ctrl_1(msg)
                if e == pp.EMERGENCY_STOP:  # the arm's quick stop: a slow damped descent
                    self.estop = True
                    self._target_position = None
                    self.model.queue(apply_s, "estop_descent", None)
                elif e == pp.EMERGENCY_RESUME:  # ResetPiper: power cut, the arm falls
                    self.estop = False
                    self._target_position = None
                    self.motors_enabled = False
                    self.model.queue(apply_s, "power_cut", None)
        except pp.FrameError:
            self.counts["bad"] += 1

    def _set_enabled(self, enable: bool, apply_s: float) -> None:
        self._target_position = None
        self.motors_enabled = enable
        self.model.queue(apply_s, "enable" if enable else "power_cut", None)

    def _on_pose_part(self, msg: can.Message, apply_s: float) -> None:
        index, a, b = pp.unpack_end_pose_part(msg, pp.END_POSE_CTRL_IDS)
        parts = self._pose_parts
        if index == 0:
            parts[:] = [(a, b)]
            return
        if index != len(parts):  # out of order: the partial target is dropped
            parts.clear()
            self.counts["rejected"] += 1
            return
        parts.append((a, b))
        if index < 2:
            return
        (x, y), (z, rx), (ry, rz) = parts
        parts.clear()
        accepted = (
            self.motors_enabled
            and not self.estop
            and self.ctrl_mode == pp.CTRL_MODE_CAN
            and self.move_mode in _POSE_MODES
        )
        if not accepted:
            self.counts["rejected"] += 1
            return
        angles = (rx, ry, rz)
        if angles != self._rotation[0]:
            self._rotation = (angles, np.array(pp.euler_to_matrix(rx, ry, rz)))
        self._target_position = (x, y, z)
        self.model.queue(apply_s, "pose", ((x, y, z), self._rotation[1]))

    # --- frames out -------------------------------------------------------------------
    def feedback_frames(self, position_m: tuple[float, float, float]) -> list[can.Message]:
        """One feedback tick: the measured pose (``position_m``: the TCP at the tick, with any
        sensor noise; the orientation is the model's) and, every ``status_interval_feedbacks``
        ticks, the arm status and the six drivers' low-speed info."""
        m = self.model
        if self._euler[0] != m.orientation_version:
            self._euler = (m.orientation_version, pp.matrix_to_euler(m.rotation))
        rx, ry, rz = self._euler[1]
        x, y, z = position_m
        frames = list(pp.pack_end_pose_feedback(pp.EndPose(x, y, z, rx, ry, rz)))
        tick, self._tick = self._tick, self._tick + 1
        if tick % self._status_every == 0:
            status = pp.ARM_STATUS_EMERGENCY_STOP if self.estop else pp.ARM_STATUS_NORMAL
            target = self._target_position
            reached = target is None or math.dist(target, m.position) < 1e-3
            frames.append(
                pp.pack_arm_status(
                    pp.ArmStatus(
                        ctrl_mode=self.ctrl_mode,
                        arm_status=status,
                        mode_feed=self.move_mode,
                        teach_status=0,
                        motion_status=pp.MOTION_REACHED if reached else pp.MOTION_NOT_REACHED,
                        trajectory_num=0,
                        err_code=0,
                    )
                )
            )
            foc = pp.FOC_DRIVER_ENABLED_BIT if m.enabled else 0
            for joint in range(1, 7):
                frames.append(
                    pp.pack_driver_low_speed(pp.DriverLowSpeed(joint, 240, 35, 30, foc, 200))
                )
        return frames


# --- a CAN bus on a stepped clock -----------------------------------------------------------
#: the two nodes on the bus, and who receives what each sends
_RECEIVER = {"host": "arm", "arm": "host"}


class SteppedCanBus:
    """One CAN bus between two nodes ("host", "arm") on a simulated clock.

    ``submit(msg, ready_s, sender)`` queues a frame in its sender's transmit queue, ready for
    the bus at ``ready_s`` (non-decreasing per sender: a node sends its frames in order, as a
    socketcan FIFO queue and the Piper's controller do). ``advance(known_s)`` puts on the bus
    every frame whose transmission starts by ``known_s``: when the bus goes idle, of the two
    nodes' next frames that are ready the lower identifier wins (CAN's arbitration), and a
    frame occupies the bus for :func:`frame_time_s`; it is delivered to the other node's inbox
    at its end. ``known_s`` must be a time by which every frame ready at or before it has been
    submitted (the stepped world's current time): the schedule is then exact whatever the
    calls' pattern.
    """

    def __init__(self, bitrate_bps: float) -> None:
        self._frame_s = [frame_time_s(dlc, bitrate_bps) for dlc in range(9)]
        self._queues: dict[str, deque[tuple[float, can.Message]]] = {
            "host": deque(),
            "arm": deque(),
        }
        self._free_s = -math.inf  # the end of the last transmission
        self.inbox: dict[str, deque[tuple[float, can.Message]]] = {"host": deque(), "arm": deque()}
        self.busy_s = 0.0  # total transmission time (bus load)

    def sending(self, sender: str) -> bool:
        """Whether ``sender`` has frames not yet on the bus."""
        return bool(self._queues[sender])

    def submit(self, msg: can.Message, ready_s: float, sender: str) -> None:
        self._queues[sender].append((ready_s, msg))

    def advance(self, known_s: float) -> None:
        host, arm = self._queues["host"], self._queues["arm"]
        while host or arm:
            h = host[0][0] if host else math.inf
            a = arm[0][0] if arm else math.inf
            start = max(self._free_s, min(h, a))
            if start > known_s:
                return
            if h <= start and (a > start or host[0][1].arbitration_id <= arm[0][1].arbitration_id):
                queue, to = host, "arm"
            else:
                queue, to = arm, "host"
            msg = queue.popleft()[1]
            end = start + self._frame_s[min(msg.dlc, 8)]
            self._free_s = end
            self.busy_s += end - start
            self.inbox[to].append((end, msg))


class SteppedHostBus(can.BusABC):
    """The host's side of a :class:`SteppedPiper`: what the daemon's driver sends and reads.

    ``send`` hands the frame to the adapter (on the bus ``adapter_latency_s`` later, never
    overtaking a frame sent before it); ``recv`` returns the next frame the adapter has delivered
    by now (its ``timestamp``: when it reached the host), or None: it never waits."""

    def __init__(self, link: SteppedPiper) -> None:
        self._link = link
        super().__init__(channel="stepped-piper")
        self._is_shutdown = True  # nothing to release (python-can warns about an open bus)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._link.host_send(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self._link.host_receive(), True

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self._link.host_receive()  # no filters: the arm sends only what the host reads


class SteppedPiper:
    """The Piper (controller + model) behind a simulated adapter and bus, on ``clock``.

    The world calls :meth:`before_step` before each physics substep and :meth:`feedback` at
    each feedback tick; the host uses :attr:`host` (a python-can bus). ``extra_delay_s``: fault
    injection, a host-to-arm transport lag spike (never reordering frames)."""

    def __init__(
        self,
        settings: ArmSettings,
        model: ArmModel,
        bitrate_bps: float,
        clock: Callable[[], float],
        tcp_limits: tuple[float, float],
    ) -> None:
        self.s = settings
        self.controller = PiperController(settings, model, tcp_limits)
        self.bus = SteppedCanBus(bitrate_bps)
        self._clock = clock
        self._adapter_s = settings.adapter_latency_s
        self._feedback_s = settings.feedback_latency_s
        self._last_ready_s = -math.inf
        self.extra_delay_s = 0.0
        self.host = SteppedHostBus(self)

    # --- the world's side --------------------------------------------------------------
    def before_step(self, now_s: float) -> None:
        """Hand the controller every frame that has reached it by ``now_s``'s schedule."""
        bus = self.bus
        inbox = bus.inbox["arm"]
        if not inbox and not bus.sending("host"):
            return  # nothing on its way to the arm (most substeps)
        bus.advance(now_s)
        receive = self.controller.receive
        while inbox:
            end_s, msg = inbox.popleft()
            receive(msg, end_s)

    def feedback(self, sample_s: float, position_m: tuple[float, float, float]) -> None:
        """One feedback tick sampled at ``sample_s``: its frames leave the controller after
        ``feedback_latency_s``, back to back."""
        ready_s = sample_s + self._feedback_s
        for frame in self.controller.feedback_frames(position_m):
            self.bus.submit(frame, ready_s, "arm")

    # --- the host's side ---------------------------------------------------------------
    def host_send(self, msg: can.Message) -> None:
        ready_s = max(self._clock() + self._adapter_s + self.extra_delay_s, self._last_ready_s)
        self._last_ready_s = ready_s
        self.bus.submit(msg, ready_s, "host")

    def host_receive(self) -> can.Message | None:
        now_s = self._clock()
        bus = self.bus
        inbox = bus.inbox["host"]
        if not inbox or inbox[0][0] + self._adapter_s > now_s:
            bus.advance(now_s)  # once per poll: it schedules everything due by now
            if not inbox or inbox[0][0] + self._adapter_s > now_s:
                return None
        end_s, msg = inbox.popleft()
        msg.timestamp = end_s + self._adapter_s
        return msg

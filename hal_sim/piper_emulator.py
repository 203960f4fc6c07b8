"""The AgileX Piper emulated on a python-can bus, driving the simulator's ``ArmModel``.

``PiperEmulator(arm_settings, bus)`` runs one thread in real time (monotonic clock). It reads
the control frames the host sends (0x150 emergency stop / resume, 0x151 modes, 0x152-0x154
end-pose target, 0x471 motor enable), steps an :class:`~hal_sim.dynamics.ArmModel` in
``[sim] physics_dt_s`` substeps, and sends the subset of the arm's feedback swabd reads:
end-pose feedback 0x2A2-0x2A4 at ``feedback_rate_hz`` of [sim.arm] (three frames back to back
from one sample), arm status 0x2A1 and low-speed driver info 0x261-0x266 (whose bit 6 says
"driver enabled") every ``status_interval_feedbacks`` feedback periods: about 740 frames/s at
the shipped 200 Hz / 10. The frame layouts are protocols/piper.py.

What the arm does with the frames and what it sends back is
:class:`~hal_sim.piper_controller.PiperController`, the very controller the stepped simulation
drives (its acceptance rules, its ``controller_delay_s``, its TCP limits scaled by 0x151's speed
percentage, the frames' quantisation). What it does NOT send or model (the real arm does; the
SDK's Q&A gives about 3040 frames/s for one arm): joint feedback 0x2A5-0x2A7, the high-speed
driver frames 0x251-0x256, gripper feedback, answers to firmware / parameter queries, and the
arm's real rates; its motion is the Cartesian ArmModel (no joints, no inverse kinematics, no
singularities or joint limits). Emergency stop (0x150 = 0x01) latches (status 0x01) and is, as
on the arm, a damped stop: the TCP sinks slowly (``estop_descent_speed_mps``) until the reset.
The reset (0x150 = 0x02, the SDK's ``ResetPiper``) cuts power: the drivers report disabled and
the TCP falls (``power_cut_accel_mps2`` up to ``power_cut_max_speed_mps``, down to the workspace
floor; config.toml gives the reasoning). Disable (0x471 flag 0x01) cuts motor power the same
way. Limits: the fall is a straight drop of the TCP (a real arm folds about its joints); the
transport delay is the real bus's (or the pty's), so neither [sim.arm] command_delay_s nor
adapter_latency_s is added. ``enables_to_ignore`` (tests) makes it miss that many 0x471
enables.

Transports: any python-can bus, e.g. ``can.Bus(interface="virtual", channel=...)`` in-process.
Across processes, :func:`open_slcan_pty` makes a pseudo-terminal whose far end
(``SlcanPty.device``) python-can's ``slcan`` interface opens, while :class:`LawicelEndpoint`
(a ``can.BusABC``) speaks the LAWICEL ASCII protocol on the near end for the emulator.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from .dynamics import ArmModel
from .piper_controller import PiperController
from .settings import ArmSettings

#: a feedback tick's pose is extrapolated from the model's by at most this, s (5 periods: the
#: thread skips ticks beyond that, see ``_run``)
_MAX_EXTRAPOLATION_S = 0.025


class PiperEmulator:
    """The Piper's controller on ``bus``; ``start()`` / ``stop()`` the real-time thread."""

    def __init__(
        self,
        settings: ArmSettings,
        bus: can.BusABC,
        *,
        seed: int,
        physics_dt_s: float,
        tcp_limits: tuple[float, float],
        model: ArmModel | None = None,
        lock: threading.Lock | threading.RLock | None = None,
        model_time: Callable[[], float] | None = None,
        on_late: Callable[[float, float], None] | None = None,
        world_clock: Callable[[float], float] | None = None,
    ) -> None:
        """``tcp_limits``: the arm's TCP speed and acceleration limits at speed_percent 100
        ([arm] tcp_max_speed_mps, tcp_max_accel_mps2). ``on_late(monotonic_s, late_s)``: called
        for each feedback tick that ran more than a feedback period late (this thread was not
        scheduled: what the arm's side of a stall looks like; commands received meanwhile are
        applied late too). ``model``: drive an
        EXTERNAL ``ArmModel`` (e.g. ``SimWorld.arm``) that its owner steps; commands are then
        queued at ``model_time()`` (the owner's clock, called with ``lock`` held, so it must not
        take ``lock`` itself) and the emulator never integrates the model. ``lock``: the lock
        the owner holds while stepping the model. ``world_clock(monotonic_s)``: the owner's
        time at a monotonic time; with it a feedback tick reports the pose at its scheduled
        time (extrapolated from the model's by the model's velocity), as the Piper samples
        on its own clock, however late this thread or the owner's stepping ran."""
        if (model is None) != (model_time is None):
            raise ValueError("PiperEmulator: model and model_time go together")
        self.s = settings
        self.bus = bus
        self.controller = PiperController(
            settings, model if model is not None else ArmModel(settings), tcp_limits
        )
        self._model_time = model_time
        self._world_clock = world_clock
        self._on_late = on_late
        self._substep_s = physics_dt_s  # integrating a model of its own (``model`` None)
        self._rng = np.random.default_rng(seed)
        self._period = 1.0 / settings.feedback_rate_hz
        self._lock = lock if lock is not None else threading.Lock()
        self._thread: threading.Thread | None = None
        self._running = False
        self._t0 = 0.0
        self._model_t = 0.0
        self._sends = {"sent": 0, "send_errors": 0}
        self.error = ""

    @property
    def model(self) -> ArmModel:
        return self.controller.model

    @model.setter
    def model(self, model: ArmModel) -> None:
        """A new model (a new episode's arm): the controller's modes carry over, as the arm's
        do; its speed percentage is applied to the new model at the next 0x151."""
        self.controller.model = model
        self.controller.speed_percent = -1

    @property
    def counts(self) -> dict[str, int]:
        """Frames received, rejected (a target refused or out of order), bad; sent, failed."""
        return {**self.controller.counts, **self._sends}

    @property
    def estop(self) -> bool:
        return self.controller.estop

    @property
    def enables_to_ignore(self) -> int:
        return self.controller.enables_to_ignore

    @enables_to_ignore.setter
    def enables_to_ignore(self, count: int) -> None:
        self.controller.enables_to_ignore = count

    # --- lifecycle --------------------------------------------------------------------
    def start(self) -> PiperEmulator:
        self._t0 = time.monotonic() - self._model_t
        self._running = True
        self._thread = threading.Thread(target=self._run, name="piper-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread (the bus stays open: the host sees a silent bus)."""
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> PiperEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def true_pose(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """(position m, rotvec rad, enabled) of the model now (tests and evaluation)."""
        with self._lock:
            m = self.model
            return np.array(m.position), m.rotvec.copy(), m.enabled

    # --- thread -----------------------------------------------------------------------
    def _now(self) -> float:
        return time.monotonic() - self._t0

    def _run(self) -> None:
        tick = 0
        next_feedback = self._now()
        try:
            while self._running:
                timeout = next_feedback - self._now()
                if timeout > 0.0:
                    msg = self.bus.recv(timeout=timeout)
                    if msg is not None:
                        with self._lock:
                            if self._model_time is not None:
                                self._model_t = self._model_time()
                            self._on_frame(msg)
                    continue
                now = self._now()
                late_s = now - next_feedback
                if late_s > self._period and self._on_late is not None:
                    self._on_late(now + self._t0, late_s)
                with self._lock:
                    self._advance(now)
                    frames = self._feedback_frames(next_feedback + self._t0)
                for frame in frames:
                    self._send(frame)
                tick += 1
                next_feedback += self._period
                if now - next_feedback > 5 * self._period:  # fell far behind: skip, don't burst
                    next_feedback = now + self._period
        except Exception as exc:
            self.error = f"{type(exc).__name__}: {exc}"
            self._running = False

    def _advance(self, now: float) -> None:
        if self._model_time is not None:  # an external model is stepped by its owner
            self._model_t = self._model_time()
            return
        while self._model_t < now:
            dt = min(self._substep_s, now - self._model_t)
            self._model_t += dt
            self.model.step(self._model_t, dt)

    def _send(self, frame: can.Message) -> None:
        try:
            self.bus.send(frame, timeout=0.005)
            self._sends["sent"] += 1
        except (can.CanError, OSError):
            self._sends["send_errors"] += 1

    # --- frames --------------------------------------------------------------------------
    def _feedback_frames(self, tick_monotonic_s: float) -> list[can.Message]:
        noise = self.s.feedback_position_noise_m
        p = list(self.model.position)
        if self._world_clock is not None and self._model_time is not None:
            # The pose at the tick's scheduled time, not wherever the owner's stepping (every
            # [sim.serve] world_step_s, later under load) or this thread's lateness left it:
            # the Piper samples on its own clock. Extrapolated by at most _MAX_EXTRAPOLATION_S
            # (the error is ~accel * dt^2 / 2: 12 um at 1 m/s^2 and 5 ms).
            dt = self._world_clock(tick_monotonic_s) - self._model_time()
            dt = min(max(dt, -_MAX_EXTRAPOLATION_S), _MAX_EXTRAPOLATION_S)
            v = self.model.velocity
            p = [p[0] + v[0] * dt, p[1] + v[1] * dt, p[2] + v[2] * dt]
        if noise > 0.0:
            n = self._rng.normal(0.0, noise, 3)
            p = [p[0] + float(n[0]), p[1] + float(n[1]), p[2] + float(n[2])]
        return self.controller.feedback_frames((p[0], p[1], p[2]))

    def _on_frame(self, msg: can.Message) -> None:
        self.controller.receive(msg, self._model_t)


# --- slcan over a pseudo-terminal -----------------------------------------------------------
@dataclass
class SlcanPty:
    """A pseudo-terminal pair: python-can's slcan opens ``device``; the emulator owns ``fd``."""

    fd: int  # the near (master) end
    slave_fd: int  # kept open so the pty survives the client closing and reopening
    device: str  # path of the far end, e.g. /dev/pts/7

    def close(self) -> None:
        for fd in (self.fd, self.slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)


def open_slcan_pty() -> SlcanPty:
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo, no line editing, before the client configures it
    os.set_blocking(master, False)
    return SlcanPty(master, slave, os.ttyname(slave))


class LawicelEndpoint(can.BusABC):
    """The adapter side of LAWICEL / slcan on a pty master fd, as a python-can bus.

    Understands what python-can's slcan interface sends: ``O``/``L`` open, ``C`` close,
    ``S0``-``S8`` and ``sXXYY`` bit rates (and the empty data-bit-rate command), ``V``/``v``
    version, ``N`` serial number, ``F`` status flags, ``t``/``T``/``r``/``R`` frames. Answers
    ``\\r`` (OK), ``z\\r``/``Z\\r`` after a transmitted frame, ``\\a`` for anything else.
    Received frames are delivered only while the channel is open; frames sent are written as
    ``tIIILDD..\\r`` (or ``T`` for extended ids), and dropped (counted) if the pty is full.
    """

    def __init__(self, pty: SlcanPty, **kwargs: Any) -> None:
        self._pty = pty
        self._fd = pty.fd
        self._buf = bytearray()
        self._rx: list[can.Message] = []
        self.is_open = False
        self.bitrate_command = ""
        self.dropped = 0
        self.commands: list[str] = []  # every non-frame command seen (diagnostics)
        super().__init__(channel=pty.device, **kwargs)

    def _write(self, data: bytes) -> bool:
        try:
            os.write(self._fd, data)
            return True
        except BlockingIOError:
            self.dropped += 1
            return False
        except OSError as exc:
            if exc.errno in (errno.EIO, errno.EAGAIN):
                self.dropped += 1
                return False
            raise

    def _handle(self, line: str) -> None:
        if not line:
            self._write(b"\r")
            return
        kind = line[0]
        if kind in "tTrR":
            msg = self._parse_frame(line)
            if msg is None:
                self._write(b"\a")
                return
            if self.is_open:
                self._rx.append(msg)
            self._write(b"Z\r" if kind in "TR" else b"z\r")
            return
        self.commands.append(line)
        if kind in "OL":
            self.is_open = True
            self._write(b"\r")
        elif kind == "C":
            self.is_open = False
            self._write(b"\r")
        elif kind in "sS" or kind == "Y":
            self.bitrate_command = line
            self._write(b"\r")
        elif kind in "Vv":
            self._write(b"V1013\r")
        elif kind == "N":
            self._write(b"NSWAB\r")
        elif kind == "F":
            self._write(b"F00\r")
        else:
            self._write(b"\a")

    @staticmethod
    def _parse_frame(line: str) -> can.Message | None:
        try:
            extended = line[0] in "TR"
            remote = line[0] in "rR"
            n = 8 if extended else 3
            arb = int(line[1 : 1 + n], 16)
            dlc = int(line[1 + n])
            if dlc > 8:
                return None
            data = b"" if remote else bytes.fromhex(line[2 + n : 2 + n + 2 * dlc])
            if not remote and len(data) != dlc:
                return None
        except (ValueError, IndexError):
            return None
        return can.Message(
            arbitration_id=arb,
            is_extended_id=extended,
            is_remote_frame=remote,
            dlc=dlc,
            data=data,
            timestamp=time.time(),
        )

    def _pump(self, timeout: float | None) -> None:
        try:
            ready, _, _ = select.select([self._fd], [], [], timeout)
        except (OSError, ValueError):
            return
        if not ready:
            return
        try:
            chunk = os.read(self._fd, 4096)
        except (BlockingIOError, OSError):
            return
        self._buf += chunk
        while True:
            i = self._buf.find(b"\r")
            if i < 0:
                break
            line = self._buf[:i].decode("ascii", errors="replace")
            del self._buf[: i + 1]
            self._handle(line)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._rx:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            self._pump(left)
            if not self._rx and deadline is not None and time.monotonic() >= deadline:
                return None, False
        return self._rx.pop(0), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self.is_open:
            return  # a closed adapter puts nothing on the host's side
        if msg.is_extended_id:
            head = f"T{msg.arbitration_id:08X}{msg.dlc:d}"
        else:
            head = f"t{msg.arbitration_id:03X}{msg.dlc:d}"
        self._write((head + bytes(msg.data).hex().upper() + "\r").encode("ascii"))

    def poll(self, timeout: float = 0.0) -> None:
        """Process pending commands (e.g. the host's ``O``) without waiting for a frame."""
        self._pump(timeout)

    def shutdown(self) -> None:
        super().shutdown()

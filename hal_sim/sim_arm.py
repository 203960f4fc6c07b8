"""The simulator's arm as a real-time driver (``[arm] driver = "sim"``).

The same :class:`hal_sim.dynamics.ArmModel` the stepped simulation uses (transport delay,
first-order lag, speed/acceleration limits, workspace box; ``[sim.arm]``), integrated on the
monotonic clock by its own thread at the feedback rate. With it the daemon runs on a robot PC
whose arm is absent or must not move (bring-up of camera and pumps, a dry run of the whole
task in the air), and in tests that need no CAN bus at all. There is no patient: nothing
pushes back on the swab. The thread starts at ``open()``; commands only while ACTIVE
(``swabd.core.device``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from swabd.core.device import DeviceBase
from swabd.core.hal import ArmState

from .dynamics import ArmCommandKind, ArmCommands, ArmModel, ArmPayload
from .settings import ArmSettings


class SimulatedArm(DeviceBase, ArmCommands):
    """``swabd.core.hal.Arm``: commands reach the model after its transport delay."""

    def __init__(self, settings: ArmSettings, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__("arm")
        self._settings = settings
        self._clock = clock
        self._model = ArmModel(settings)
        self._period_s = 1.0 / settings.feedback_rate_hz
        self._state: ArmState | None = None  # latest-value slot (one reference swap)
        self._thread: threading.Thread | None = None

    # -- lifecycle (swabd.core.device) -----------------------------------------------------------
    def _open(self) -> None:
        self._thread = self._spawn(self._run, "sim-arm")

    def _wait_ready(self, timeout_s: float) -> str:
        if self._wait_for(lambda: self._state is not None, timeout_s):
            return ""
        return f"no feedback within {timeout_s} s ({self.link_fault() or 'silent'})"

    def _close(self) -> None:
        assert self._thread is not None
        self._thread.join(timeout=1.0)

    # -- swabd.core.hal.Arm ----------------------------------------------------------------------
    def state(self) -> ArmState | None:
        return self._state

    def _link_fault(self) -> str:
        if self.latched_fault:
            return self.latched_fault
        state = self._state
        if state is not None and self._clock() - state.capture_time_s > 10 * self._period_s:
            return "simulated arm: no state update for 10 feedback periods"
        return ""

    # -- internals ----------------------------------------------------------------------------
    def _queue(self, kind: ArmCommandKind, payload: ArmPayload) -> None:
        self._require_active()
        # deque.append is atomic: the model thread pops what is due at each step
        self._model.queue(self._clock() + self._settings.command_delay_s, kind, payload)

    def _run(self) -> None:
        model, period = self._model, self._period_s
        last = self._clock()
        try:
            while not self._closing.wait(period):
                now = self._clock()
                model.step(now, min(now - last, 4 * period))  # a stalled thread never jumps
                last = now
                self._state = ArmState(
                    position_m=np.array(model.position),
                    rotvec_rad=model.rotvec.copy(),
                    velocity_mps=np.array(model.velocity),
                    enabled=model.enabled,
                    capture_time_s=now,
                )
        except Exception as exc:  # reported by link_fault(): the supervisor faults on it
            self._latch_fault(f"simulated arm stopped: {type(exc).__name__}: {exc}")

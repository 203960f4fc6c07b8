"""Fault injection for the stepped simulation: one named fault per episode, at a seeded time.

A :class:`FaultInjector` wraps the simulated camera, pumps and arm (the core sees ordinary
``swabd.core.hal`` devices) and changes the world (the patient's head, the tissue, the pump
circuits) when the fault begins. It also judges, from the truth and from what the devices
delivered, the first cycle at which the fault became *observable* (the first faulty sample
reached the core, or an input's freshness limit ran out), and records the core's first
reaction to it (a latched fault or a soft-limit back-off), so ``swabd sim --faults`` can report
detection latency per kind. A bug in the control process itself (``stage_exception``) is an
exception raised once by what a stage of the cycle calls: :meth:`FaultInjector.attach` wraps
those calls on the built cycle, so nothing in the control code knows about it. SIGKILL is not
a stepped-simulation fault (nothing is left to react): the loopback test kills the real daemon
instead (tests/test_loopback_kill.py).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypedDict, cast

import numpy as np

from protocols import pump as proto
from swabd.control.cycle import STAGES
from swabd.core.device import DeviceWrapper
from swabd.core.hal import Arm, ArmState, MouthPose, PumpState, TactileFrame

if TYPE_CHECKING:
    from hal_sim.devices import SimArm, SimCamera, SimDevices, SimPumps
    from hal_sim.locator import SimMouthLocator
    from hal_sim.renderer import BlobTruth
    from hal_sim.world import SimWorld
    from swabd.control.cycle import Cycle, CycleConfig, CycleRecord

CAMERA_KINDS = (
    "camera_freeze",
    "camera_disconnect",
    "black_frames",
    "saturated_frames",
    "wrong_size_frames",
    "blob_vanish",
    "lighting_jump",
    "ring_replay",
)
PUMP_KINDS = ("serial_garbage", "pump_link_loss", "gripper_leak", "vacuum_loss", "over_pressure")
ARM_KINDS = (
    "can_bus_off",
    "arm_feedback_stop",
    "arm_feedback_gap",
    "arm_lag_spike",
    "arm_not_following",
    "arm_nan_feedback",
)
PATIENT_KINDS = ("head_toward", "head_away", "stiffness_change")
#: the control process itself: stalled, told to stop, or a bug raising inside a stage
PROCESS_KINDS = ("cpu_stall", "sigterm", "stage_exception")
#: a wrong mouth detection, delivered by the locator from LOCATE's first cycle on
MOUTH_KINDS = ("mouth_reversed_axis", "mouth_eye_level", "mouth_degenerate_axis")
FAULT_KINDS = CAMERA_KINDS + PUMP_KINDS + ARM_KINDS + PATIENT_KINDS + PROCESS_KINDS + MOUTH_KINDS
#: the arm no longer answers (or ignores its commands): the reaction is to stop, not retract
ARM_SILENT_KINDS = ("can_bus_off", "arm_feedback_stop", "arm_not_following")
#: the fault table's "stop": the arm is braked where it is, no retract (it is silent, ignores
#: its commands, or its feedback is not a number: moving needs the very thing that failed)
STOP_KINDS = (*ARM_SILENT_KINDS, "arm_nan_feedback")
#: observable by the supervisor's response model of the arm (ArmTracking)
TRACKING_KINDS = ("arm_lag_spike", "arm_not_following")

# The injected faults' sizes: the test scenarios, not configuration (fixed so that runs of any
# configuration compare).
HEAD_SPEED_MPS = 0.05  # the worst case: 50 mm/s
HEAD_TRAVEL_S = 0.4  # then the head stops (20 mm)
STIFFNESS_FACTOR = 2.5
FEEDBACK_GAP_S = 0.2  # arm_feedback_gap: feedback frozen this long (an adapter's hiccup)
LAG_SPIKE_S = 0.15  # extra command delay
LAG_SPIKE_FOR_S = 1.0  # for this long
LIGHTING_GAIN = 1.4
STALL_CYCLES = 6  # a 48 ms stall of the control process
OVER_PRESSURE_KPA = 35.0  # a regulator stuck on, below the firmware's ceiling
EYE_LEVEL_M = 0.20  # mouth_eye_level: the point this far up (world z)
#: arm_nan_feedback: the fields of the arm's state that turn NaN, chosen by the episode's index
NAN_FIELDS = ("position", "velocity", "rotvec", "all")
#: stage_exception: what raises in each stage of the cycle (swabd.control.cycle.STAGES), as
#: attribute paths from the cycle: the device or the cycle's own part the stage calls (the
#: record stage calls nothing outside the cycle: its own record builder raises)
STAGE_CALLS: dict[str, tuple[str, ...]] = {
    "sense": ("camera.latest",),
    "perceive": ("perception.step",),
    "decide": ("sequencer.step",),
    "guard": ("safety.check",),
    "smooth": ("motion.to_velocity", "motion.to_pose", "motion.hold"),
    "act": ("arm.command_velocity", "arm.command_pose"),
    "record": ("_record",),
}


class InjectedBugError(RuntimeError):
    """What ``stage_exception`` raises inside a stage: a one-shot bug."""


class FaultReport(TypedDict):
    """One episode's fault: what was injected, whether and how the core saw it, the outcome."""

    kind: str
    target: str  # stage_exception: the stage that raised; arm_nan_feedback: the field; else ""
    injected: bool  # the onset came before the episode ended
    onset_s: float | None  # None: not injected
    observable: bool
    detected: bool
    detected_by: str  # the core's first reaction ("" none)
    detect_latency_cycles: float | None  # from observable to detected (None: not both)
    retracted: bool  # ended in HOLD with the tip outside the mouth
    hold: bool  # ended in HOLD


@dataclass(frozen=True)
class FaultPlan:
    kind: str
    trigger_phase: str  # "insert" or "sample": the onset is this long after it begins
    delay_s: float
    #: stage_exception: the stage that raises; arm_nan_feedback: the NaN field(s); else ""
    target: str = ""


def plan_fault(kind: str, rng: np.random.Generator, index: int = 0) -> FaultPlan:
    """Seeded onset: in INSERT (a quarter of episodes) or during SAMPLE; a wrong mouth
    detection at LOCATE (the only phase that reads it). The stage that raises and the NaN
    field go round with the episode's ``index``, so any 7 (4) consecutive episodes cover every
    one (a random draw of one stage in 7 leaves one out of 20 episodes in ~30 % of sweeps)."""
    if kind not in FAULT_KINDS:
        raise ValueError(f"unknown fault kind {kind!r} (known: {', '.join(FAULT_KINDS)})")
    target = ""
    if kind == "stage_exception":
        target = STAGES[index % len(STAGES)]
    elif kind == "arm_nan_feedback":
        target = NAN_FIELDS[index % len(NAN_FIELDS)]
    if kind in MOUTH_KINDS:
        return FaultPlan(kind, "locate", 0.0)
    if rng.random() < 0.25:
        return FaultPlan(kind, "insert", float(rng.uniform(0.0, 0.8)), target)
    return FaultPlan(kind, "sample", float(rng.uniform(0.2, 7.0)), target)


class FaultInjector:
    def __init__(
        self,
        plan: FaultPlan,
        world: SimWorld,
        devices: SimDevices,
        locator: SimMouthLocator,
        config: CycleConfig,
        rng: np.random.Generator,
    ) -> None:
        self.plan = plan
        self.kind = plan.kind
        self.world = world
        self.config = config
        self.rng = rng  # the fault's own stream (the garbage bytes)
        self.camera = FaultyCamera(devices.camera, self)
        self.pumps = FaultyPumps(devices.pumps, self)
        self.arm = FaultyArm(devices.arm, self)
        self.locator = FaultyLocator(locator, self)
        self.time_s = 0.0
        self.period_s = config.cycle.period_s
        self._trigger_s = math.nan
        self.onset_s = math.nan  # when the fault began (NaN: not yet / never)
        self.observable_s = math.nan  # first cycle at which the core could see it
        self.detected_s = math.nan  # first reaction of the core at/after the onset
        self.detected_by = ""
        self._stall_left = 0
        self._head_stop_s = math.nan
        self.sigterm_due = False
        self._bug_due = False  # stage_exception: the stage's next call raises (once)

    @property
    def active(self) -> bool:
        return not math.isnan(self.onset_s)

    def observe(self) -> None:
        if self.active and math.isnan(self.observable_s):
            self.observable_s = self.time_s

    def attach(self, cycle: Cycle) -> None:
        """stage_exception: wrap what the planned stage calls on the built ``cycle`` (its
        device, or its own part), so that the first call after the onset raises
        :class:`InjectedBugError`; every other call passes through. Nothing for other kinds."""
        if self.kind != "stage_exception":
            return
        for path in STAGE_CALLS[self.plan.target]:
            *owners, name = path.split(".")
            owner: object = cycle
            for attribute in owners:
                owner = getattr(owner, attribute)
            setattr(owner, name, self._raising_once(getattr(owner, name)))

    def _raising_once(self, call: Callable[..., object]) -> Callable[..., object]:
        def bugged(*args: object, **kwargs: object) -> object:
            if self._bug_due:
                self._bug_due = False
                self.observe()  # the exception is in the core now
                raise InjectedBugError(f"injected bug in {self.plan.target}")
            return call(*args, **kwargs)

        return bugged

    # -- per cycle ------------------------------------------------------------------------
    def before_cycle(self, time_s: float, phase: str) -> bool:
        """Called before each control cycle; False: the cycle does not run (a CPU stall)."""
        self.time_s = time_s
        if math.isnan(self._trigger_s) and phase == self.plan.trigger_phase:
            self._trigger_s = time_s + self.plan.delay_s
        if not self.active and time_s >= self._trigger_s:
            self._begin(time_s)
        if not self.active:
            return True
        if not math.isnan(self._head_stop_s) and time_s >= self._head_stop_s:
            self.world.move_head(None)
            self._head_stop_s = math.nan
        self._judge_observable()
        if self._stall_left > 0:
            self._stall_left -= 1
            return False
        return True

    def after_cycle(self, record: CycleRecord, tracking) -> None:
        """``tracking``: the supervisor's ArmTracking after this cycle's check."""
        if not self.active or not math.isnan(self.detected_s):
            return
        self._judge_tracking(tracking)
        verdict = record.verdict
        if verdict.code is not None:  # the supervisor's fault
            self.detected_s, self.detected_by = record.time_s, verdict.code.value
        elif verdict.backoff:
            self.detected_s, self.detected_by = record.time_s, "force_soft"
        elif (
            record.decision.phase.value in ("safe_retract", "hold")
            and record.fault_code is not None
        ):
            # latched by the sequencer itself (a task fault, or the operator's abort on SIGTERM)
            self.detected_s, self.detected_by = record.time_s, "task"
        if self.kind in TRACKING_KINDS and not math.isnan(self.detected_s):
            self.observe()  # caught on the noisy feedback before the true error crossed: at once

    # -- the fault's start ----------------------------------------------------------------
    def _begin(self, time_s: float) -> None:
        self.onset_s = time_s
        kind, world = self.kind, self.world
        pumps = world.pumps
        if kind == "gripper_leak":
            pumps.gripper_setpoint_kpa = 0.0  # a valve stuck open: vents at the circuit's rate
        elif kind == "over_pressure":
            pumps.gripper_setpoint_kpa = OVER_PRESSURE_KPA
        elif kind == "vacuum_loss":
            pumps.sensor_setpoint_kpa = 0.0
        elif kind in ("head_toward", "head_away"):
            axis = world.mouth_pose_world().insertion_axis  # into the mouth
            sign = -1.0 if kind == "head_toward" else 1.0
            world.move_head(sign * HEAD_SPEED_MPS * np.asarray(axis))
            self._head_stop_s = time_s + HEAD_TRAVEL_S
        elif kind == "stiffness_change":
            world.scale_tissue_stiffness(STIFFNESS_FACTOR)
        elif kind == "cpu_stall":
            self._stall_left = STALL_CYCLES
        elif kind == "sigterm":
            self.sigterm_due = True
        elif kind == "stage_exception":
            self._bug_due = True
        elif kind == "can_bus_off":
            self.observe()  # the driver reads the bus state on its next receive timeout

    def _judge_observable(self) -> None:
        """Freshness- and truth-based observability (delivery-based kinds call observe())."""
        if not math.isnan(self.observable_s):
            return
        s, t, kind = self.config.safety, self.time_s, self.kind
        if kind == "pump_link_loss" and self.pumps.frozen is not None:
            if t - self.pumps.frozen.capture_time_s > s.max_pump_age_s:
                self.observe()
        elif kind in ("arm_feedback_stop", "arm_feedback_gap") and self.arm.frozen is not None:
            if t - self.arm.frozen.capture_time_s > s.max_arm_age_s:
                self.observe()
        elif kind in ("head_toward", "head_away", "stiffness_change"):
            if self.world.contact_force_magnitude_n > s.soft_force_limit_n:
                self.observe()
        elif kind == "cpu_stall" and self._stall_left == 0:
            self.observe()  # the loop resumes knowing it missed deadlines
        elif kind == "sigterm":
            self.observe()

    def _judge_tracking(self, tracking) -> None:
        """Lag / refusal: observable once the arm's *true* motion (no feedback noise) leaves
        the supervisor's response model by more than its tolerance. (Judged on the measured
        motion, a single noise sample over the tolerance while the arm's error was still at it
        set the clock early: one arm that stopped during a ~20 mm/s command read 7 cycles.)"""
        if self.kind not in TRACKING_KINDS or tracking.expected is None:
            return
        arm = self.world.arm
        true = arm.velocity if tracking.mode == "velocity" else arm.position
        if float(np.linalg.norm(np.asarray(true) - tracking.expected)) > tracking.tolerance:
            self.observe()

    # -- report -----------------------------------------------------------------------------
    def report(self, final_phase: str, tip_outside: bool) -> FaultReport:
        latency = math.nan
        if not math.isnan(self.detected_s) and not math.isnan(self.observable_s):
            latency = max(0.0, (self.detected_s - self.observable_s) / self.period_s)
        return {
            "kind": self.kind,
            "target": self.plan.target,
            "injected": self.active,
            "onset_s": None if not self.active else round(self.onset_s, 4),
            "observable": not math.isnan(self.observable_s),
            "detected": not math.isnan(self.detected_s),
            "detected_by": self.detected_by,
            "detect_latency_cycles": None if math.isnan(latency) else round(latency, 2),
            "retracted": final_phase == "hold" and tip_outside,
            "hold": final_phase == "hold",
        }


# --- device wrappers (the lifecycle is the simulated device's) ------------------------------
class FaultyCamera(DeviceWrapper):
    """The simulated camera with image faults applied to frames captured after the onset."""

    def __init__(self, inner: SimCamera, injector: FaultInjector) -> None:
        super().__init__(inner)
        self._inner = inner
        self._inj = injector
        self._last: TactileFrame | None = None  # the last frame delivered before the onset
        self._before_last: TactileFrame | None = None  # and the one before it (ring_replay)
        self._ring: tuple[np.ndarray, ...] = ()  # ring_replay: the stale buffers replayed
        self._replayed = 0
        self._frozen_image: np.ndarray | None = None
        self._out: TactileFrame | None = None
        self._disconnected = False

    def latest_truth(self) -> BlobTruth | None:
        return self._inner.latest_truth()

    @property
    def rendered_count(self) -> int:
        return self._inner.rendered_count

    def negotiated(self) -> dict[str, float | str]:
        return self._inner.negotiated()

    def link_fault(self) -> str:
        if self._disconnected:
            return "camera: read failed (device disconnected); reconnecting"
        return ""

    def latest(self) -> TactileFrame | None:
        inj = self._inj
        if not inj.active or inj.kind not in CAMERA_KINDS:
            frame = self._inner.latest()
            if frame is not None and (self._last is None or frame.sequence != self._last.sequence):
                self._before_last = self._last
            self._last = frame
            return self._last
        frame = self._inner.latest()
        if frame is None or (self._last is not None and frame.sequence == self._last.sequence):
            return self._last if self._out is None else self._out
        if inj.kind == "camera_disconnect":
            self._disconnected = True
            inj.observe()
            return self._last  # nothing new ever arrives
        if self._out is None or self._out.sequence != frame.sequence:
            self._out = TactileFrame(self._fault_image(frame), frame.sequence, frame.capture_time_s)
            inj.observe()
        return self._out

    def _fault_image(self, frame: TactileFrame) -> np.ndarray:
        kind, image = self._inj.kind, frame.image
        if kind == "camera_freeze":
            if self._frozen_image is None:
                base = self._last.image if self._last is not None else image
                self._frozen_image = base.copy()
            return self._frozen_image
        if kind == "black_frames":
            return np.zeros_like(image)
        if kind == "saturated_frames":
            return np.full_like(image, 255)
        if kind == "wrong_size_frames":
            return np.ascontiguousarray(image[::2, ::2])
        if kind == "ring_replay":  # the driver re-delivers its last two buffers: A, B, A, B ...
            if not self._ring:
                older = self._before_last if self._before_last is not None else self._last
                self._ring = tuple(f.image for f in (older, self._last) if f is not None)
            self._replayed += 1
            return self._ring[(self._replayed - 1) % len(self._ring)] if self._ring else image
        if kind == "lighting_jump":
            return np.clip(image.astype(np.float32) * LIGHTING_GAIN, 0, 255).astype(np.uint8)
        # blob_vanish: the film without the swab's blob (the swab left the film)
        return self._inner.renderer.render(None, frame.capture_time_s)


class FaultyPumps(DeviceWrapper):
    """Pump telemetry through the fault: frozen (link loss) or through a corrupted serial line."""

    def __init__(self, inner: SimPumps, injector: FaultInjector) -> None:
        super().__init__(inner)
        self._inner = inner
        self._inj = injector
        self.frozen: PumpState | None = None
        self._decoder = proto.FrameDecoder()
        self._state: PumpState | None = None
        self._last_capture = math.nan
        self._sequence = 0
        self._fault = ""

    def link_fault(self) -> str:
        return self._fault

    def set_pressures(self, gripper_kpa: float, sensor_kpa: float) -> None:
        kind = self._inj.kind if self._inj.active else ""
        if kind in ("gripper_leak", "over_pressure", "vacuum_loss"):
            return  # the circuit no longer obeys (the world's setpoint was overridden)
        self._inner.set_pressures(gripper_kpa, sensor_kpa)

    def reset_fault(self) -> None:
        self._inner.reset_fault()

    def state(self) -> PumpState | None:
        inj = self._inj
        state = self._inner.state()
        if not inj.active or inj.kind not in PUMP_KINDS:
            self._state = state
            return state
        if inj.kind == "pump_link_loss":
            if self.frozen is None:
                self.frozen = self._state
            return self.frozen
        if inj.kind == "serial_garbage":
            return self._through_garbage(state)
        if state is not None and not self._in_bands(state):
            inj.observe()
        self._state = state
        return state

    def _in_bands(self, state: PumpState) -> bool:
        s = self._inj.config.safety
        return (
            s.gripper_band_kpa[0] <= state.gripper_kpa <= s.gripper_band_kpa[1]
            and s.sensor_band_kpa[0] <= state.sensor_kpa <= s.sensor_band_kpa[1]
        )

    def _through_garbage(self, state: PumpState | None) -> PumpState | None:
        """Each new telemetry sample is encoded as a real frame, corrupted, and decoded."""
        if state is None or state.capture_time_s == self._last_capture:
            return self._state
        self._last_capture = state.capture_time_s
        self._sequence = (self._sequence + 1) & 0xFFFF
        message = proto.Telemetry(
            int(state.capture_time_s * 1e3) & 0xFFFFFFFF,
            state.gripper_kpa,
            state.sensor_kpa,
            state.gripper_kpa,
            state.sensor_kpa,
            proto.Flags(0),
        )
        wire = bytearray(proto.encode(message, self._sequence))
        rng = self._inj.rng
        if rng.random() < 0.5:  # bit flips
            for _ in range(int(rng.integers(1, 4))):
                i = int(rng.integers(0, len(wire) - 1))
                wire[i] ^= 1 << int(rng.integers(0, 8))
        else:  # a burst of random bytes in the middle of the frame
            i = int(rng.integers(1, len(wire) - 1))
            wire[i:i] = (
                rng.integers(0, 256, size=int(rng.integers(1, 12))).astype(np.uint8).tobytes()
            )
        for item in self._decoder.feed(bytes(wire)):
            if isinstance(item, proto.Frame) and isinstance(item.message, proto.Telemetry):
                self._state = state  # a corruption the CRC did not catch would land here
            elif not isinstance(item, proto.Frame):
                self._fault = (
                    f"pump serial line corrupt: {self._decoder.rejected_total} bad frames "
                    f"(last: {item.kind})"
                )
                self._inj.observe()
        return self._state


class FaultyArm(DeviceWrapper):
    """The simulated arm with its link, its feedback or its command path broken; with
    ``arm_nan_feedback`` every state it delivers has the planned field(s) NaN (the hal's
    ArmState does not rule it out: a driver's bug, a filter dividing by a zero step)."""

    def __init__(self, inner: Arm, injector: FaultInjector) -> None:
        super().__init__(inner)
        self._inner = inner
        self._inj = injector
        self.frozen: ArmState | None = None
        self._state: ArmState | None = None

    def _kind(self) -> str:
        return self._inj.kind if self._inj.active else ""

    def link_fault(self) -> str:
        if self._kind() == "can_bus_off":
            return "arm CAN bus is in error state (bus off)"
        return self._inner.link_fault()

    def state(self) -> ArmState | None:
        kind = self._kind()
        gap = kind == "arm_feedback_gap" and self._inj.time_s < self._inj.onset_s + FEEDBACK_GAP_S
        if kind in ("can_bus_off", "arm_feedback_stop") or gap:
            if self.frozen is None:
                self.frozen = self._state
            return self.frozen
        self._state = self._inner.state()
        if kind == "arm_nan_feedback" and self._state is not None:
            self._inj.observe()  # the NaN state reaches the core
            return _with_nan(self._state, self._inj.plan.target)
        return self._state

    def enable(self) -> None:
        if self._kind() not in ("can_bus_off", "arm_not_following"):
            self._inner.enable()

    def stop(self) -> None:
        if self._kind() not in ("can_bus_off", "arm_not_following"):
            self._inner.stop()

    def reset_emergency_stop(self) -> None:
        if self._kind() not in ("can_bus_off", "arm_not_following"):
            self._inner.reset_emergency_stop()

    def command_velocity(self, velocity_mps: np.ndarray) -> None:
        if self._forward():
            self._inner.command_velocity(velocity_mps)

    def command_pose(self, position_m: np.ndarray, rotvec_rad: np.ndarray) -> None:
        if self._forward():
            self._inner.command_pose(position_m, rotvec_rad)

    def _forward(self) -> bool:
        kind = self._kind()
        if kind in ("can_bus_off", "arm_not_following"):
            return False  # dropped: the arm's own command timeout brings it to rest
        spike = kind == "arm_lag_spike" and self._inj.time_s < self._inj.onset_s + LAG_SPIKE_FOR_S
        lag_s = LAG_SPIKE_S if spike else 0.0
        piper = self._inj.world.piper
        if piper is not None:  # the simulated Piper: the bus's host-to-arm transport
            piper.extra_delay_s = lag_s
        else:
            cast("SimArm", self._inner).extra_delay_s = lag_s
        return True


def _with_nan(state: ArmState, field: str) -> ArmState:
    """``state`` with the NAN_FIELDS entry ``field`` (or all of them) not a number."""
    nan = np.full(3, math.nan)
    return dataclasses.replace(
        state,
        position_m=nan if field in ("position", "all") else state.position_m,
        velocity_mps=nan if field in ("velocity", "all") else state.velocity_mps,
        rotvec_rad=nan if field in ("rotvec", "all") else state.rotvec_rad,
    )


class FaultyLocator(DeviceWrapper):
    """The simulated mouth locator with its detection made wrong: the insertion axis reversed
    (back at the arm), the point at eye level, or a vertical axis (no insertion frame)."""

    def __init__(self, inner: SimMouthLocator, injector: FaultInjector) -> None:
        super().__init__(inner)
        self._inner = inner
        self._inj = injector

    def locate(self, time_s: float) -> MouthPose | None:
        pose = self._inner.locate(time_s)
        inj = self._inj
        if pose is None or not inj.active or inj.kind not in MOUTH_KINDS:
            return pose
        inj.observe()
        point, axis = np.array(pose.point_m, dtype=float), np.array(pose.axis, dtype=float)
        if inj.kind == "mouth_reversed_axis":
            axis = -axis
        elif inj.kind == "mouth_eye_level":
            point[2] += EYE_LEVEL_M
        else:  # mouth_degenerate_axis
            axis = np.array([0.0, 0.0, 1.0])
        return MouthPose(point, axis, pose.capture_time_s)

"""``swabd log replay FILE``: run the logged inputs through the cycle code again and compare.

The cycle record carries every input the cycle consumed from perception's output onward: the
blob measurement of each new frame, whether the bare-film reference was ready (and why a
capture was refused), the arm and pump samples, the mouth detection, the clock (its step is
the cycle's Δt), the deadline-miss count and a device link's fault with its code. A daemon log
also carries, on ``/swabd/input``, every call the daemon made on the cycle between its steps:
the start-up preparation or latch, the operator's start (with the sample times its freshness
check judged), abort, reset, SIGTERM, an error in the daemon's own work. Replay rebuilds the
configuration and the calibrations from the log's own metadata, makes those calls before the
same cycles, feeds the inputs to a :class:`swabd.control.cycle.Cycle` (the same code, with
replay devices behind the hal interfaces and the pixel stage of perception replaced by the
logged measurements), and compares every field of every cycle record it produces with the
logged one. A ``swabd sim`` and a ``swabd run`` (loopback, soak, service) log replay
bit-identically: a log doubles as a regression test.

When a cycle differs the report names the first one, its differing fields with the recorded
and the replayed values, and the class of the cause (:data:`CAUSES`): an input the log does
not hold (records the writer dropped, a daemon log from before ``/swabd/input``, a start whose
check the replay judged otherwise, an error in the daemon's work) is an expected difference;
anything else is the cycle code or configuration behaving otherwise than in the logged run,
a regression.

Compute timings (``t_*_us``) and the writer's drop counts are not outputs of the control law
and are not compared.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import cv2
import numpy as np
from numpy.typing import NDArray

from swabd.calibration.common import CalibrationConfig
from swabd.calibration.files import grip_centring
from swabd.calibration.grip import GripCalibration
from swabd.control.cycle import Cycle, CycleConfig
from swabd.control.sequencer import Phase, TaskMode
from swabd.core.config import ConfigError
from swabd.core.device import DeviceBase
from swabd.core.errors import LogError
from swabd.core.faults import FaultCode
from swabd.core.hal import ArmState, MouthPose, PumpState, TactileFrame
from swabd.log.cycle_record import cycle_message
from swabd.log.reader import LogReader
from swabd.log.topics import TOPIC_CYCLE, TOPIC_FRAME, TOPIC_INPUT
from swabd.sensing.blob import BlobMeasurement, ContactStatus
from swabd.sensing.force import ForceCalibration
from swabd.sensing.perception import Capture, Perception

NOT_COMPARED_PREFIXES = ("t_",)
NOT_COMPARED = {"dropped_records", "dropped_bytes"}
#: the phases in which the daemon's SIGTERM no longer aborts (swabd.app.daemon.RESTING)
_RESTING = (Phase.IDLE, Phase.DONE, Phase.HOLD)
#: a logged link fault's code -> the replay device that reports it
_LINK_CODES = {
    FaultCode.ARM_LINK.value: "arm",
    FaultCode.PUMP_LINK.value: "pumps",
    FaultCode.CAMERA_LINK.value: "camera",
}

#: the classes of the cause of a first divergence, and what each means
CAUSES: dict[str, str] = {
    "regression": "no logged input explains it: the cycle code or its configuration behaves "
    "otherwise than in the logged run",
    "dropped_records": "the writer dropped cycle records here (the real-time loop never waits "
    "for the disk): the cycle's state across the gap is not in the log",
    "unrecorded_inputs": "a daemon log from before /swabd/input: the operator's commands and "
    "the start-up preparation are inferred from the phases, not replayed",
    "start_check": "the replayed start judged its freshness check otherwise than the daemon "
    "did (a log from before the start's sample times were recorded)",
    "owner_fault": "an error in the daemon's own work latched INTERNAL here: replayed from its "
    "logged reason, its retract-or-hold judged on the next cycle's arm sample",
    "internal_error": "the logged cycle raised (the INTERNAL fault; its traceback is in "
    "/swabd/log) and the replayed one did not: the exception depended on something outside "
    "the logged inputs, or the code has changed since",
}


def _f(value: Any) -> float:
    return math.nan if value is None else float(value)


def _vec(m: dict[str, Any], *names: str) -> np.ndarray:
    return np.array([_f(m[n]) for n in names])


class LoggedInputs:
    """The logged message of the cycle being replayed, as the hal types the cycle reads."""

    def __init__(self) -> None:
        self.m: dict[str, Any] = {}
        #: while a logged start is replayed: the capture times its check judged (arm, pumps,
        #: frame; None: no sample), which the devices then report instead of the cycle's
        self.start_check: tuple[float | None, float | None, float | None] | None = None

    def arm(self) -> ArmState | None:
        m = self.m
        if self.start_check is not None:
            t = self.start_check[0]
            z = np.zeros(3)
            return None if t is None else ArmState(z, z, z, False, t)
        if m["arm_time_s"] is None:
            return None
        return ArmState(
            position_m=_vec(m, "arm_x_m", "arm_y_m", "arm_z_m"),
            rotvec_rad=_vec(m, "arm_rx_rad", "arm_ry_rad", "arm_rz_rad"),
            velocity_mps=_vec(m, "arm_vx_mps", "arm_vy_mps", "arm_vz_mps"),
            enabled=bool(m["arm_enabled"]),
            capture_time_s=float(m["arm_time_s"]),
        )

    def pumps(self) -> PumpState | None:
        m = self.m
        if self.start_check is not None:
            t = self.start_check[1]
            return None if t is None else PumpState(math.nan, math.nan, t, None)
        if m["pump_time_s"] is None:
            return None
        return PumpState(  # the log has no in-force setpoint: a replay re-sends nothing
            _f(m["gripper_kpa"]), _f(m["sensor_kpa"]), float(m["pump_time_s"]), None
        )

    def mouth(self) -> MouthPose | None:
        m = self.m
        if m["mouth_time_s"] is None:
            return None
        return MouthPose(
            _vec(m, "mouth_x_m", "mouth_y_m", "mouth_z_m"),
            _vec(m, "mouth_ax", "mouth_ay", "mouth_az"),
            float(m["mouth_time_s"]),
        )

    def measurement(self) -> BlobMeasurement | None:
        m = self.m
        if not m["frame_new"]:
            return None
        return BlobMeasurement(
            status=ContactStatus(m["meas_status"]),
            x_px=_f(m["meas_x_px"]),
            y_px=_f(m["meas_y_px"]),
            r_px=_f(m["meas_r_px"]),
            area_px=_f(m["meas_area_px2"]),
            contrast=_f(m["meas_contrast"]),
            reason=m["meas_reason"],
            frame_sequence=int(m["meas_frame_seq"]),
            capture_time_s=_f(m["meas_capture_time_s"]),
        )


class _Device(DeviceBase):
    """Arm, pumps, camera and locator of a replay: logged samples in, commands ignored (in any
    lifecycle state: nothing is sent anywhere)."""

    def __init__(self, name: str, inputs: LoggedInputs) -> None:
        super().__init__(name)
        self.inputs = inputs

    def _link_fault(self) -> str:
        """The logged link fault, from the device its code names (logs without the code: the
        arm's)."""
        m = self.inputs.m
        device = _LINK_CODES.get(m.get("link_code") or "", "arm")
        return m["link_fault"] if device == self.name else ""


class ReplayArm(_Device):
    def __init__(self, inputs: LoggedInputs) -> None:
        super().__init__("arm", inputs)

    def state(self) -> ArmState | None:
        return self.inputs.arm()

    def enable(self) -> None:
        pass

    def reset_emergency_stop(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def command_velocity(self, velocity_mps: np.ndarray) -> None:
        pass

    def command_pose(self, position_m: np.ndarray, rotvec_rad: np.ndarray) -> None:
        pass


class ReplayPumps(_Device):
    def __init__(self, inputs: LoggedInputs) -> None:
        super().__init__("pumps", inputs)

    def state(self) -> PumpState | None:
        return self.inputs.pumps()

    def set_pressures(self, gripper_kpa: float, sensor_kpa: float) -> None:
        pass

    def reset_fault(self) -> None:
        pass


class ReplayCamera(_Device):
    """Only the newest frame's time (the start check reads it); no pixels are replayed."""

    def __init__(self, inputs: LoggedInputs) -> None:
        super().__init__("camera", inputs)

    def negotiated(self) -> dict[str, float | str]:
        return {}  # the logged run's camera settings only matter to the pixel stage

    def latest(self) -> TactileFrame | None:
        checked = _start_check_frame(self.inputs)
        if checked is not None:
            return checked[0]
        time_s = self.inputs.m["frame_time_s"]
        return None if time_s is None else TactileFrame(_NO_PIXELS, -1, float(time_s))


_NO_PIXELS = np.zeros((0, 0, 3), dtype=np.uint8)


def _start_check_frame(inputs: LoggedInputs) -> tuple[TactileFrame | None] | None:
    """While a logged start is replayed, the frame its check judged (in a 1-tuple: it may be
    None), else None."""
    if inputs.start_check is None:
        return None
    t = inputs.start_check[2]
    return (None if t is None else TactileFrame(_NO_PIXELS, -1, t),)


class PixelCamera(_Device):
    """The logged lossless frames (``--from-pixels``): the newest one at each cycle, decoded."""

    def __init__(self, inputs: LoggedInputs) -> None:
        super().__init__("camera", inputs)
        self._frames: dict[float, tuple[int, str]] = {}  # capture time -> (sequence, base64)
        self._current: TactileFrame | None = None

    def add(self, message: dict[str, Any]) -> None:
        self._frames[float(message["capture_time_s"])] = (message["sequence"], message["data"])

    def latest(self) -> TactileFrame | None:
        checked = _start_check_frame(self.inputs)
        if checked is not None:
            return checked[0]
        time_s = self.inputs.m["frame_time_s"]
        if time_s is None:
            return None
        if self._current is None or self._current.capture_time_s != time_s:
            if time_s not in self._frames:
                raise LogError(f"no lossless frame captured at {time_s} s in the log")
            sequence, data = self._frames[time_s]
            image = cv2.imdecode(np.frombuffer(base64.b64decode(data), np.uint8), cv2.IMREAD_COLOR)
            if image is None:
                raise LogError(f"the lossless frame captured at {time_s} s does not decode")
            # IMREAD_COLOR decodes to 8-bit BGR (the stub's MatLike has no dtype)
            bgr = cast("NDArray[np.uint8]", image)
            self._current = TactileFrame(bgr, int(sequence), float(time_s))
            # frames older than the one in use are never asked for again
            for old in [t for t in self._frames if t < time_s]:
                del self._frames[old]
        return self._current

    def negotiated(self) -> dict[str, float | str]:
        return {}


class ReplayLocator(_Device):
    def __init__(self, inputs: LoggedInputs) -> None:
        super().__init__("locator", inputs)

    def locate(self, time_s: float) -> MouthPose | None:
        return self.inputs.mouth()


class ReplayConfig(CycleConfig, CalibrationConfig, Protocol):
    """The sections replay rebuilds the cycle and its grip centring from."""


#: Validates a log's copy of config.toml (text, name for errors) as the daemon would: the
#: caller's registry (``swabd.app.registry.loads``), which this layer cannot import.
LoadConfig = Callable[[str, str], ReplayConfig]

_REFERENCE_FROM_LOG = object()  # the reference was captured from pixels in the logged run


class ReplayPerception(Perception):
    """Perception from its logged output onward: the measurement replaces the pixel stage."""

    def __init__(self, base: Perception, inputs: LoggedInputs) -> None:
        super().__init__(
            base.tactile_settings, base.force_settings, base.calibration, base.camera_settings
        )
        self.inputs = inputs

    def measure(self, frame: TactileFrame | None, capture: Capture) -> BlobMeasurement | None:
        m = self.inputs.m
        self._frame_time_s = _f(m["frame_time_s"])
        if m["reference_ready"] and self.reference is None:
            self.reference = _REFERENCE_FROM_LOG  # type: ignore[assignment]  # a stand-in: only "is None" is read
        self._reference_error = m.get("reference_error") or ""  # older logs lack it
        return self.inputs.measurement()


@dataclass(frozen=True)
class Divergence:
    """The first cycle whose replay differs from the log: the differing fields as (name,
    recorded, replayed), and the class of the cause (:data:`CAUSES`) with the detail."""

    cycle: int
    time_s: float
    fields: tuple[tuple[str, Any, Any], ...]
    cause: str
    detail: str

    @property
    def expected(self) -> bool:
        """Explained by an input the log does not hold (not a regression)."""
        return self.cause != "regression"

    def line(self) -> str:
        """One line: where, what, why."""
        name, recorded, replayed = self.fields[0] if self.fields else ("", None, None)
        more = f" (+{len(self.fields) - 1} more fields)" if len(self.fields) > 1 else ""
        return (
            f"first divergence at cycle {self.cycle} (time_s {self.time_s:.3f}): {name} "
            f"recorded {recorded!r}, replayed {replayed!r}{more}; cause {self.cause}: "
            f"{self.detail}"
        )


@dataclass
class ReplayReport:
    cycles: int
    fields: int
    max_difference: float
    worst_field: str
    worst_cycle: int
    mismatches: dict[str, int] = field(default_factory=dict)  # non-numeric fields that differ
    first: Divergence | None = None
    inputs: int = 0  # the daemon's logged calls replayed (/swabd/input)

    @property
    def identical(self) -> bool:
        return self.first is None and self.max_difference == 0.0 and not self.mismatches


def _differences(logged: dict, replayed: dict, cycle: int, report: ReplayReport) -> list:
    """Fold one cycle's comparison into ``report``; the fields that differ, as (name,
    recorded, replayed)."""
    differing: list[tuple[str, Any, Any]] = []
    for key, a in logged.items():
        if key in NOT_COMPARED or key.startswith(NOT_COMPARED_PREFIXES):
            continue
        b = replayed.get(key)
        numeric = isinstance(a, int | float) and not isinstance(a, bool)
        if numeric and isinstance(b, int | float) and not isinstance(b, bool):
            diff = abs(float(a) - float(b))
            if diff > report.max_difference:
                report.max_difference, report.worst_field, report.worst_cycle = diff, key, cycle
            if diff > 0.0:
                differing.append((key, a, b))
        elif a != b:
            report.mismatches[key] = report.mismatches.get(key, 0) + 1
            differing.append((key, a, b))
    return differing


def _read_inputs(reader: LogReader) -> dict[int, list[dict[str, Any]]]:
    """The daemon's logged calls by the cycle they precede, in the order it made them."""
    by_cycle: dict[int, list[dict[str, Any]]] = {}
    for message in reader.messages([TOPIC_INPUT]):
        m = message.json()
        by_cycle.setdefault(int(m["cycle"]), []).append(m)
    return by_cycle


def _opt(value: Any) -> float | None:
    return None if value is None else float(value)


def replay(
    path: str, load_config: LoadConfig, from_pixels: bool = False, max_cycles: int = 0
) -> ReplayReport:
    """Replay ``path``, its configuration validated by ``load_config``; ``from_pixels`` also
    re-runs the pixel stage from the lossless frames; ``max_cycles`` > 0 stops after that many
    cycles."""
    reader = LogReader(path)
    reader.ensure_complete()  # a file without a summary: one pass finds its metadata and end
    _refuse_cut(reader, path)
    toml = reader.metadata.get("config", {}).get("toml")
    calibration_json = reader.metadata.get("calibration", {}).get("json")
    if toml is None or calibration_json is None:
        raise LogError(f"{path}: no config/calibration metadata: cannot rebuild the cycle")
    try:
        config = load_config(toml, f"{path} [config metadata]")
    except ConfigError as exc:
        raise LogError(str(exc)) from None
    calibration = ForceCalibration.loads(calibration_json, f"{path} [calibration metadata]")
    grip = None  # GRIP's centring, as the logged run had it (logs before it: none)
    grip_json = reader.metadata.get("grip_calibration", {}).get("json")
    if grip_json is not None:
        where = f"{path} [grip_calibration metadata]"
        grip = grip_centring(config, GripCalibration.loads(grip_json, where))
    inputs = LoggedInputs()
    camera = PixelCamera(inputs) if from_pixels else ReplayCamera(inputs)
    if from_pixels and not reader.counts.get(TOPIC_FRAME):
        raise LogError(f"{path}: no lossless frames (log with [log] lossless_frames = true)")
    arm, pumps, locator = ReplayArm(inputs), ReplayPumps(inputs), ReplayLocator(inputs)
    for device in (camera, arm, pumps, locator):  # the cycle's devices are ACTIVE ones
        device.open()
        device.activate()
    cycle = Cycle(config, camera, arm, pumps, locator, calibration, camera.negotiated(), grip)
    if not from_pixels:
        cycle.perception = ReplayPerception(cycle.perception, inputs)
    limits = (config.safety.soft_force_limit_n, config.safety.hard_force_limit_n)
    report = ReplayReport(0, 0, 0.0, "", -1)
    daemon_inputs = _read_inputs(reader) if reader.counts.get(TOPIC_INPUT) else None
    daemon_log = reader.metadata.get("session", {}).get("command") == "swabd run"
    # causes noted as the replay goes (cycle, class, detail)
    notes: list[tuple[int, str, str]] = []
    if daemon_log and daemon_inputs is None:
        notes.append((0, "unrecorded_inputs", CAUSES["unrecorded_inputs"]))
    sigterm = False
    stopped = False

    def apply(logged_input: dict[str, Any], index: int) -> None:
        nonlocal sigterm
        call = logged_input["call"]
        time_s = _f(logged_input["time_s"])
        report.inputs += 1
        if call == "standby":
            cycle.standby()
        elif call == "latch":
            code = FaultCode(logged_input["code"])
            cycle.sequencer.fault(code, logged_input["reason"])
        elif call == "start":
            check = tuple(
                _opt(logged_input[k]) for k in ("arm_time_s", "pump_time_s", "frame_time_s")
            )
            inputs.start_check = check  # type: ignore[assignment]  # three entries
            try:
                refusal = cycle.start(time_s, TaskMode(logged_input["mode"] or "sampling"))
            finally:
                inputs.start_check = None
            if refusal != logged_input["result"]:
                detail = (
                    f"{CAUSES['start_check']}: logged {logged_input['result'] or 'accepted'!r}, "
                    f"replayed {refusal or 'accepted'!r}"
                )
                notes.append((index, "start_check", detail))
        elif call == "abort":
            cycle.abort(logged_input["reason"])
        elif call == "reset":
            if cycle.reset() != (logged_input["result"] == ""):
                notes.append((index, "regression", "the logged reset was judged otherwise"))
        elif call == "sigterm":
            sigterm = True
        elif call == "owner_fault":
            cycle.replay_owner_fault(time_s, logged_input["reason"])
            notes.append(
                (index, "owner_fault", f"{CAUSES['owner_fault']} ({logged_input['reason']})")
            )
        # arm_reset: the arm's e-stop reset changes nothing in the cycle (logged for people)

    def run(logged: dict[str, Any]) -> None:
        nonlocal stopped
        if stopped:
            return
        inputs.m = logged
        time_s = float(logged["time_s"])
        index = int(logged["cycle"])
        if index != cycle.cycle_index:
            gap = index - cycle.cycle_index
            missing = f"cycles {cycle.cycle_index}..{index - 1}, {gap} records, are missing"
            cause, detail = "dropped_records", f"{CAUSES['dropped_records']} ({missing})"
            lost = range(cycle.cycle_index + 1, index + 1)  # an owner fault logged after them
            if daemon_inputs is not None and any(
                m["call"] == "owner_fault" for i in lost for m in daemon_inputs.get(i, ())
            ):
                cause = "owner_fault"
                detail = (
                    f"the daemon's work around the cycle failed and its record was lost ({missing})"
                )
            if report.first is None:
                report.first = Divergence(index, time_s, (), cause, detail)
            stopped = True  # the replayed state cannot be carried across the gap
            return
        if daemon_inputs is not None:
            for logged_input in daemon_inputs.get(index, ()):
                apply(logged_input, index)
            if sigterm and cycle.sequencer.phase not in _RESTING:
                cycle.abort("SIGTERM")  # as the daemon does in every cycle after SIGTERM
        elif logged["phase"] != Phase.IDLE.value and cycle.sequencer.phase is Phase.IDLE:
            refusal = cycle.start(time_s)  # the start, as the logged run had it (a simulation)
            if refusal:
                cycle.sequencer.fault(FaultCode.TASK, refusal)
        cycle.deadline_misses = int(logged["deadline_misses"])
        record = cycle.step(time_s)
        dropped_bytes = int(logged.get("dropped_bytes") or 0)  # older logs lack it
        replayed = cycle_message(record, int(logged["dropped_records"]), dropped_bytes, limits)
        differing = _differences(logged, replayed, index, report)
        if differing and report.first is None:
            cause, detail = "regression", CAUSES["regression"]
            # an input replayed before this very step explains it (its effect shows in the
            # step it precedes: one replayed without a difference then was replayed right);
            # a log without recorded inputs, anywhere
            explaining = [n for n in notes if n[0] == index or n[1] == "unrecorded_inputs"]
            if explaining:
                cause, detail = explaining[-1][1], explaining[-1][2]
            raised = logged.get("latched_code") == FaultCode.INTERNAL.value
            if raised and replayed["latched_code"] != FaultCode.INTERNAL.value:
                cause, detail = "internal_error", f"{CAUSES['internal_error']} ({logged['fault']})"
            fields = tuple((k, a, b) for k, a, b in differing)
            report.first = Divergence(index, time_s, fields, cause, detail)
        report.cycles += 1
        report.fields = len(logged)

    # A cycle's frame is logged at the cycle's own log time: run a cycle once every message of
    # its log time has been read, whatever their order within that time.
    topics = [TOPIC_CYCLE, TOPIC_FRAME] if from_pixels else [TOPIC_CYCLE]
    group_ns: int | None = None
    pending: list[dict[str, Any]] = []
    for message in reader.messages(topics):
        if max_cycles and report.cycles >= max_cycles:
            pending = []
            break
        if message.log_time_ns != group_ns:
            for logged in pending:
                run(logged)
            group_ns, pending = message.log_time_ns, []
        if message.topic == TOPIC_FRAME:
            assert isinstance(camera, PixelCamera)
            camera.add(message.json())
        else:
            pending.append(message.json())
    for logged in pending:
        run(logged)
    _refuse_cut(reader, path)
    return report


def _refuse_cut(reader: LogReader, path: str) -> None:
    """A cut or unfinished file is one line: what it holds is not a whole run."""
    if reader.warning:
        cut = reader.warning.removeprefix("swabd: ").removesuffix("; showing what could be read")
        raise LogError(
            f"{cut}: replay needs a complete log (`swabd log recover {path}` keeps its whole "
            "chunks, then replay that)"
        )

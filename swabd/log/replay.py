"""``swabd log replay FILE``: run the logged inputs through the cycle code again and compare.

The cycle record carries every input the cycle consumed from perception's output onward: the
blob measurement of each new frame, whether the bare-film reference was ready, the arm and
pump samples, the mouth detection, the clock and the deadline-miss count. Replay rebuilds the
configuration and the force calibration from the log's own metadata, feeds those inputs to a
:class:`swabd.control.cycle.Cycle` (the same code, with replay devices behind the hal interfaces and
the pixel stage of perception replaced by the logged measurements), and compares every field
of every cycle record it produces with the logged one. For a ``swabd sim`` log the largest
difference must be exactly zero: a log then doubles as a regression test.

Compute timings (``t_*_us``) and the writer's drop count are not outputs of the control law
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
from swabd.control.sequencer import Phase
from swabd.core.config import ConfigError
from swabd.core.device import DeviceBase
from swabd.core.errors import LogError
from swabd.core.faults import FaultCode
from swabd.core.hal import ArmState, MouthPose, PumpState, TactileFrame
from swabd.log.cycle_record import cycle_message
from swabd.log.reader import LogReader
from swabd.log.topics import TOPIC_CYCLE, TOPIC_FRAME
from swabd.sensing.blob import BlobMeasurement, ContactStatus
from swabd.sensing.force import ForceCalibration
from swabd.sensing.perception import Capture, Perception

NOT_COMPARED_PREFIXES = ("t_",)
NOT_COMPARED = {"dropped_records", "dropped_bytes"}


def _f(value: Any) -> float:
    return math.nan if value is None else float(value)


def _vec(m: dict[str, Any], *names: str) -> np.ndarray:
    return np.array([_f(m[n]) for n in names])


class LoggedInputs:
    """The logged message of the cycle being replayed, as the hal types the cycle reads."""

    def __init__(self) -> None:
        self.m: dict[str, Any] = {}

    def arm(self) -> ArmState | None:
        m = self.m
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
        return ""  # the logged link fault is replayed through the arm (one string for all)


class ReplayArm(_Device):
    def __init__(self, inputs: LoggedInputs) -> None:
        super().__init__("arm", inputs)

    def state(self) -> ArmState | None:
        return self.inputs.arm()

    def _link_fault(self) -> str:
        return self.inputs.m["link_fault"]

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

    _no_pixels = np.zeros((0, 0, 3), dtype=np.uint8)

    def __init__(self, inputs: LoggedInputs) -> None:
        super().__init__("camera", inputs)

    def negotiated(self) -> dict[str, float | str]:
        return {}  # the logged run's camera settings only matter to the pixel stage

    def latest(self) -> TactileFrame | None:
        time_s = self.inputs.m["frame_time_s"]
        return None if time_s is None else TactileFrame(self._no_pixels, -1, float(time_s))


class PixelCamera(_Device):
    """The logged lossless frames (``--from-pixels``): the newest one at each cycle, decoded."""

    def __init__(self, inputs: LoggedInputs) -> None:
        super().__init__("camera", inputs)
        self._frames: dict[float, tuple[int, str]] = {}  # capture time -> (sequence, base64)
        self._current: TactileFrame | None = None

    def add(self, message: dict[str, Any]) -> None:
        self._frames[float(message["capture_time_s"])] = (message["sequence"], message["data"])

    def latest(self) -> TactileFrame | None:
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
        return self.inputs.measurement()


@dataclass
class ReplayReport:
    cycles: int
    fields: int
    max_difference: float
    worst_field: str
    worst_cycle: int
    mismatches: dict[str, int] = field(default_factory=dict)  # non-numeric fields that differ

    @property
    def identical(self) -> bool:
        return self.max_difference == 0.0 and not self.mismatches


def _compare(logged: dict, replayed: dict, cycle: int, report: ReplayReport) -> None:
    for key, a in logged.items():
        if key in NOT_COMPARED or key.startswith(NOT_COMPARED_PREFIXES):
            continue
        b = replayed.get(key)
        numeric = isinstance(a, int | float) and not isinstance(a, bool)
        if numeric and isinstance(b, int | float) and not isinstance(b, bool):
            diff = abs(float(a) - float(b))
            if diff > report.max_difference:
                report.max_difference, report.worst_field, report.worst_cycle = diff, key, cycle
        elif a != b:
            report.mismatches[key] = report.mismatches.get(key, 0) + 1


def replay(
    path: str, load_config: LoadConfig, from_pixels: bool = False, max_cycles: int = 0
) -> ReplayReport:
    """Replay ``path``, its configuration validated by ``load_config``; ``from_pixels`` also
    re-runs the pixel stage from the lossless frames; ``max_cycles`` > 0 stops after that many
    cycles."""
    reader = LogReader(path)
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

    def run(logged: dict[str, Any]) -> None:
        inputs.m = logged
        time_s = float(logged["time_s"])
        if logged["phase"] != Phase.IDLE.value and cycle.sequencer.phase is Phase.IDLE:
            refusal = cycle.start(time_s)  # the operator's start, as in the logged run
            if refusal:
                cycle.sequencer.fault(FaultCode.TASK, refusal)
        cycle.deadline_misses = int(logged["deadline_misses"])
        record = cycle.step(time_s)
        dropped_bytes = int(logged.get("dropped_bytes") or 0)  # older logs lack it
        replayed = cycle_message(record, int(logged["dropped_records"]), dropped_bytes, limits)
        _compare(logged, replayed, report.cycles, report)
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
    if reader.warning:
        raise LogError(reader.warning)
    return report

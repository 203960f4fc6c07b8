"""A small, realistic synthetic MCAP log (docs/logging.md), written directly with ``mcap``.

Independent of ``swabd.log.writer`` on purpose: the reading tools are tested against files
written by the reference ``mcap.writer.Writer`` with JSON messages and JSON Schemas, zstd
chunks when ``zstandard`` is installed, the four topics and the metadata records.

One sampling at 125 Hz (8 ms cycles) through idle, prepare, grip, locate, approach, insert,
sample, retract, done. The contact force rises during insert and oscillates around 0.22 N
while sampling (peak 0.27 N). The ``fault=True`` variant hits the hard force limit during
sample (a 0.55 N spike), latches ``hard_force_limit``, logs an ERROR and goes through
safe_retract to hold; it also drops records and misses deadlines.
"""

from __future__ import annotations

import base64
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from swabd.log.cycle_record import PHASES
from swabd.log.topics import TOPIC_CYCLE, TOPIC_IMAGE, TOPIC_LOG, TOPIC_POSE

PERIOD_S = 0.008
START_NS = 1_700_000_000 * 1_000_000_000
IMAGE_EVERY = 25  # cycles: 5 Hz
SOFT_LIMIT_N = 0.35
HARD_LIMIT_N = 0.5
FAULT_REASON = "hard_force_limit"

PHASE_ORDER = list(PHASES)
#: (phase, cycles) of the nominal run: 4.2 s
NOMINAL = [
    ("idle", 25),
    ("prepare", 50),
    ("grip", 50),
    ("locate", 50),
    ("approach", 75),
    ("insert", 50),
    ("sample", 150),
    ("retract", 50),
    ("done", 25),
]
#: the fault variant: the spike at sample cycle 80 ends sampling
FAULT_AT_SAMPLE_CYCLE = 80
FAULTED = [
    *NOMINAL[:6],
    ("sample", FAULT_AT_SAMPLE_CYCLE + 1),
    ("safe_retract", 50),
    ("hold", 25),
]

_V = ("x", "y", "z")
CYCLE_FIELDS: list[str] = [
    "cycle", "time_s", "phase", "phase_index", "mode", "area", "step", "stroke", "event",
    "frame_new", "meas_status", "meas_x_px", "meas_y_px", "meas_r_px", "meas_area_px2",
    "meas_contrast", "meas_reason", "meas_frame_seq", "meas_capture_time_s", "frame_time_s",
    "reference_ready", "zero_x_px", "zero_y_px", "zero_r_px",
    "arm_x_m", "arm_y_m", "arm_z_m", "arm_rx_rad", "arm_ry_rad", "arm_rz_rad",
    "arm_vx_mps", "arm_vy_mps", "arm_vz_mps", "arm_enabled", "arm_time_s",
    "gripper_kpa", "sensor_kpa", "pump_time_s",
    "mouth_x_m", "mouth_y_m", "mouth_z_m", "mouth_ax", "mouth_ay", "mouth_az", "mouth_time_s",
    "deadline_misses", "link_fault",
    "blob_x_px", "blob_y_px", "blob_r_px", "blob_vx_px_s", "blob_vy_px_s", "blob_vr_px_s",
    "blob_valid", "blob_age_s", "blob_gated", "invalid_frames",
    "tactile_x_px", "tactile_y_px", "tactile_z_px", "force_x_n", "force_y_n", "force_z_n",
    "force_n", "force_over_range",
    *[f"target_tactile_{a}_px" for a in _V], *[f"f_offset_{a}_n" for a in _V],
    *[f"feedforward_{a}_mps" for a in _V], *[f"anchor_{a}_m" for a in _V], "integrate",
    "tip_x_m", "tip_y_m", "tip_z_m", *[f"virtual_force_{a}_n" for a in _V],
    *[f"avf_v{a}_mps" for a in _V], "avf_residual_n",
    *[f"avf_w{i}_{a}" for i in (1, 2, 3) for a in _V],
    "avf_weights_clamped", "avf_force_saturated",
    "cmd_x_m", "cmd_y_m", "cmd_z_m", "cmd_rx_rad", "cmd_ry_rad", "cmd_rz_rad",
    "cmd_vx_mps", "cmd_vy_mps", "cmd_vz_mps", "cmd_ax_mps2", "cmd_ay_mps2", "cmd_az_mps2",
    "cmd_finished", "cmd_error", "gripper_setpoint_kpa", "sensor_setpoint_kpa",
    "fault", "new_fault", "fault_code", "escalation", "backoff", "speed_limit_mps",
    "soft_limit_n", "hard_limit_n",
    "t_sense_us", "t_perceive_us", "t_decide_us", "t_guard_us", "t_smooth_us", "t_act_us",
    "t_record_us", "t_total_us", "dropped_records", "dropped_bytes",
]  # fmt: skip
_BOOL = {
    "frame_new", "reference_ready", "arm_enabled", "blob_valid", "blob_gated", "integrate",
    "avf_weights_clamped", "avf_force_saturated", "cmd_finished", "backoff",
}  # fmt: skip
_STR = {
    "phase", "mode", "area", "step", "event", "meas_status", "meas_reason", "force_over_range",
    "cmd_error", "fault", "new_fault", "fault_code", "escalation", "link_fault",
}  # fmt: skip
_INT = {
    "cycle", "phase_index", "stroke", "meas_frame_seq", "deadline_misses", "invalid_frames",
    "dropped_records", "dropped_bytes",
}  # fmt: skip

_TIME_SCHEMA = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
}
CYCLE_SCHEMA = {
    "title": "swabd.Cycle",
    "type": "object",
    "properties": {
        name: {
            "type": "boolean"
            if name in _BOOL
            else "string"
            if name in _STR
            else ["integer", "null"]
            if name in _INT
            else ["number", "null"]
        }
        for name in CYCLE_FIELDS
    },
}
IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "type": "object",
    "properties": {
        "timestamp": _TIME_SCHEMA,
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}
LOG_SCHEMA = {
    "title": "foxglove.Log",
    "type": "object",
    "properties": {
        "timestamp": _TIME_SCHEMA,
        "level": {"type": "integer"},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer"},
    },
}
_XYZ = {"type": "object", "properties": {a: {"type": "number"} for a in "xyz"}}
POSE_SCHEMA = {
    "title": "foxglove.PoseInFrame",
    "type": "object",
    "properties": {
        "timestamp": _TIME_SCHEMA,
        "frame_id": {"type": "string"},
        "pose": {
            "type": "object",
            "properties": {
                "position": _XYZ,
                "orientation": {
                    "type": "object",
                    "properties": {a: {"type": "number"} for a in "xyzw"},
                },
            },
        },
    },
}


@dataclass
class SyntheticLog:
    """What was written, for the tests to compare against."""

    path: Path
    counts: dict[str, int]
    phases: list[tuple[str, int]]  # (phase, cycles) in order
    duration_s: float  # first to last message
    peak_force_n: float
    mean_sample_force_n: float
    fault: str
    max_deadline_misses: int
    dropped_records: int
    dropped_bytes: int
    errors: list[str] = field(default_factory=list)  # ERROR log messages


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _jpegs(n: int = 4) -> list[str]:
    """A few small tactile-looking JPEG frames (base64), made with OpenCV if present."""
    frames = []
    yy, xx = np.mgrid[0:48, 0:64]
    for k in range(n):
        img = (90 + 60 * np.exp(-((xx - 32 - 3 * k) ** 2 + (yy - 24) ** 2) / 60.0)).astype(np.uint8)
        try:
            import cv2

            ok, buf = cv2.imencode(".jpg", img)
            data = buf.tobytes() if ok else b""
        except ImportError:  # a minimal valid-looking JPEG marker pair is enough for the tools
            data = b"\xff\xd8" + img.tobytes()[:256] + b"\xff\xd9"
        frames.append(base64.b64encode(data).decode("ascii"))
    return frames


def _quat(rx: float, ry: float, rz: float) -> dict[str, float]:
    """Rotation vector -> quaternion (x, y, z, w)."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        return {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    s = math.sin(angle / 2) / angle
    return {"x": rx * s, "y": ry * s, "z": rz * s, "w": math.cos(angle / 2)}


def _force_profile(phase: str, k: int, n: int, fault_spike: bool) -> float:
    """Contact force (N) at cycle k of a phase segment of n cycles."""
    if phase == "insert":
        return max(0.0, (k - 0.5 * n) / (0.5 * n)) * 0.2
    if phase == "sample":
        if fault_spike:
            return 0.55
        return 0.22 + 0.05 * math.sin(2 * math.pi * 1.5 * k * PERIOD_S)
    if phase in ("retract", "safe_retract"):
        return max(0.0, 0.2 * (1 - k / 10))
    return 0.0


def write_synthetic_log(
    path: str | Path,
    *,
    fault: bool = False,
    chunk_size: int = 1024 * 1024,
    finish: bool = True,
    recovered: bool = False,
    compression: str | None = None,
    library: str = "swabd-test-fixture",
) -> SyntheticLog:
    """Write the synthetic log to ``path`` and describe it.

    ``finish=False`` flushes the last chunk but writes no summary or footer (a file after
    SIGKILL); ``recovered=True`` adds a ``recovery`` metadata record; ``library`` is the
    header's (``swabd.log.recover`` writes "... (recovered by swabd)").
    ``compression``: "zstd", "lz4" or "none" (default: zstd if ``zstandard`` is installed).
    """
    path = Path(path)
    if compression is None:
        try:
            import zstandard  # noqa: F401

            compression = "zstd"
        except ImportError:
            compression = "none"
    comp = {
        "zstd": CompressionType.ZSTD,
        "lz4": CompressionType.LZ4,
        "none": CompressionType.NONE,
    }[compression]
    segments = FAULTED if fault else NOMINAL
    jpegs = _jpegs()
    counts = {TOPIC_CYCLE: 0, TOPIC_IMAGE: 0, TOPIC_LOG: 0, TOPIC_POSE: 0}
    forces: list[float] = []
    sample_forces: list[float] = []
    errors: list[str] = []
    max_misses = 0
    dropped = 0
    dropped_bytes = 0
    latched = ""
    with path.open("wb") as stream:
        writer = Writer(stream, chunk_size=chunk_size, compression=comp)
        writer.start(profile="", library=library)
        channels = {}
        for topic, schema in (
            (TOPIC_CYCLE, CYCLE_SCHEMA),
            (TOPIC_IMAGE, IMAGE_SCHEMA),
            (TOPIC_LOG, LOG_SCHEMA),
            (TOPIC_POSE, POSE_SCHEMA),
        ):
            sid = writer.register_schema(
                name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
            )
            channels[topic] = writer.register_channel(
                topic=topic, message_encoding="json", schema_id=sid
            )
        writer.add_metadata(
            "config", {"path": "config.toml", "toml": "[control]\nperiod_s = 0.008\n"}
        )
        writer.add_metadata("calibration", {"json": json.dumps({"gain": [1.0, 1.0, 1.0]})})
        writer.add_metadata(
            "software", {"swabd": "0.1.0", "python": "3.11", "numpy": np.__version__, "opencv": ""}
        )
        writer.add_metadata("host", {"hostname": "testhost", "platform": "linux"})
        writer.add_metadata(
            "session",
            {"command": "sim", "seed": "1", "episode": "0", "started_utc": "2023-11-14T22:13:20Z"},
        )
        if recovered:
            writer.add_metadata("recovery", {"source": "run.mcap", "chunks": "3"})

        def emit(topic: str, ns: int, seq: int, payload: dict[str, Any]) -> None:
            writer.add_message(
                channel_id=channels[topic],
                log_time=ns,
                publish_time=ns,
                sequence=seq,
                data=json.dumps(payload, separators=(",", ":"), allow_nan=False).encode(),
            )
            counts[topic] += 1

        def log_event(ns: int, seq: int, level: int, message: str) -> None:
            emit(
                TOPIC_LOG,
                ns,
                seq,
                {
                    "timestamp": _stamp(ns),
                    "level": level,
                    "message": message,
                    "name": "swabd",
                    "file": "swabd/control/cycle.py",
                    "line": 1,
                },
            )

        cycle = 0
        previous = None
        for phase, n in segments:
            for k in range(n):
                ns = START_NS + cycle * int(PERIOD_S * 1e9)
                t = cycle * PERIOD_S
                spike = fault and phase == "sample" and k == FAULT_AT_SAMPLE_CYCLE
                f = _force_profile(phase, k, n, spike)
                new_fault = ""
                if spike:
                    new_fault = latched = FAULT_REASON
                if phase != previous:
                    log_event(ns, cycle, 2, f"phase {previous or '-'} -> {phase}")
                    previous = phase
                if new_fault:
                    msg = f"fault {new_fault}: contact force {f:.2f} N > {HARD_LIMIT_N:.2f} N"
                    log_event(ns, cycle, 4, msg)
                    errors.append(msg)
                misses = 0
                if cycle == 300:
                    misses = 1
                if fault and 400 <= cycle < 403:
                    misses = cycle - 399
                if fault and cycle == 350:
                    dropped = 2
                    dropped_bytes = 2 * 921600  # two records each holding a 640x480 frame
                    log_event(ns, cycle, 3, "writer queue full: dropped 2 records")
                max_misses = max(max_misses, misses)
                forces.append(f)
                if phase == "sample":
                    sample_forces.append(f)
                in_contact = f > 0.0
                vz = 0.002 if phase in ("approach", "insert") else 0.0
                vz = -0.004 if phase in ("retract", "safe_retract") else vz
                vx = 0.003 * math.sin(2 * math.pi * 1.5 * t) if phase == "sample" else 0.0
                rec: dict[str, Any] = {}
                for name in CYCLE_FIELDS:
                    rec[name] = (
                        False
                        if name in _BOOL
                        else ""
                        if name in _STR
                        else 0
                        if name in _INT
                        else 0.0
                    )
                rec.update(
                    cycle=cycle,
                    time_s=round(t, 9),
                    phase=phase,
                    phase_index=PHASE_ORDER.index(phase),
                    mode="admittance" if phase == "sample" else "position",
                    area="left" if phase == "sample" else "",
                    step="stroke" if phase == "sample" else "",
                    stroke=k // 50 if phase == "sample" else 0,
                    frame_new=cycle % 2 == 0,
                    meas_status="contact" if in_contact else "no_contact",
                    meas_frame_seq=cycle // 2,
                    meas_capture_time_s=round(t - 0.004, 9),
                    frame_time_s=round(t - 0.004, 9),
                    reference_ready=phase not in ("idle", "prepare"),
                    zero_x_px=32.0,
                    zero_y_px=24.0,
                    zero_r_px=10.0,
                    arm_x_m=0.4,
                    arm_y_m=0.0,
                    arm_z_m=0.3 + 0.01 * t,
                    arm_vx_mps=vx,
                    arm_vz_mps=vz,
                    arm_enabled=phase != "idle",
                    arm_time_s=t,
                    gripper_kpa=0.0 if phase in ("idle", "prepare") else 19.0 - 0.2 * math.cos(t),
                    sensor_kpa=0.0 if phase == "idle" else -5.0 + 0.1 * math.sin(3 * t),
                    pump_time_s=t,
                    mouth_x_m=0.55 if phase != "idle" else None,
                    mouth_y_m=0.0 if phase != "idle" else None,
                    mouth_z_m=0.32 if phase != "idle" else None,
                    deadline_misses=misses,
                    link_fault="",
                    blob_valid=True,
                    tactile_x_px=32.0 + 20 * f,
                    tactile_y_px=24.0 - 10 * f,
                    tactile_z_px=10.0 + 8 * f,
                    force_x_n=0.3 * f,
                    force_y_n=0.1 * f,
                    force_z_n=math.sqrt(max(0.0, f * f - 0.1 * f * f)),
                    force_n=f,
                    target_tactile_x_px=32.0 + 4.4 if phase == "sample" else 32.0,
                    target_tactile_y_px=24.0 - 2.2 if phase == "sample" else 24.0,
                    target_tactile_z_px=10.0 + 1.76 if phase == "sample" else 10.0,
                    virtual_force_x_n=0.05 * math.sin(t) if in_contact else 0.0,
                    virtual_force_y_n=0.0,
                    virtual_force_z_n=0.2 - f if in_contact else 0.0,
                    avf_residual_n=None if not in_contact else 0.01,
                    cmd_vx_mps=vx,
                    cmd_vz_mps=vz,
                    gripper_setpoint_kpa=19.0,
                    sensor_setpoint_kpa=-5.0,
                    fault=latched,
                    new_fault=new_fault,
                    fault_code="force_hard" if new_fault else "",
                    escalation="",
                    speed_limit_mps=0.02,
                    soft_limit_n=SOFT_LIMIT_N,
                    hard_limit_n=HARD_LIMIT_N,
                    t_total_us=900.0 + (cycle % 7) * 10,
                    dropped_records=dropped,
                    dropped_bytes=dropped_bytes,
                )
                emit(TOPIC_CYCLE, ns, cycle, rec)
                pose = {
                    "timestamp": _stamp(ns),
                    "frame_id": "base",
                    "pose": {
                        "position": {"x": rec["arm_x_m"], "y": rec["arm_y_m"], "z": rec["arm_z_m"]},
                        "orientation": _quat(0.0, math.pi, 0.0),
                    },
                }
                emit(TOPIC_POSE, ns, cycle, pose)
                if cycle % IMAGE_EVERY == 0:
                    image = {
                        "timestamp": _stamp(ns),
                        "frame_id": "tactile_camera",
                        "data": jpegs[(cycle // IMAGE_EVERY) % len(jpegs)],
                        "format": "jpeg",
                    }
                    emit(TOPIC_IMAGE, ns, cycle, image)
                cycle += 1
        if finish:
            writer.finish()
        else:
            writer.flush()  # the last chunk reaches the disk, no summary, no footer
    total_cycles = sum(n for _, n in segments)
    return SyntheticLog(
        path=path,
        counts=counts,
        phases=list(segments),
        duration_s=(total_cycles - 1) * PERIOD_S,
        peak_force_n=max(forces),
        mean_sample_force_n=float(np.mean(sample_forces)),
        fault=FAULT_REASON if fault else "",
        max_deadline_misses=max_misses,
        dropped_records=dropped,
        dropped_bytes=dropped_bytes,
        errors=errors,
    )

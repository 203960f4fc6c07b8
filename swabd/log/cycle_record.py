"""One control cycle -> one flat `swabd.Cycle` message (docs/logging.md).

Flat numeric fields, so Foxglove can plot every one; units in the names; ``None`` (JSON
``null``) wherever a value is unknown or not finite. The record carries every input the cycle
consumed from perception's output onward (the blob measurement of a new frame, the reference
and zero-blob state, arm and pump samples, the mouth detection, the clock), so
``swabd log replay`` can run the same code again and compare.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from swabd.control.cycle import STAGES, CycleRecord
from swabd.control.sequencer import Phase
from swabd.core.faults import FaultCode

PHASES = tuple(phase.value for phase in Phase)
AXES = ("x", "y", "z")


def _num(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _code(code: FaultCode | None) -> str:
    return "" if code is None else code.value


def _vec(out: dict[str, Any], names: tuple[str, str, str], values: np.ndarray | None) -> None:
    if values is None:
        for name in names:
            out[name] = None
        return
    for name, value in zip(names, values.tolist(), strict=True):
        out[name] = value if math.isfinite(value) else None


def _names(prefix: str, suffix: str, axes: tuple[str, ...] = AXES) -> tuple[str, str, str]:
    a, b, c = (f"{prefix}{axis}{suffix}" for axis in axes)
    return a, b, c


#: the loop timing of a cycle that no real-time loop ran (the stepped simulation, a replay)
NO_TIMING = (math.nan, math.nan)


def cycle_message(
    r: CycleRecord,
    dropped_records: int,
    dropped_bytes: int,
    limits: tuple[float, float],
    timing: tuple[float, float] = NO_TIMING,
) -> dict:
    """The `swabd.Cycle` payload of one cycle (the writer's drop counts so far with it);
    ``timing``: the real-time loop's (this cycle's wake-up after its deadline, the previous
    cycle's whole body), s."""
    d, p = r.decision, r.percept
    out: dict[str, Any] = {
        "cycle": r.cycle,
        "time_s": r.time_s,
        "phase": d.phase.value,
        "phase_index": PHASES.index(d.phase.value),
        "mode": d.mode.value,
        "area": d.area,
        "step": d.step,
        "stroke": d.stroke,
        "event": d.event,
    }
    m = p.measurement
    out["frame_new"] = m is not None
    out["meas_status"] = m.status.value if m is not None else ""
    for key, attr in (
        ("meas_x_px", "x_px"),
        ("meas_y_px", "y_px"),
        ("meas_r_px", "r_px"),
        ("meas_area_px2", "area_px"),
        ("meas_contrast", "contrast"),
        ("meas_capture_time_s", "capture_time_s"),
    ):
        out[key] = _num(getattr(m, attr)) if m is not None else None
    out["meas_reason"] = m.reason if m is not None else ""
    out["meas_frame_seq"] = m.frame_sequence if m is not None else None
    out["frame_time_s"] = _num(p.frame_time_s)
    out["reference_ready"] = p.reference_ready
    zero = r.zero
    out["zero_x_px"] = zero.x_px if zero is not None else None
    out["zero_y_px"] = zero.y_px if zero is not None else None
    out["zero_r_px"] = zero.r_px if zero is not None else None
    arm = r.arm
    _vec(out, _names("arm_", "_m"), arm.position_m if arm is not None else None)
    _vec(out, _names("arm_r", "_rad"), arm.rotvec_rad if arm is not None else None)
    _vec(out, _names("arm_v", "_mps"), arm.velocity_mps if arm is not None else None)
    out["arm_enabled"] = arm.enabled if arm is not None else False
    out["arm_time_s"] = arm.capture_time_s if arm is not None else None
    pumps = r.pumps
    out["gripper_kpa"] = _num(pumps.gripper_kpa) if pumps is not None else None
    out["sensor_kpa"] = _num(pumps.sensor_kpa) if pumps is not None else None
    out["pump_time_s"] = pumps.capture_time_s if pumps is not None else None
    mouth = r.mouth
    _vec(out, _names("mouth_", "_m"), mouth.point_m if mouth is not None else None)
    _vec(out, _names("mouth_a", ""), mouth.axis if mouth is not None else None)
    out["mouth_time_s"] = mouth.capture_time_s if mouth is not None else None
    out["deadline_misses"] = r.deadline_misses
    out["link_fault"] = r.link_fault
    out["link_code"] = _code(r.link_code)
    out["reference_error"] = p.reference_error

    b = p.blob
    out.update(
        blob_x_px=_num(b.x_px),
        blob_y_px=_num(b.y_px),
        blob_r_px=_num(b.r_px),
        blob_vx_px_s=_num(b.vx_px_s),
        blob_vy_px_s=_num(b.vy_px_s),
        blob_vr_px_s=_num(b.vr_px_s),
        blob_valid=b.valid,
        blob_age_s=_num(b.measurement_age_s),
        blob_gated=b.gated,
        invalid_frames=p.invalid_frames,
    )
    _vec(out, _names("tactile_", "_px"), p.tactile_px)
    _vec(out, _names("force_", "_n"), p.force.force_n)
    out["force_n"] = _num(p.force.magnitude_n)
    out["force_over_range"] = p.force.over_range_axes

    _vec(out, _names("target_tactile_", "_px"), d.desired_tactile_px)
    _vec(out, _names("f_offset_", "_n"), d.force_offset_n)
    _vec(out, _names("feedforward_", "_mps"), d.feedforward_mps)
    _vec(out, _names("anchor_", "_m"), d.anchor_m)
    out["integrate"] = d.integrate
    _vec(out, _names("tip_", "_m"), r.tip_insertion_m)
    avf = r.avf
    _vec(out, _names("virtual_force_", "_n"), avf.virtual_force_n if avf is not None else None)
    _vec(out, _names("avf_v", "_mps"), avf.velocity_mps if avf is not None else None)
    out["avf_residual_n"] = _num(avf.residual) if avf is not None else None
    weights = avf.weights if avf is not None else None
    for i in range(3):
        names = _names(f"avf_w{i + 1}_", "")
        _vec(out, names, weights[i] if weights is not None else None)
    out["avf_weights_clamped"] = avf.weights_clamped if avf is not None else False
    out["avf_force_saturated"] = avf.force_saturated if avf is not None else False

    c = r.command
    _vec(out, _names("cmd_", "_m"), c.position_m)
    _vec(out, _names("cmd_r", "_rad"), c.rotvec_rad)
    _vec(out, _names("cmd_v", "_mps"), c.velocity_mps)
    _vec(out, _names("cmd_a", "_mps2"), c.acceleration_mps2)
    out["cmd_finished"] = c.finished
    out["cmd_error"] = c.error
    out["gripper_setpoint_kpa"] = d.gripper_kpa
    out["sensor_setpoint_kpa"] = d.sensor_kpa

    v = r.verdict
    out.update(
        fault=r.fault,
        latched_code=_code(r.fault_code),
        new_fault=v.fault,
        fault_code=_code(v.code),
        escalation=v.escalate,
        escalation_code=_code(v.escalate_code),
        backoff=v.backoff,
        speed_limit_mps=_num(v.speed_limit_mps),
        soft_limit_n=limits[0],
        hard_limit_n=limits[1],
    )
    for name, ns in zip(STAGES, r.stage_ns, strict=True):
        out[f"t_{name}_us"] = ns / 1e3
    out["t_total_us"] = sum(r.stage_ns) / 1e3
    out["t_late_us"] = _num(timing[0] * 1e6)
    out["t_prev_cycle_us"] = _num(timing[1] * 1e6)
    out["dropped_records"] = dropped_records
    out["dropped_bytes"] = dropped_bytes
    return out


def field_types(message: dict) -> dict[str, str]:
    """JSON-schema type names of a message's fields (numbers are nullable in the schema)."""
    types: dict[str, str] = {}
    for key, value in message.items():
        if isinstance(value, bool):
            types[key] = "boolean"
        elif isinstance(value, int):
            types[key] = "integer"
        elif isinstance(value, str):
            types[key] = "string"
        else:
            types[key] = "number"
    return types

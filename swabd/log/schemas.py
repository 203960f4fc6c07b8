"""JSON Schemas of the log's topics (docs/logging.md).

Foxglove's well-known schemas (``foxglove.CompressedImage``, ``foxglove.Log``,
``foxglove.PoseInFrame``) follow Foxglove's published JSON Schemas (timestamp ``{sec, nsec}``,
image ``data`` as a base64 string), so Foxglove shows them with its image, log and 3D panels.
``swabd.Cycle`` is one flat object built by :func:`flat_object_schema` from
:data:`CYCLE_FIELDS`, so every numeric field can be plotted.
"""

from __future__ import annotations

import json
from typing import Any

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

#: The field kinds :func:`flat_object_schema` accepts and the JSON type each allows. Numbers
#: (and integers) may be ``null`` (unknown, or non-finite before serialisation).
FIELD_TYPES: dict[str, Any] = {
    "number": ["number", "null"],
    "integer": ["integer", "null"],
    "boolean": "boolean",
    "string": "string",
}

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
    "required": ["sec", "nsec"],
}

COMPRESSED_IMAGE: dict[str, Any] = {
    "$schema": JSON_SCHEMA_DIALECT,
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of image"},
        "frame_id": {"type": "string", "description": "Frame of reference for the image"},
        "data": {
            "type": "string",
            "contentEncoding": "base64",
            "description": "Compressed image data",
        },
        "format": {"type": "string", "description": "Image format (jpeg, png, webp)"},
    },
    "required": ["timestamp", "frame_id", "data", "format"],
}

#: foxglove.LogLevel values, defined once (the writer's events, ``swabd log info``'s faults)
UNKNOWN, DEBUG, INFO, WARNING, ERROR, FATAL = 0, 1, 2, 3, 4, 5
LOG_LEVELS = {
    "UNKNOWN": UNKNOWN,
    "DEBUG": DEBUG,
    "INFO": INFO,
    "WARNING": WARNING,
    "ERROR": ERROR,
    "FATAL": FATAL,
}

LOG: dict[str, Any] = {
    "$schema": JSON_SCHEMA_DIALECT,
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of log message"},
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [{"title": name, "const": value} for name, value in LOG_LEVELS.items()],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}


def _vector(title: str, keys: str) -> dict[str, Any]:
    return {
        "title": title,
        "type": "object",
        "properties": {k: {"type": "number"} for k in keys},
        "required": list(keys),
    }


POSE_IN_FRAME: dict[str, Any] = {
    "$schema": JSON_SCHEMA_DIALECT,
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of pose"},
        "frame_id": {
            "type": "string",
            "description": "Frame of reference for pose position and orientation",
        },
        "pose": {
            "title": "foxglove.Pose",
            "type": "object",
            "properties": {
                "position": _vector("foxglove.Vector3", "xyz"),
                "orientation": _vector("foxglove.Quaternion", "xyzw"),
            },
            "required": ["position", "orientation"],
        },
    },
    "required": ["timestamp", "frame_id", "pose"],
}


def flat_object_schema(title: str, fields: dict[str, str]) -> dict[str, Any]:
    """A JSON Schema for a flat object: field name -> "number", "integer", "boolean", "string".

    Every field is required and no other field is allowed, so a record and its schema cannot
    drift apart unnoticed (the Node.js check validates every message against it).
    """
    properties: dict[str, Any] = {}
    for name, kind in fields.items():
        if kind not in FIELD_TYPES:
            raise ValueError(
                f"{title}.{name}: unknown field type {kind!r} (allowed: {', '.join(FIELD_TYPES)})"
            )
        properties[name] = {"type": FIELD_TYPES[kind]}
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": title,
        "type": "object",
        "properties": properties,
        "required": list(fields),
        "additionalProperties": False,
    }


def _fields(kind: str, names: str) -> dict[str, str]:
    return dict.fromkeys(names.split(), kind)


def _xyz(pattern: str) -> str:
    return " ".join(pattern.format(a) for a in "xyz")


#: ``swabd.Cycle``'s fields as docs/logging.md lists them (the cycle owner may adjust this).
CYCLE_FIELDS: dict[str, str] = {
    # identity and task
    "cycle": "integer",
    "time_s": "number",
    "phase": "string",
    "phase_index": "integer",
    "mode": "string",
    "area": "string",
    "step": "string",
    "stroke": "integer",
    "event": "string",
    # inputs: the newest tactile measurement
    "frame_new": "boolean",
    "meas_status": "string",
    **_fields("number", "meas_x_px meas_y_px meas_r_px meas_area_px2 meas_contrast"),
    "meas_reason": "string",
    "meas_frame_seq": "integer",
    **_fields("number", "meas_capture_time_s frame_time_s"),
    "reference_ready": "boolean",
    **_fields("number", "zero_x_px zero_y_px zero_r_px"),
    # inputs: arm, pumps, mouth detection
    **_fields("number", _xyz("arm_{}_m") + " " + _xyz("arm_r{}_rad") + " " + _xyz("arm_v{}_mps")),
    "arm_enabled": "boolean",
    **_fields("number", "arm_time_s gripper_kpa sensor_kpa pump_time_s"),
    **_fields("number", _xyz("mouth_{}_m") + " " + _xyz("mouth_a{}") + " mouth_time_s"),
    "deadline_misses": "integer",
    "link_fault": "string",
    "link_code": "string",
    "reference_error": "string",
    # perception
    **_fields("number", "blob_x_px blob_y_px blob_r_px blob_vx_px_s blob_vy_px_s blob_vr_px_s"),
    "blob_valid": "boolean",
    "blob_age_s": "number",
    "blob_gated": "boolean",
    "invalid_frames": "integer",
    **_fields("number", _xyz("tactile_{}_px") + " " + _xyz("force_{}_n") + " force_n"),
    "force_over_range": "string",
    # decision and control
    **_fields(
        "number",
        " ".join(
            _xyz(p)
            for p in ("target_tactile_{}_px", "f_offset_{}_n", "feedforward_{}_mps", "anchor_{}_m")
        ),
    ),
    "integrate": "boolean",
    **_fields(
        "number",
        " ".join(_xyz(p) for p in ("tip_{}_m", "virtual_force_{}_n", "avf_v{}_mps"))
        + " avf_residual_n "
        + " ".join(f"avf_w{i}_{a}" for i in (1, 2, 3) for a in "xyz"),
    ),
    "avf_weights_clamped": "boolean",
    "avf_force_saturated": "boolean",
    # command
    **_fields(
        "number",
        " ".join(_xyz(p) for p in ("cmd_{}_m", "cmd_r{}_rad", "cmd_v{}_mps", "cmd_a{}_mps2")),
    ),
    "cmd_finished": "boolean",
    "cmd_error": "string",
    **_fields("number", "gripper_setpoint_kpa sensor_setpoint_kpa"),
    # safety
    "fault": "string",
    "latched_code": "string",
    "new_fault": "string",
    "fault_code": "string",
    "escalation": "string",
    "escalation_code": "string",
    "backoff": "boolean",
    **_fields("number", "speed_limit_mps soft_limit_n hard_limit_n"),
    # accounting
    **_fields(
        "number",
        "t_sense_us t_perceive_us t_decide_us t_guard_us t_smooth_us t_act_us t_record_us"
        " t_total_us t_late_us t_prev_cycle_us",
    ),
    "dropped_records": "integer",
    "dropped_bytes": "integer",
}


def schema_bytes(schema: dict[str, Any]) -> bytes:
    """The schema as the bytes stored in the MCAP Schema record (``encoding = "jsonschema"``)."""
    return json.dumps(schema, separators=(",", ":")).encode()


#: A lossless tactile frame (``/swabd/tactile_frame``): the camera's sequence number and
#: capture time on the cycle's clock, exactly as perception saw them, and the PNG bytes.
TACTILE_FRAME: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "swabd.TactileFrame",
    "type": "object",
    "properties": {
        "sequence": {"type": "integer"},
        "capture_time_s": {"type": "number"},
        "format": {"type": "string", "enum": ["png"]},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
    "required": ["sequence", "capture_time_s", "format", "data"],
    "additionalProperties": False,
}


#: ``swabd.Input`` (``/swabd/input``): one call the daemon made on the cycle outside its step,
#: logged so ``swabd log replay`` makes the same call before the same cycle. ``cycle``: the
#: index of the cycle it precedes; ``call``: standby, latch, start, abort, reset, sigterm,
#: owner_fault, arm_reset; ``result``: "" accepted, else the refusal; for a start, the capture
#: times of the samples its freshness check read (null: none).
INPUT_FIELDS: dict[str, str] = {
    "cycle": "integer",
    "time_s": "number",
    "call": "string",
    "mode": "string",
    "reason": "string",
    "code": "string",
    "result": "string",
    "arm_time_s": "number",
    "pump_time_s": "number",
    "frame_time_s": "number",
}
INPUT = flat_object_schema("swabd.Input", INPUT_FIELDS)

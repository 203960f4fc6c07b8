"""The cycle-record fields the loopback scoring and the stall analysis read from a log."""

from __future__ import annotations

#: the cycle-record fields the scoring reads (a long log is held as small tuples only)
FIELDS = (
    "time_s",
    "phase",
    "step",
    "area",
    "stroke",
    "fault",
    "latched_code",
    "force_x_n",
    "force_y_n",
    "force_z_n",
    "force_n",
    "meas_status",
    "meas_x_px",
    "meas_y_px",
    "meas_capture_time_s",
    "t_total_us",
    "deadline_misses",
    "dropped_records",
    "fault_code",
    "escalation",
    "escalation_code",
    "arm_x_m",
    "arm_y_m",
    "arm_z_m",
    "arm_time_s",
    "tip_z_m",
    "pump_time_s",
    "gripper_kpa",
    "sensor_kpa",
    "gripper_setpoint_kpa",
    "sensor_setpoint_kpa",
)
#: a field's position in a record of :func:`read_cycles`
FIELD_INDEX = {name: i for i, name in enumerate(FIELDS)}

"""protocols/piper.py: byte layouts against hand-computed frames, clipping, DLC checks."""

from __future__ import annotations

import dataclasses
import math
import re
import struct

import can
import numpy as np
import pytest

from protocols import piper as pp
from swabd.core.transforms import matrix_to_rotvec, rotvec_to_matrix

# x 0.25 m = 250000 um, y -1 mm = -1000, z 0.3 m = 300000; rx 90 deg = 90000 mdeg,
# ry -45 deg = -45000, rz 10.5 deg = 10500; int32 big-endian (two's complement).
KNOWN = pp.EndPose(0.25, -0.001, 0.3, math.radians(90), math.radians(-45), math.radians(10.5))
KNOWN_BYTES = (
    bytes.fromhex("0003D090FFFFFC18"),
    bytes.fromhex("000493E000015F90"),
    bytes.fromhex("FFFF503800002904"),
)


def frame(arb: int, data: bytes, **kw: object) -> can.Message:
    return can.Message(arbitration_id=arb, is_extended_id=False, data=data, **kw)


def test_end_pose_ctrl_bytes_match_hand_computed_frames():
    frames = pp.pack_end_pose_ctrl(KNOWN)
    assert [f.arbitration_id for f in frames] == [0x152, 0x153, 0x154]
    assert [bytes(f.data) for f in frames] == list(KNOWN_BYTES)
    assert all(f.dlc == 8 and not f.is_extended_id for f in frames)


def test_end_pose_feedback_round_trip():
    frames = pp.pack_end_pose_feedback(KNOWN)
    assert [f.arbitration_id for f in frames] == [0x2A2, 0x2A3, 0x2A4]
    assert [bytes(f.data) for f in frames] == list(KNOWN_BYTES)
    values = []
    for i, f in enumerate(frames):
        index, a, b = pp.unpack_end_pose_part(f, pp.END_POSE_FEEDBACK_IDS)
        assert index == i
        values += [a, b]
    expected = [KNOWN.x_m, KNOWN.y_m, KNOWN.z_m, KNOWN.rx_rad, KNOWN.ry_rad, KNOWN.rz_rad]
    assert values == pytest.approx(expected, abs=1e-9)


def test_pose_fields_are_clipped_and_angles_wrapped():
    raw = pp.end_pose_to_raw(pp.EndPose(1e4, -1e4, 0.0, math.radians(200), 0.0, math.radians(-190)))
    assert raw[0] == 2**31 - 1 and raw[1] == -(2**31)
    assert raw[3] == -160_000  # 200 deg wraps to -160 deg
    assert raw[5] == 170_000
    assert all(-180_000 <= a <= 180_000 for a in raw[3:])
    with pytest.raises(ValueError, match="not finite"):
        pp.pack_end_pose_ctrl(pp.EndPose(math.nan, 0, 0, 0, 0, 0))


def test_motion_ctrl_2_bytes_and_clipping():
    msg = pp.pack_motion_ctrl_2(pp.MotionCtrl2(pp.CTRL_MODE_CAN, pp.MOVE_P, 50))
    assert msg.arbitration_id == 0x151
    assert bytes(msg.data) == bytes.fromhex("0100320000000000")
    assert pp.pack_motion_ctrl_2(pp.MotionCtrl2(1, pp.MOVE_L, 150)).data[2] == 100
    assert pp.pack_motion_ctrl_2(pp.MotionCtrl2(1, pp.MOVE_L, -5)).data[2] == 0
    assert pp.unpack_motion_ctrl_2(msg) == pp.MotionCtrl2(1, 0, 50, 0, 0, 0)
    with pytest.raises(ValueError, match="move_mode"):
        pp.pack_motion_ctrl_2(pp.MotionCtrl2(1, 0x09, 50))
    with pytest.raises(ValueError, match="ctrl_mode"):
        pp.pack_motion_ctrl_2(pp.MotionCtrl2(0x02, 0, 50))


def test_enable_disable_and_emergency_stop_bytes():
    assert bytes(pp.pack_motor_enable(True).data) == bytes.fromhex("0702000000000000")
    assert bytes(pp.pack_motor_enable(False).data) == bytes.fromhex("0701000000000000")
    assert pp.pack_motor_enable(True).arbitration_id == 0x471
    assert pp.unpack_motor_enable(pp.pack_motor_enable(False)) == (7, False)
    stop = pp.pack_motion_ctrl_1(pp.EMERGENCY_STOP)
    assert stop.arbitration_id == 0x150 and bytes(stop.data) == bytes.fromhex("0100000000000000")
    assert pp.unpack_motion_ctrl_1(pp.pack_motion_ctrl_1(pp.EMERGENCY_RESUME)) == 0x02
    with pytest.raises(ValueError):
        pp.pack_motion_ctrl_1(0x03)
    with pytest.raises(pp.FrameError, match="enable flag"):
        pp.unpack_motor_enable(frame(0x471, bytes.fromhex("0703000000000000")))


def test_arm_status_and_driver_info_layouts():
    s = pp.ArmStatus(0x01, 0x07, 0x00, 0, 1, 0, 0x0102)
    msg = pp.pack_arm_status(s)
    assert msg.arbitration_id == 0x2A1
    assert bytes(msg.data) == bytes.fromhex("0107000001000102")
    assert pp.unpack_arm_status(msg) == s
    d = pp.DriverLowSpeed(3, 240, -5, 30, pp.FOC_DRIVER_ENABLED_BIT, 1500)
    m = pp.pack_driver_low_speed(d)
    assert m.arbitration_id == 0x263
    assert bytes(m.data) == bytes.fromhex("00F0FFFB1E4005DC")
    assert pp.unpack_driver_low_speed(m) == d and d.enabled


@pytest.mark.parametrize(
    "msg",
    [
        frame(0x2A2, bytes(7)),  # short
        frame(0x2A2, bytes(8), dlc=7),  # DLC disagrees with the payload
        can.Message(arbitration_id=0x2A2, is_extended_id=True, data=bytes(8)),
        frame(0x2A2, b"", is_remote_frame=True, dlc=8),
    ],
)
def test_unpack_rejects_anything_but_a_standard_8_byte_data_frame(msg):
    with pytest.raises(pp.FrameError):
        pp.unpack_end_pose_part(msg, pp.END_POSE_FEEDBACK_IDS)


def test_unpack_rejects_wrong_id():
    with pytest.raises(pp.FrameError, match="expected"):
        pp.unpack_arm_status(frame(0x2A2, bytes(8)))


def test_euler_convention_is_rz_ry_rx_and_round_trips():
    # a pure RX is a rotation about the base x axis; R = Rz Ry Rx
    r = np.array(pp.euler_to_matrix(0.3, 0.0, 0.0))
    assert r == pytest.approx(rotvec_to_matrix(np.array([0.3, 0.0, 0.0])))
    composed = (
        rotvec_to_matrix(np.array([0, 0, 0.7]))
        @ rotvec_to_matrix(np.array([0, -0.4, 0]))
        @ rotvec_to_matrix(np.array([0.2, 0, 0]))
    )
    assert np.array(pp.euler_to_matrix(0.2, -0.4, 0.7)) == pytest.approx(composed)
    rng = np.random.default_rng(1)
    for _ in range(200):
        rv = rng.normal(size=3)
        m = rotvec_to_matrix(rv)
        back = np.array(pp.euler_to_matrix(*pp.matrix_to_euler(m)))
        assert back == pytest.approx(m, abs=1e-9)
    # gimbal lock: ry = +-90 deg still round-trips
    for ry in (math.pi / 2, -math.pi / 2):
        m = np.array(pp.euler_to_matrix(0.5, ry, 0.0))
        assert np.array(pp.euler_to_matrix(*pp.matrix_to_euler(m))) == pytest.approx(m, abs=1e-9)
    # the simulator's home orientation survives rotvec -> Euler -> wire -> Euler -> rotvec
    home = np.array([1.2091995761561452] * 3)
    e = pp.matrix_to_euler(rotvec_to_matrix(home))
    parts = pp.pack_end_pose_ctrl(pp.EndPose(0.0, 0.0, 0.0, *e))
    _, _, rx = pp.unpack_end_pose_part(parts[1], pp.END_POSE_CTRL_IDS)
    _, ry, rz = pp.unpack_end_pose_part(parts[2], pp.END_POSE_CTRL_IDS)
    back = matrix_to_rotvec(np.array(pp.euler_to_matrix(rx, ry, rz)))
    assert back == pytest.approx(home, abs=1e-4)  # 0.001 deg resolution


@pytest.mark.parametrize(
    ("arb", "a", "b", "named"),
    [
        (0x2A2, 1_200_000, 0, "0x2A2 x = 1.200000 m"),
        (0x2A2, 0, -1_000_001, "0x2A2 y = -1.000001 m"),
        (0x2A3, 2**31 - 1, 0, "0x2A3 z = 2147.483647 m"),
        (0x2A3, 300_000, 400_000, "0x2A3 rx = 400.000 deg"),
        (0x2A4, -361_001, 0, "0x2A4 ry = -361.001 deg"),
        (0x2A4, 0, -(2**31), "0x2A4 rz = -2147483.648 deg"),
    ],
)
def test_implausible_end_pose_feedback_is_refused_with_its_field(arb, a, b, named):
    """Issue 12 item 12: the SDK's own filter (|x|, |y|, |z| > 1 m, |angle| > 361 deg)."""
    msg = frame(arb, struct.pack(">ii", a, b))
    with pytest.raises(pp.ImplausibleFeedbackError, match=re.escape(named)):
        pp.unpack_end_pose_feedback_part(msg)
    # the control side's decoder (the emulator's) does not judge: targets are clipped at packing
    assert pp.unpack_end_pose_part(msg, pp.END_POSE_FEEDBACK_IDS)[0] == arb - 0x2A2


def test_plausible_end_pose_feedback_limits_are_exclusive():
    at = [(0x2A2, 1_000_000, -1_000_000), (0x2A3, -1_000_000, 361_000), (0x2A4, -361_000, 361_000)]
    values = [
        pp.unpack_end_pose_feedback_part(frame(i, struct.pack(">ii", a, b))) for i, a, b in at
    ]
    assert [v[0] for v in values] == [0, 1, 2]
    assert values[0][1:] == pytest.approx((1.0, -1.0))
    assert values[2][1:] == pytest.approx((math.radians(-361), math.radians(361)))
    with pytest.raises(pp.FrameError):  # a malformed frame stays a FrameError
        pp.unpack_end_pose_feedback_part(frame(0x2A2, bytes(4)))


def test_packing_a_held_orientation_again_gives_the_same_frames() -> None:
    """_pack_pose reuses the last angles' wire integers (a stream holds its orientation): the
    frames equal those packed from scratch, for targets and feedback alternating, and a
    non-finite angle after a cached one is still refused."""
    poses = [
        pp.EndPose(0.25 + 1e-4 * k, -0.01 * k, 0.3, 1.0 + (k // 3) * 0.1, -0.5, 3.2)
        for k in range(9)
    ]
    for pose in poses:
        for pack, ids in (
            (pp.pack_end_pose_ctrl, pp.END_POSE_CTRL_IDS),
            (pp.pack_end_pose_feedback, pp.END_POSE_FEEDBACK_IDS),
        ):
            x, y, z, rx, ry, rz = pp.end_pose_to_raw(pose)
            expected = [struct.pack(">ii", *pair) for pair in ((x, y), (z, rx), (ry, rz))]
            frames = pack(pose)
            assert [m.arbitration_id for m in frames] == list(ids)
            assert [bytes(m.data) for m in frames] == expected
    with pytest.raises(ValueError, match="rx_rad"):
        pp.pack_end_pose_ctrl(dataclasses.replace(poses[-1], rx_rad=math.nan))

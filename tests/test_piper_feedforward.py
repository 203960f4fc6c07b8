"""The velocity feed-forward of the Piper driver's target stream ([arm] follower_lag_s) and the
bench that measures the lag it compensates (`swabd bench arm-lag`), on the stepped driver
against the simulated Piper controller: what is sent passes every target's checks, a stop holds
the measured pose without a lead, and the bench finds the controller's lag from the feedback."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest

from drivers.piper import PiperArm, _clip1, _max1, _min1
from hal_sim.patient import nominal_patient
from hal_sim.world import SimWorld
from protocols import piper as pp
from swabd.app.bench import bench_arm_lag
from swabd.app.registry import load
from swabd.evaluation.simulate import attach_stepped_piper

from .conftest import ROOT

CONFIG = load(ROOT / "config.toml")
CYCLE_S = CONFIG.cycle.period_s
LAG_S = CONFIG.arm.follower_lag_s


def _armed(config=CONFIG) -> tuple[SimWorld, PiperArm, list[np.ndarray]]:
    """An enabled stepped driver on the simulated Piper, and the positions it sends (decoded
    from its 0x152-0x153 frames, as the arm reads them: 1 um)."""
    world = SimWorld(config.sim, nominal_patient(config.sim), np.random.default_rng(3))
    link, arm = attach_stepped_piper(world, config.arm)
    sent: list[np.ndarray] = []
    parts: list[float] = []
    send = link.host_send

    def host_send(msg: can.Message) -> None:
        if msg.arbitration_id in pp.END_POSE_CTRL_IDS:
            index, a, b = pp.unpack_end_pose_part(msg, pp.END_POSE_CTRL_IDS)
            parts[:] = [a, b] if index == 0 else [*parts, a, b]
            if index == 2:
                sent.append(np.array(parts[:3]))
        send(msg)

    link.host_send = host_send  # type: ignore[method-assign]  # the host bus looks it up per frame
    arm.open()
    arm.activate()
    world.advance(0.1)
    arm.enable()
    world.advance(0.3)
    state = arm.state()
    assert state is not None and state.enabled
    return world, arm, sent


def _cycle(world: SimWorld, arm: PiperArm, command) -> None:
    command()
    world.advance(world.time_s + CYCLE_S)


def test_the_target_sent_leads_the_integrated_one_by_the_velocity_times_the_lag() -> None:
    assert pytest.approx(1.0 / CONFIG.sim.arm.pose_gain_per_s) == LAG_S  # its stated source
    world, arm, sent = _armed()
    v = np.array([0.0, 0.02, -0.01])
    start = arm.state()
    assert start is not None
    _cycle(world, arm, lambda: arm.command_velocity(np.zeros(3)))
    origin = sent[-1]
    for _ in range(20):
        _cycle(world, arm, lambda: arm.command_velocity(v))
    integrated = origin + v * 20 * CYCLE_S
    np.testing.assert_allclose(sent[-1], integrated + v * LAG_S, atol=2e-6)
    # velocity 0 (the end of a stop's ramp): the lead is gone, the integration goes on from
    # the unled target
    _cycle(world, arm, lambda: arm.command_velocity(np.zeros(3)))
    np.testing.assert_allclose(sent[-1], integrated, atol=2e-6)
    # and a smaller velocity, a smaller lead (it vanishes with the ramp)
    _cycle(world, arm, lambda: arm.command_velocity(0.5 * v))
    np.testing.assert_allclose(sent[-1], integrated + 0.5 * v * (CYCLE_S + LAG_S), atol=2e-6)


def test_from_a_pose_stream_the_velocity_stream_goes_on_without_a_jump() -> None:
    """A pose stream (no lead) moving at v, then velocity commands at v: the target sent
    moves on by v x dt, not by v x (dt + lag) (a jolt forward of v x lag = 2.5 mm here; the
    arm, v x lag behind the unled pose, is where the led stream's integration starts)."""
    world, arm, sent = _armed()
    state = arm.state()
    assert state is not None
    p, r = state.position_m.copy(), state.rotvec_rad.copy()
    v = np.array([0.05, 0.0, 0.0])
    for k in range(1, 30):
        _cycle(world, arm, lambda k=k: arm.command_pose(p + v * k * CYCLE_S, r))
    last = sent[-1]
    for _ in range(3):
        _cycle(world, arm, lambda: arm.command_velocity(v))
        np.testing.assert_allclose(sent[-1] - last, v * CYCLE_S, atol=2e-6)
        last = sent[-1]


def test_the_lead_target_passes_the_workspace_clip() -> None:
    """Streaming up towards the workspace's top: no target sent is above it, the lead
    included (the integrated target reaches the edge; the lead would pass it)."""
    top = CONFIG.arm.workspace_max_m[2]
    world, arm, sent = _armed()
    state = arm.state()
    assert state is not None
    gap = top - float(state.position_m[2])
    v = np.array([0.0, 0.0, 0.1])
    for _ in range(int(gap / (0.1 * CYCLE_S)) + 60):
        _cycle(world, arm, lambda: arm.command_velocity(v))
        assert sent[-1][2] <= top + 1e-6, sent[-1]
    assert sent[-1][2] == pytest.approx(top, abs=1e-6)  # it got there, not short of it


def test_the_lead_target_stays_within_max_target_lead_of_the_measured_arm() -> None:
    """An arm that does not follow (stuck: its limits at zero): the targets sent, lead
    included, never get further than max_target_lead_m from the measured TCP."""
    world, arm, sent = _armed()
    world.arm.set_limits(0.0, 0.0)  # the model stops where it is
    v = np.array([0.15, 0.0, 0.0])
    for _ in range(40):
        state = arm.state()  # what the driver measures when it sends
        assert state is not None
        _cycle(world, arm, lambda: arm.command_velocity(v))
        lead = float(np.linalg.norm(sent[-1] - state.position_m))
        assert lead <= CONFIG.arm.max_target_lead_m + 2e-6, lead
    assert lead == pytest.approx(CONFIG.arm.max_target_lead_m, abs=2e-6)


def test_a_stop_holds_the_measured_pose_not_a_lead_target() -> None:
    world, arm, sent = _armed()
    v = np.array([0.05, 0.0, 0.0])
    for _ in range(30):
        _cycle(world, arm, lambda: arm.command_velocity(v))
    assert sent[-1][0] - arm.state().position_m[0] > 0.05 * LAG_S  # led while moving
    arm.stop()
    state = arm.state()
    assert state is not None
    np.testing.assert_allclose(sent[-1], state.position_m, atol=1e-6)


def test_the_bench_finds_the_controllers_lag_and_the_lead_cuts_the_ramp_error() -> None:
    """`swabd bench arm-lag` against the simulated Piper: from the commands and the measured
    poses only, the follower's lag is its P-law's 1 / gain (50 ms) within 5 ms, with the lead
    off and on; with the lead the ramp's steady error falls to under a third."""
    expected_s = 1.0 / CONFIG.sim.arm.pose_gain_per_s
    off = bench_arm_lag(CONFIG.replace("arm", follower_lag_s=0.0))
    on = bench_arm_lag(CONFIG)
    assert off.follower_lag_s == pytest.approx(expected_s, abs=0.005)
    assert on.follower_lag_s == pytest.approx(expected_s, abs=0.005)
    assert on.lead_s == LAG_S
    assert 0.0 < on.ramp_error_m < off.ramp_error_m / 3.0, (on.ramp_error_m, off.ramp_error_m)
    assert off.ramp_lag_s - on.ramp_lag_s == pytest.approx(LAG_S, abs=0.002)


def test_the_float_clips_give_numpys_answers_ties_and_nan_included() -> None:
    """The streamed targets are clipped in plain floats: numpy's clip/minimum/maximum exactly
    (which of two equal zeros, NaN propagating), so a target is the one numpy computed."""
    values = (0.0, -0.0, 0.25, -0.25, 1.0, math.nan, math.inf, -math.inf)

    def same(a: float, b: float) -> bool:
        return (math.isnan(a) and math.isnan(b)) or (
            a == b and math.copysign(1.0, a) == math.copysign(1.0, b)
        )

    for a in values:
        for b in values:
            assert same(_min1(a, b), float(np.minimum(np.array([a]), np.array([b]))[0]))
            assert same(_max1(a, b), float(np.maximum(np.array([a]), np.array([b]))[0]))
            for c in values:
                expected = float(np.clip(np.array([a]), np.array([b]), np.array([c]))[0])
                assert same(_clip1(a, b, c), expected), (a, b, c)

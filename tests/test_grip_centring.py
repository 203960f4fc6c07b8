"""GRIP centres the swab with the grip calibration: release, shift the open gripper, regrip."""

from __future__ import annotations

import math

import numpy as np

from swabd.app.registry import load
from swabd.calibration.files import load_force
from swabd.control.sequencer import GripCentring, Mode, Phase, Sequencer, TaskMode
from swabd.evaluation.simulate import Episode
from swabd.sensing.perception import Capture

from .conftest import ROOT
from .test_sequencer import Script, settings  # noqa: F401  (fixture)

CENTRING = GripCentring(
    shift_for_offset_mm=lambda du, dv: np.array([du, dv]) / 6.0,  # 6 px per mm, no rotation
    tolerance_px=3.0,
    max_attempts=3,
    max_shift_mm=5.0,
)


def gripped(
    script: Script, offset_px: tuple[float, float], mode: TaskMode = TaskMode.SAMPLING
) -> None:
    """Through PREPARE; GRIP settled with a zero blob ``offset_px`` from the centre."""
    script.seq.start(mode)
    script.state.update(sensor_kpa=-5.0)
    script.run_until(Phase.PREPARE, 0.1)
    script.run(40)
    script.state.update(reference_ready=True)
    script.run_until(Phase.GRIP)
    script.state.update(gripper_kpa=19.0)
    script.run(40)
    zero(script, offset_px)


def zero(script: Script, offset_px: tuple[float, float]) -> None:
    script.state.update(
        zero_ready=True,
        zero_offset_px=offset_px,
        zero_centre_offset_px=math.hypot(*offset_px),
        force_tool_n=np.zeros(3),
    )


def test_an_off_centre_swab_is_released_shifted_and_regripped(settings) -> None:  # noqa: F811
    script = Script(settings)
    script.seq = Sequencer(settings, lambda axis, f: 100.0 * f, CENTRING)
    gripped(script, (12.0, -6.0))
    release = script.run()
    assert release.gripper_kpa == 0.0 and release.capture is Capture.RELEASE
    assert release.mode is Mode.STOP and "regrip 1" in release.event
    script.state.update(gripper_kpa=0.5, zero_ready=False)  # let go: no zero blob now
    shift = script.run(30)  # below regrip_release_kpa for settle_s: the open gripper moves
    assert shift.mode is Mode.POSITION and shift.gripper_kpa == 0.0
    start = np.array([0.2, 0.0, 0.3])  # the scripted arm (tool frame = world here)
    assert np.allclose(shift.pose_target_m, start + np.array([2.0, -1.0, 0.0]) * 1e-3)
    assert shift.speed_limit_mps <= settings.regrip_speed_mps
    assert script.seq.moving  # the supervisor watches this move (tracking, deadlines)
    script.state.update(
        motion_finished=True,
        motion_target_m=shift.pose_target_m,
        arm_position_m=shift.pose_target_m,
    )
    regrip = script.run()
    assert regrip.gripper_kpa == settings.gripper_kpa and not script.seq.moving
    script.state.update(gripper_kpa=19.0)
    assert script.run(30).capture is Capture.ZERO  # settled again: a new zero blob
    zero(script, (1.0, 0.5))
    script.run_until(Phase.LOCATE, 0.5)
    assert script.seq.regrips == 1 and script.seq.fault_reason == ""


def test_after_the_last_attempt_the_offset_limit_decides(settings) -> None:  # noqa: F811
    script = Script(settings)
    script.seq = Sequencer(settings, lambda axis, f: 100.0 * f, CENTRING)
    script.seq.regrips = CENTRING.max_attempts - 1  # as if the earlier grips were spent
    gripped(script, (5.0, 0.0))  # not centred, but well inside max_zero_centre_offset_px
    script.run_until(Phase.LOCATE, 0.5)
    without = Script(settings)  # no grip calibration: never regrips
    gripped(without, (12.0, 0.0))
    without.run_until(Phase.LOCATE, 0.5)
    assert without.seq.regrips == 0


def test_a_simulated_sampling_centres_its_swab() -> None:
    """The simulated world: the holder keeps the swab while the open gripper moves; the regrip
    seats it shifted by the move (gain and scatter of [sim.rig])."""
    config = load(ROOT / "config.toml")
    episode = Episode(config, load_force(config), 1, 2)  # seated 6.9 px off-centre
    result = episode.run()
    # the centred swab samples: the first wall's strokes all count. (The whole sampling's
    # success is `swabd sim`'s figure: this episode's right wall now ends in the rear end
    # lifting off the film, a stroke's friction pulling the tip out against the 0.02 N
    # preload, docs/simulator.md "Patient motion" - not the centring's doing.)
    assert result.area_strokes.get("left") == config.sequencer.strokes_per_area, result
    assert episode.world.regrips >= 1 and episode.cycle.sequencer.regrips >= 1
    zero = episode.cycle.perception.zero
    centre = config.tactile.sensing_centre_px
    residual = math.hypot(zero.x_px - centre[0], zero.y_px - centre[1])
    assert residual <= config.calibration.grip.tolerance_px

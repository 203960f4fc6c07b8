"""hal_sim physics: gripper law, film/blob, tissue contact equilibrium, friction, patients, rig."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from hal_sim.dynamics import ArmModel
from hal_sim.patient import Patient, nominal_patient, random_patient
from hal_sim.renderer import TactileRenderer
from hal_sim.rig import CalibrationRig
from hal_sim.settings import SimSettings
from hal_sim.swab import SensorOptics, SwabMechanics
from hal_sim.world import SimWorld
from swabd.core.config import ConfigError, parse_section
from swabd.core.transforms import rotvec_to_matrix

CONFIG = Path(__file__).resolve().parents[1] / "config.toml"


@pytest.fixture(scope="module")
def settings() -> SimSettings:
    raw = tomllib.loads(CONFIG.read_text(encoding="utf-8"))
    return parse_section(SimSettings, raw["sim"], "sim")


def quiet_patient(settings: SimSettings, **changes: object) -> Patient:
    """The nominal patient without blob jitter or drift (exact geometry checks)."""
    base = dataclasses.replace(
        nominal_patient(settings), sensor_noise_factor=0.0, sensor_drift_factor=0.0
    )
    return dataclasses.replace(base, **changes)


def gripped_world(settings: SimSettings, patient: Patient, seed: int = 1) -> SimWorld:
    """A world with the gripper at 19 kPa, the film under vacuum, the arm enabled."""
    world = SimWorld(settings, patient, np.random.default_rng(seed))
    world.pumps.queue(0.0, 19.0, -5.0)
    world.arm.queue(0.0, "enable", None)
    world.advance(3.0)  # > 10 pump time constants
    return world


def place_rigid_tip(world: SimWorld, p_throat_m: tuple[float, float, float]) -> None:
    """Put the TCP where the unloaded tip would be at ``p_throat_m`` (test-only teleport)."""
    ox, oy = world.patient.swab_offset_tool_m
    tip_offset = world.arm.rotation @ np.array((ox, oy, world.swab.b_m))
    tcp = world.world_from_throat(np.array(p_throat_m)) - tip_offset
    world.arm.position[:] = [float(v) for v in tcp]
    world.arm.velocity[:] = [0.0, 0.0, 0.0]


def settle(world: SimWorld, duration_s: float) -> None:
    world.advance(world.time_s + duration_s)


def swab_force_from_deflection(world: SimWorld) -> np.ndarray:
    """The swab's spring force for the world's tip deflection, from the laws alone."""
    ux, uy, uz = world.tip_deflection_tool_m
    sw = world.swab
    rho = math.hypot(ux, uy)
    f_lat = sw.lateral_force(rho)[0]
    lat = (f_lat / rho) * np.array((ux, uy)) if rho > 0 else np.zeros(2)
    return np.array((lat[0], lat[1], -sw.axial_resistance(-uz)[0]))


def test_config_section_parses_and_rejects_bad_values(settings: SimSettings) -> None:
    assert settings.physics_dt_s > 0
    raw = tomllib.loads(CONFIG.read_text(encoding="utf-8"))["sim"]
    raw["gripper"]["seating_pressure_kpa"] = -1.0
    with pytest.raises(ConfigError, match=r"sim\.gripper\.seating_pressure_kpa"):
        parse_section(SimSettings, raw, "sim")


# --- gripper and film --------------------------------------------------------------------
def test_lateral_force_matches_paper_quadratic_and_scales_with_pressure(settings) -> None:
    sw = SwabMechanics(settings.swab, settings.gripper, settings.film)
    sw.set_pressure(19.0)
    for d_mm in (10.0, 20.0, 30.0, 45.0):
        paper = 0.0042 * d_mm + 7.9e-5 * d_mm**2
        assert sw.lateral_force(d_mm * 1e-3)[0] == pytest.approx(paper, rel=1e-9)
        assert sw.lateral_deflection(paper) == pytest.approx(d_mm * 1e-3, rel=1e-9)
    assert sw.lateral_force(0.010)[0] == pytest.approx(0.05, abs=0.001)
    assert sw.lateral_force(0.045)[0] == pytest.approx(0.35, abs=0.002)
    # the grip's pivot stiffens with pressure, the shaft in series does not: at half the
    # pressure the pivot turns for half the force exactly as at 19 kPa for the whole, and the
    # total stays near-linear in pressure (paper, Fig. "relationship" A)
    f19 = sw.lateral_force(0.03)[0]
    pivot19 = sw.pivot_deflection(0.03)
    sw.set_pressure(9.5)
    f95 = sw.lateral_force(0.03)[0]
    assert f19 / 2.0 < f95 < 1.1 * f19 / 2.0
    assert sw.pivot_deflection(sw.lateral_deflection(f19 / 2.0)) == pytest.approx(pivot19, rel=1e-9)
    sw.set_pressure(settings.gripper.seating_pressure_kpa - 0.5)
    assert not sw.seated
    assert sw.contact_radius_m(0.0) is None


def test_axial_hold_exceeds_2n_above_16kpa_then_slips(settings) -> None:
    sw = SwabMechanics(settings.swab, settings.gripper, settings.film)
    sw.set_pressure(16.0)
    assert sw.hold_n > 2.0
    sw.set_pressure(19.0)
    r_rest = sw.contact_radius_m(sw.rest_delta_m)
    # push far beyond the hold: the swab slips back and stays pushed into the film
    sw.commit_axial(0.05)
    assert sw.slip_m > 0.0
    assert sw.rest_delta_m > 0.0
    assert sw.contact_radius_m(sw.rest_delta_m) > r_rest


def test_world_lateral_force_deflection_is_the_paper_law(settings) -> None:
    """Press the tip against the right pharyngeal wall (+x): F(d) at the tip is the paper's law."""
    patient = quiet_patient(settings)
    world = gripped_world(settings, patient)
    w = patient.wall_half_width_m
    place_rigid_tip(world, (w + 0.040, 0.0, patient.throat_depth_m - 0.015))
    settle(world, 1.0)
    assert world.contact_surfaces == ("right",)
    f = world.contact_force_tool_n
    d_mm = -world.tip_deflection_tool_m[0] * 1e3
    assert f[0] < 0.0  # the wall pushes the tip towards the patient's left
    assert -f[0] == pytest.approx(0.0042 * d_mm + 7.9e-5 * d_mm**2, rel=1e-4)


def inverse_optics(settings: SimSettings, du: float, dv: float) -> tuple[float, float]:
    """Image offset (px) -> rear-end offset (m), from the optics' configuration."""
    o = settings.sensor_optics
    v = -dv if o.mirror_v else dv
    th = math.radians(o.mount_rotation_deg)
    s = o.px_per_mm * 1e3
    return (math.cos(th) * du + math.sin(th) * v) / s, (-math.sin(th) * du + math.cos(th) * v) / s


def test_blob_moves_opposite_the_tip_by_the_lever_ratio(settings) -> None:
    """The rear end follows the pivot's share of the tip's deflection (the shaft bends the
    rest, F / k_shaft) by the lever ratio."""
    patient = quiet_patient(settings, swab_offset_tool_m=(0.0007, -0.0004))
    k_shaft = settings.swab.shaft_bending_stiffness_n_per_mm * 1e3
    world = gripped_world(settings, patient)
    rest = world.blob_truth()
    assert rest is not None
    w, depth = patient.wall_half_width_m, patient.throat_depth_m
    for target in ((w + 0.03, 0.0, depth - 0.01), (-w - 0.03, 0.0, depth - 0.01)):
        place_rigid_tip(world, target)
        settle(world, 1.0)
        blob = world.blob_truth()
        rear = inverse_optics(settings, blob.x_px - rest.x_px, blob.y_px - rest.y_px)
        tip = world.tip_deflection_tool_m
        pivot = tip[:2] - world.contact_force_tool_n[:2] / k_shaft
        ratio = settings.swab.rear_lever_mm / (
            settings.swab.length_mm - settings.swab.rear_lever_mm
        )
        assert abs(tip[0]) > 0.01 and abs(pivot[0]) < 0.95 * abs(tip[0])
        assert rear[0] == pytest.approx(-ratio * pivot[0], rel=1e-6)
        assert rear[1] == pytest.approx(-ratio * pivot[1], abs=1e-9)


def test_blob_stays_inside_the_sensing_area_up_to_half_a_newton(settings) -> None:
    sw = SwabMechanics(settings.swab, settings.gripper, settings.film)
    sw.set_pressure(19.0)
    r = settings.renderer
    optics = SensorOptics(settings.sensor_optics, r.sensing_centre_px)
    off = settings.patient.swab_offset_max_mm * 1e-3
    drift = 3.0 * settings.sensor_optics.drift_std_px * settings.patient.sensor_drift_factor[1]
    d = sw.lateral_deflection(0.5)
    push = 0.0
    for _ in range(50):  # axial 0.5 N at the same time
        f, k, _ = sw.axial_resistance(push)
        push -= (f - 0.5) / k
    radius_px = sw.contact_radius_m(push) * optics.px_per_m
    worst = 0.0
    for angle in np.linspace(0.0, 2.0 * math.pi, 72, endpoint=False):
        rx, ry = sw.rear_end_offset_m(d * math.cos(angle), d * math.sin(angle))
        for sx in (-off, off):
            for sy in (-off, off):
                u, v = optics.to_image(sx + rx, sy + ry)
                worst = max(
                    worst, math.hypot(u - r.sensing_centre_px[0], v - r.sensing_centre_px[1])
                )
    assert worst + radius_px + drift < r.sensing_radius_px


def test_pushing_on_the_posterior_wall_grows_the_radius(settings) -> None:
    patient = quiet_patient(settings)
    world = gripped_world(settings, patient)
    radii, forces = [], []
    for depth_mm in (-5.0, 0.5, 1.0, 2.0, 3.0, 4.0):
        place_rigid_tip(world, (0.0, 0.0, patient.throat_depth_m + depth_mm * 1e-3))
        settle(world, 0.5)
        radii.append(world.blob_truth().r_px)
        forces.append(-world.contact_force_tool_n[2])
    assert forces[0] == 0.0
    assert all(np.diff(forces) > 0.0) and all(np.diff(radii) > 0.0)
    assert world.contact_surfaces == ("posterior",)
    assert 0.15 < forces[-1] < 0.6


@pytest.mark.parametrize("factor", [0.5, 2.0])
def test_contact_equilibrium_is_consistent_and_stable(settings, factor: float) -> None:
    """Force on the tip = tissue force (k*pen at rest) = swab spring force; no oscillation."""
    patient = quiet_patient(settings, stiffness_factor=factor)
    world = gripped_world(settings, patient)
    k = settings.throat.tissue_stiffness_n_per_mm * 1e3 * factor
    w, depth = patient.wall_half_width_m, patient.throat_depth_m
    cases = [
        (0.0, 0.0, depth + 0.004),
        (w + 0.03, 0.0, depth - 0.01),
        (w + 0.03, 0.0, depth + 0.003),
    ]
    for target in cases:
        place_rigid_tip(world, target)
        settle(world, 1.0)
        history = []
        for _ in range(125):
            settle(world, 0.008)
            history.append(world.contact_force_tool_n.copy())
        history = np.array(history)
        assert np.ptp(history, axis=0).max() < 1e-6  # settled, no chatter
        f_tool = world.contact_force_tool_n
        assert world.in_contact
        np.testing.assert_allclose(swab_force_from_deflection(world), f_tool, atol=2e-6)
        surfaces = world.surface_forces_throat_n
        np.testing.assert_allclose(sum(surfaces.values()), world.contact_force_throat_n, atol=1e-12)
        # at rest the normal force of each surface is k * its penetration
        tip = world.tip_position_throat_m
        for name, f in surfaces.items():
            pen = {"posterior": tip[2] - depth, "right": tip[0] - w}[name]
            normal = {"posterior": -f[2], "right": -f[0]}[name]
            assert normal == pytest.approx(k * pen, rel=1e-4)
    assert world.contact_nonconverged == 0


def test_stiff_tissue_survives_a_violent_entry(settings) -> None:
    """A jump 20 mm into stiff tissue in one step converges and settles to the static value."""
    patient = quiet_patient(settings, stiffness_factor=2.0)
    world = gripped_world(settings, patient)
    place_rigid_tip(world, (0.0, 0.0, patient.throat_depth_m - 0.002))
    settle(world, 0.1)
    place_rigid_tip(world, (0.0, 0.0, patient.throat_depth_m + 0.020))
    settle(world, 0.002)
    assert np.all(np.isfinite(world.contact_force_tool_n))
    settle(world, 1.0)
    assert world.contact_nonconverged == 0
    np.testing.assert_allclose(
        swab_force_from_deflection(world), world.contact_force_tool_n, atol=2e-6
    )


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_friction_opposes_sliding_and_respects_coulomb(settings, direction: float) -> None:
    patient = quiet_patient(settings, friction_coefficient=0.3)
    world = gripped_world(settings, patient)
    depth = patient.throat_depth_m
    place_rigid_tip(world, (0.0, 0.0, depth + 0.0015))
    settle(world, 0.5)
    # slide up or down (throat y) along the posterior wall at 10 mm/s with the arm
    up = world.world_from_throat(np.array((0.0, 1.0, 0.0))) - world.world_from_throat(np.zeros(3))
    speed = 0.01 * direction
    tangential = []
    for _ in range(100):
        world.arm.position[:] = [
            float(p + speed * 0.008 * u) for p, u in zip(world.arm.position, up, strict=True)
        ]
        settle(world, 0.008)
        f = world.contact_force_throat_n
        tangential.append((f[1], -f[2]))
    ft, fn = tangential[-1]
    assert fn > 0.05
    assert math.copysign(1.0, ft) == -direction  # opposes the tip's sliding
    assert abs(ft) == pytest.approx(0.3 * fn, rel=1e-6)  # sliding: on the Coulomb cone
    assert all(abs(t) <= 0.3 * n + 1e-9 for t, n in tangential)


def test_loose_swab_carries_no_load_and_shows_no_blob(settings) -> None:
    patient = quiet_patient(settings)
    world = SimWorld(settings, patient, np.random.default_rng(3))
    world.pumps.queue(0.0, 5.0, -5.0)
    world.advance(2.0)
    place_rigid_tip(world, (0.0, 0.0, patient.throat_depth_m + 0.01))
    settle(world, 0.1)
    assert not world.swab_seated
    assert world.blob_truth() is None
    assert world.contact_force_magnitude_n == 0.0


def test_no_blob_without_sensor_vacuum(settings) -> None:
    world = SimWorld(settings, quiet_patient(settings), np.random.default_rng(3))
    world.pumps.queue(0.0, 19.0, 0.0)
    world.advance(2.0)
    assert world.swab_seated and world.blob_truth() is None


def test_teeth_stop_a_tip_outside_the_opening(settings) -> None:
    patient = quiet_patient(settings)
    world = gripped_world(settings, patient)
    place_rigid_tip(world, (0.0, 0.030, 0.005))  # above the 18 mm half-height, in the lip slab
    settle(world, 0.5)
    assert "teeth" in world.contact_surfaces
    assert world.contact_force_throat_n[1] < 0.0  # pushed down, back into the opening


def test_mouth_pose_matches_patient_tilt(settings) -> None:
    patient = dataclasses.replace(nominal_patient(settings), tilt_x_rad=0.1, tilt_y_rad=-0.05)
    world = SimWorld(settings, patient, np.random.default_rng(0))
    pose = world.mouth_pose_world()
    r = pose.world_from_throat
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(pose.insertion_axis, r[:, 2])
    tilt = math.degrees(math.acos(pose.insertion_axis @ np.array((1.0, 0.0, 0.0))))
    assert 0.0 < tilt < 10.0


# --- patients ----------------------------------------------------------------------------
def test_patients_are_reproducible_and_within_ranges(settings) -> None:
    a = [random_patient(settings, np.random.default_rng(7)) for _ in range(2)]
    assert a[0] == a[1]
    p = settings.patient
    rng = np.random.default_rng(11)
    patients = [random_patient(settings, rng) for _ in range(300)]
    assert len({pt.throat_depth_m for pt in patients}) == 300
    for pt in patients:
        for c, nominal in zip(pt.mouth_position_world_m, p.mouth_nominal_world_m, strict=True):
            assert abs(c - nominal) <= p.mouth_offset_max_mm * 1e-3
        assert max(abs(pt.tilt_x_rad), abs(pt.tilt_y_rad)) <= math.radians(p.tilt_max_deg)
        assert p.throat_depth_mm[0] <= pt.throat_depth_m * 1e3 <= p.throat_depth_mm[1]
        assert p.wall_half_width_mm[0] <= pt.wall_half_width_m * 1e3 <= p.wall_half_width_mm[1]
        assert p.tongue_height_mm[0] <= pt.tongue_height_m * 1e3 <= p.tongue_height_mm[1]
        assert p.stiffness_factor[0] <= pt.stiffness_factor <= p.stiffness_factor[1]
        assert max(abs(v) for v in pt.swab_offset_tool_m) <= p.swab_offset_max_mm * 1e-3
    factors = [pt.stiffness_factor for pt in patients]
    assert min(factors) < 0.6 and max(factors) > 1.7


# --- calibration rig ---------------------------------------------------------------------
def blob_centroid(
    image: np.ndarray, background: np.ndarray, settings: SimSettings
) -> tuple[float, float]:
    """Centroid of the darkened blob (test-side detector, independent of the simulator)."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    ref = cv2.cvtColor(np.clip(background, 0, 255).astype(np.uint8), cv2.COLOR_BGR2GRAY)
    h, w = grey.shape
    v, u = np.mgrid[0:h, 0:w]
    (cu, cv), rs = settings.renderer.sensing_centre_px, settings.renderer.sensing_radius_px
    inside = (u - cu) ** 2 + (v - cv) ** 2 < (rs - 10.0) ** 2
    mask = ((grey < 0.8 * ref.astype(np.float32)) & inside).astype(np.float32)
    m = cv2.moments(mask)
    return m["m10"] / m["m00"], m["m01"] / m["m00"]


def test_rig_gauge_reads_the_applied_force_within_its_noise(settings) -> None:
    rig = CalibrationRig(settings, np.random.default_rng(5))
    noise = settings.rig.gauge_noise_n
    errors = []
    for axis in ("x", "y", "z"):
        for force in np.linspace(-0.35, 0.35, 15):
            force = -abs(force) if axis == "z" else force
            reading = rig.apply_force(axis, float(force))
            assert reading.frame.image.shape == (480, 640, 3)
            errors.append(reading.gauge_force_n - force)
    errors = np.array(errors)
    assert abs(errors.mean()) < 4 * noise / math.sqrt(len(errors))
    assert 0.6 * noise < errors.std() < 1.4 * noise
    paper = rig.apply_offset("x", 45.0).gauge_force_n
    assert paper == pytest.approx(0.349, abs=5 * noise)


def test_rig_images_show_the_blob_moving_with_lateral_force(settings) -> None:
    # the grey model: its blob is a darkening this test reads directly
    settings = dataclasses.replace(
        settings, renderer=dataclasses.replace(settings.renderer, model="grey")
    )
    rig = CalibrationRig(settings, np.random.default_rng(6))
    background = TactileRenderer(settings.renderer, np.random.default_rng(0)).background
    u0, v0 = blob_centroid(rig.apply_force("x", 0.0).frame.image, background, settings)
    u1, v1 = blob_centroid(rig.apply_force("x", 0.35).frame.image, background, settings)
    moved = math.hypot(u1 - u0, v1 - v0)
    assert 40.0 < moved < 70.0  # ~54 px at 0.35 N (config reasoning in [sim.sensor_optics])
    frames = [rig.apply_force("y", 0.1).frame for _ in range(3)]
    assert [f.sequence for f in frames] == sorted({f.sequence for f in frames})


def test_a_pose_stream_holding_its_orientation_moves_the_arm_as_before(settings) -> None:
    """The arm model skips the orientation solve for a target it has already found reached
    (with the orientation unchanged since): the motion is the same as solving every time,
    also when the stream turns away and back to a target reached before."""
    cached, solving = ArmModel(settings.arm), ArmModel(settings.arm)
    home = np.array(settings.arm.home_rotvec_rad)
    a = rotvec_to_matrix(home + np.array([0.2, 0.0, 0.0]))
    b = rotvec_to_matrix(home + np.array([0.0, -0.1, 0.0]))
    for arm in (cached, solving):
        arm.queue(0.0, "enable", None)
    solves = {id(cached): 0, id(solving): 0}
    for arm in (cached, solving):

        def counted(target, dt, _arm=arm, _step=arm._step_orientation):
            solves[id(_arm)] += 1
            _step(target, dt)

        arm._step_orientation = counted
    t, dt = 0.0, settings.physics_dt_s
    # turn to a and hold it, turn towards b for 40 ms, back to a and hold it
    for k in range(1400):
        target = b if 600 <= k < 620 else a
        t += dt
        for arm in (cached, solving):
            if k % 4 == 0:  # a command every 8 ms
                arm.queue(t, "pose", ((0.25, 0.01 * math.sin(t), 0.3), target))
            if arm is solving:
                arm._reached = None  # forget: the solve runs for every command
            arm.step(t, dt)
        assert cached.rotation.tobytes() == solving.rotation.tobytes()
        assert cached.position == solving.position and cached.velocity == solving.velocity
        assert cached.orientation_version == solving.orientation_version
    assert solves[id(cached)] < solves[id(solving)]  # the held target was not re-solved

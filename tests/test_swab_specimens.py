"""One swab is not the next (hal_sim/swab.py SwabSpecimen): the draws follow [sim.swab] and
[sim.gripper], the mechanics and the blob follow the drawn swab, every episode has its own, the
calibration rig's swabs are never the episodes', and its validation shows the swab-to-swab
error."""

from __future__ import annotations

import dataclasses
import math
import statistics
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hal_sim.patient import nominal_patient, random_patient
from hal_sim.renderer import BlobTruth, TactileRenderer
from hal_sim.rig import CalibrationRig
from hal_sim.settings import SimSettings
from hal_sim.swab import NOMINAL_SWAB, SensorOptics, SwabMechanics, SwabSpecimen, random_swab
from hal_sim.world import SimWorld
from swabd.app.calibrate import simulated_force_calibration
from swabd.app.cli import main
from swabd.app.registry import Config, load
from swabd.calibration.files import load_force
from swabd.core.config import ConfigError, parse_section
from swabd.core.hal import TactileFrame
from swabd.evaluation.simulate import Episode
from swabd.sensing.blob import ContactStatus
from swabd.sensing.tactile import ContactExtractor, ReferenceBuilder

ROOT = Path(__file__).resolve().parents[1]
DRAWS = 4000


@pytest.fixture(scope="module")
def config() -> Config:
    return load(ROOT / "config.toml")


@pytest.fixture(scope="module")
def sim(config: Config) -> SimSettings:
    return config.sim


def without_variation(sim: SimSettings) -> SimSettings:
    """[sim] with every swab-to-swab and grip-to-grip variation set to zero."""
    return dataclasses.replace(
        sim,
        swab=dataclasses.replace(
            sim.swab,
            shaft_stiffness_cv=0.0,
            rear_size_cv=0.0,
            rear_ellipticity_max=0.0,
            rear_tilt_max_deg=0.0,
        ),
        gripper=dataclasses.replace(
            sim.gripper, axial_seating_max_mm=0.0, pivot_scatter_max_mm=0.0
        ),
    )


# --- the draws -------------------------------------------------------------------------------
def test_draws_are_seeded_and_their_statistics_are_the_parameters(sim: SimSettings) -> None:
    assert random_swab(sim, np.random.default_rng(3)) == random_swab(sim, np.random.default_rng(3))
    rng = np.random.default_rng(2024)
    swabs = [random_swab(sim, rng) for _ in range(DRAWS)]
    assert len(set(swabs)) == DRAWS

    def check_mean_one(values: list[float], cv: float) -> None:
        """Log-normal with mean 1 (the nominal) and coefficient of variation ``cv``."""
        assert min(values) > 0.0
        mean, std = statistics.fmean(values), statistics.stdev(values)
        assert mean == pytest.approx(1.0, abs=4.0 * cv / math.sqrt(DRAWS))
        assert std / mean == pytest.approx(cv, rel=0.05)
        assert statistics.median(values) < mean  # skewed: never negative, long upper tail

    w, g = sim.swab, sim.gripper
    check_mean_one([s.shaft_stiffness_factor for s in swabs], w.shaft_stiffness_cv)
    check_mean_one([s.rear_size_factor for s in swabs], w.rear_size_cv)

    def check_uniform(values: list[float], lo: float, hi: float) -> None:
        assert lo <= min(values) and max(values) <= hi
        width = hi - lo
        assert min(values) < lo + 0.01 * width and max(values) > hi - 0.01 * width
        std = width / math.sqrt(12.0)
        assert statistics.fmean(values) == pytest.approx(lo + width / 2, abs=4 * std / DRAWS**0.5)
        assert statistics.stdev(values) == pytest.approx(std, rel=0.05)

    check_uniform([s.rear_ellipticity for s in swabs], 0.0, w.rear_ellipticity_max)
    check_uniform([s.rear_ellipse_angle_rad for s in swabs], 0.0, math.pi)
    check_uniform([s.rear_tilt_rad for s in swabs], 0.0, math.radians(w.rear_tilt_max_deg))
    check_uniform([s.rear_tilt_direction_rad for s in swabs], -math.pi, math.pi)
    seat = g.axial_seating_max_mm * 1e-3
    check_uniform([s.seating_depth_m for s in swabs], -seat, seat)
    pivot = g.pivot_scatter_max_mm * 1e-3
    check_uniform([s.pivot_shift_m for s in swabs], -pivot, pivot)

    # the parameters drive the draws: doubled, the spread doubles; zero, the mean swab
    wide = dataclasses.replace(sim, swab=dataclasses.replace(w, shaft_stiffness_cv=0.24))
    rng = np.random.default_rng(2024)
    shafts = [random_swab(wide, rng).shaft_stiffness_factor for _ in range(DRAWS)]
    assert statistics.stdev(shafts) / statistics.fmean(shafts) == pytest.approx(0.24, rel=0.05)
    flat = random_swab(without_variation(sim), np.random.default_rng(5))
    angles = {"rear_ellipse_angle_rad": 0.0, "rear_tilt_direction_rad": 0.0}  # moot: no shape
    assert dataclasses.replace(flat, **angles) == NOMINAL_SWAB


def test_a_regrip_seats_the_same_swab_anew(sim: SimSettings) -> None:
    swab = random_swab(sim, np.random.default_rng(8))
    again = swab.reseated(sim, np.random.default_rng(9))
    assert (again.seating_depth_m, again.pivot_shift_m) != (
        swab.seating_depth_m,
        swab.pivot_shift_m,
    )
    assert dataclasses.replace(again, seating_depth_m=0.0, pivot_shift_m=0.0) == (
        dataclasses.replace(swab, seating_depth_m=0.0, pivot_shift_m=0.0)
    )


def test_a_seating_that_could_lift_the_rear_end_off_the_film_is_a_config_error(
    sim: SimSettings,
) -> None:
    raw = tomllib.loads((ROOT / "config.toml").read_text(encoding="utf-8"))["sim"]
    raw["gripper"]["axial_seating_max_mm"] = 0.2  # the nominal preload indentation is 0.166 mm
    with pytest.raises(ConfigError, match=r"axial_seating_max_mm = 0\.2: must be < the nominal"):
        parse_section(SimSettings, raw, "sim")
    # the other side of the check (hypothesis found it: a preload scaled to 0): both keys are
    # named by their full paths, so the one a user changed is in the message
    raw["gripper"]["axial_seating_max_mm"] = 0.08
    raw["film"]["preload_n"] = 0
    with pytest.raises(ConfigError) as error:
        parse_section(SimSettings, raw, "sim")
    assert "sim.film.preload_n = 0" in str(error.value), error.value
    assert "sim.gripper.axial_seating_max_mm = 0.08" in str(error.value), error.value


# --- the mechanics follow the swab -----------------------------------------------------------
def gripped(sim: SimSettings, **changes: float) -> SwabMechanics:
    sw = SwabMechanics(
        sim.swab, sim.gripper, sim.film, dataclasses.replace(NOMINAL_SWAB, **changes)
    )
    sw.set_pressure(sim.rig.gripper_kpa)
    return sw


def test_the_shaft_changes_the_tip_compliance_not_the_reading(sim: SimSettings) -> None:
    mean, stiff = gripped(sim), gripped(sim, shaft_stiffness_factor=1.3)
    k = sim.swab.shaft_bending_stiffness_n_per_mm * 1e3
    for force in (0.05, 0.2, 0.35):
        d_mean, d_stiff = mean.lateral_deflection(force), stiff.lateral_deflection(force)
        assert d_mean - d_stiff == pytest.approx(force * (1.0 / k - 1.0 / (1.3 * k)), rel=1e-9)
        assert stiff.lateral_force(d_stiff)[0] == pytest.approx(force, rel=1e-9)
        # the rear end sees the moment at the grip: the same blob travel for the same force
        assert stiff.rear_end_offset_m(d_stiff, 0.0)[0] == pytest.approx(
            mean.rear_end_offset_m(d_mean, 0.0)[0], rel=1e-9
        )
    # the analytic slope is the law's (the contact Newton relies on it)
    d, h = stiff.lateral_deflection(0.2), 1e-7
    slope = (stiff.lateral_force(d + h)[0] - stiff.lateral_force(d - h)[0]) / (2 * h)
    assert stiff.lateral_force(d)[1] == pytest.approx(slope, rel=1e-6)


def test_the_pivot_changes_the_reading_per_newton(sim: SimSettings) -> None:
    mean, shifted = gripped(sim), gripped(sim, pivot_shift_m=0.001)
    a, b = sim.swab.rear_lever_m, sim.swab.front_lever_m
    force = 0.05  # the pivot's near-linear range
    travel = [
        abs(s.rear_end_offset_m(s.lateral_deflection(force), 0.0)[0]) for s in (mean, shifted)
    ]
    assert travel[1] / travel[0] - 1.0 == pytest.approx(0.001 * (1 / a - 1 / b), rel=0.1)


def test_the_rear_end_size_and_seating_change_the_zero_blob_and_the_film(sim: SimSettings) -> None:
    mean = gripped(sim)
    bigger = gripped(sim, rear_size_factor=1.05)
    deeper = gripped(sim, seating_depth_m=5e-5)
    f = sim.film
    r0, c = f.contact_radius0_mm * 1e-3, f.contact_growth_mm * 1e-3
    depth = mean.preload_indentation_m
    assert bigger.preload_indentation_m == depth  # seated as deep ...
    assert bigger.preload_n == pytest.approx(1.05 * mean.preload_n, rel=1e-9)  # ... pushes more
    assert bigger.contact_radius_m(0.0) == pytest.approx(
        math.sqrt((1.05 * r0) ** 2 + 1.05 * c * depth), rel=1e-12
    )
    assert deeper.preload_indentation_m == pytest.approx(depth + 5e-5, rel=1e-12)
    assert deeper.preload_n > mean.preload_n
    assert deeper.contact_radius_m(0.0) > mean.contact_radius_m(0.0)  # type: ignore[operator]
    # the radius change for one axial newton-fraction differs: the calibration's z gain
    growth = [radius_change(s, 0.2) for s in (mean, bigger, deeper)]
    assert abs(growth[1] / growth[0] - 1.0) > 0.01 and abs(growth[2] / growth[0] - 1.0) > 0.01


def radius_change(sw: SwabMechanics, push_n: float) -> float:
    """The contact radius's growth (m) when the tip is pushed back with ``push_n``."""
    lo, hi = 0.0, 0.01
    for _ in range(100):  # bisection on the monotone axial law
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if sw.axial_resistance(mid)[0] < push_n else (lo, mid)
    return sw.contact_radius_m(lo) - sw.contact_radius_m(0.0)  # type: ignore[operator]


def test_a_tilted_rear_face_moves_the_blob_and_couples_lateral_load_into_the_radius(
    sim: SimSettings,
) -> None:
    tilt = math.radians(4.0)
    tilted = gripped(sim, rear_tilt_rad=tilt, rear_tilt_direction_rad=0.0)  # towards tool +x
    mean = gripped(sim)
    r_eff = 0.5 * sim.film.contact_growth_mm * 1e-3
    x0, y0, r0 = tilted.contact(0.0, 0.0, 0.0)  # type: ignore[misc]
    assert (x0, y0) == pytest.approx((r_eff * math.sin(tilt), 0.0), abs=1e-12)
    d = tilted.lateral_deflection(0.3)
    plus, minus = tilted.contact(d, 0.0, 0.0), tilted.contact(-d, 0.0, 0.0)
    assert plus is not None and minus is not None
    # tip to +x: the rear end to -x; the off-axis point on +x rotates into the film
    assert plus[2] > r0 > minus[2]
    pivot = tilted.pivot_deflection(d)
    extra = pivot * r_eff * math.sin(tilt) / (sim.swab.front_lever_m)
    assert plus[2] == pytest.approx(tilted.contact_radius_m(extra), rel=1e-9)
    # a square face: no coupling
    m_plus, m_minus = mean.contact(d, 0.0, 0.0), mean.contact(-d, 0.0, 0.0)
    assert m_plus is not None and m_minus is not None
    assert m_plus[2] == m_minus[2] == mean.contact_radius_m(0.0)


# --- the blob is not a disc ----------------------------------------------------------------
def test_an_elliptic_rear_end_renders_an_ellipse_read_as_its_equivalent_radius(
    config: Config,
) -> None:
    renderer = TactileRenderer(config.sim.renderer, np.random.default_rng(4))
    builder = ReferenceBuilder(config.tactile)
    k = 0
    while not builder.add(TactileFrame(renderer.render(None, k / 60), k, k / 60)):
        k += 1
    extractor = ContactExtractor(config.tactile, builder.result({}))
    truth = BlobTruth(320.3, 240.6, 20.0, 0.1, 0.6)
    image = renderer.render(truth, 1.0)
    m = extractor.extract(TactileFrame(image, 1000, 1.0))
    assert m.status is ContactStatus.CONTACT
    assert (m.x_px, m.y_px) == pytest.approx((truth.x_px, truth.y_px), abs=0.1)
    assert m.r_px == pytest.approx(truth.r_px, abs=0.3)
    # the shape: second moments of the darkening give the axis ratio and the major axis
    gain, offset = renderer.drift(1.0)
    film = renderer.background * gain + offset
    window = (slice(200, 281), slice(280, 361))  # around the blob, inside the film
    grey = image.astype(np.float64).mean(2)[window]
    dark = np.clip(1.0 - grey / film.mean(2)[window], 0.0, None)
    dark[dark < 0.15] = 0.0
    v, u = np.mgrid[window]
    w = dark / dark.sum()
    cu, cv = (w * u).sum(), (w * v).sum()
    cov = np.array(
        [
            [(w * (u - cu) ** 2).sum(), (w * (u - cu) * (v - cv)).sum()],
            [(w * (u - cu) * (v - cv)).sum(), (w * (v - cv) ** 2).sum()],
        ]
    )
    values, vectors = np.linalg.eigh(cov)
    assert math.sqrt(values[0] / values[1]) == pytest.approx(0.9, abs=0.02)
    major = vectors[:, 1]
    angle = math.atan2(major[1], major[0]) % math.pi
    assert angle == pytest.approx(0.6, abs=0.05)


# --- the world, the episodes and the rig -----------------------------------------------------
def test_the_world_carries_its_swab_and_a_regrip_reseats_it(sim: SimSettings) -> None:
    swab = random_swab(sim, np.random.default_rng(12))
    world = SimWorld(sim, nominal_patient(sim), np.random.default_rng(1), swab)
    assert world.swab.specimen == swab
    world.pumps.queue(0.0, 19.0, -5.0)
    world.arm.queue(0.0, "enable", None)
    world.advance(3.0)
    blob = world.blob_truth()
    assert blob is not None and blob.ellipticity == swab.rear_ellipticity > 0.0
    optics = SensorOptics(sim.sensor_optics, sim.renderer.sensing_centre_px)
    assert blob.r_px == pytest.approx(world.swab.contact_radius_m(0.0) * optics.px_per_m)
    world.pumps.queue(world.time_s, 0.0, -5.0)  # let go ...
    world.advance(world.time_s + 3.0)
    world.pumps.queue(world.time_s, 19.0, -5.0)  # ... and grip again
    world.advance(world.time_s + 3.0)
    assert world.regrips == 1
    regripped = world.swab.specimen
    assert regripped.seating_depth_m != swab.seating_depth_m
    assert regripped.rear_size_factor == swab.rear_size_factor  # the same swab


def episode_swab(sim: SimSettings, seed: int, index: int) -> SwabSpecimen:
    """An episode's swab: drawn from its generator right after its patient."""
    rng = np.random.default_rng([seed, index])
    random_patient(sim, rng)
    return random_swab(sim, rng)


def test_every_episode_has_its_own_swab_and_a_seed_gives_the_same(config: Config) -> None:
    calibration = load_force(config)
    a = Episode(config, calibration, seed=1, index=0)
    b = Episode(config, calibration, seed=1, index=1)
    again = Episode(config, calibration, seed=1, index=0)
    assert a.swab != b.swab
    assert a.swab == again.swab == episode_swab(config.sim, 1, 0)
    assert a.world.swab.specimen == a.swab and b.world.swab.specimen == b.swab


def test_the_rig_swabs_are_not_the_episodes(sim: SimSettings) -> None:
    episodes = {episode_swab(sim, seed, i) for seed in (1, 7) for i in range(50)}
    for seed in (1, 7):  # seed 7: `swabd calibrate force --sim`'s default
        rig = CalibrationRig(sim, np.random.default_rng(seed))
        rig_swabs = [rig.specimen]
        for _ in range(7):
            rig.new_swab()
            rig_swabs.append(rig.specimen)
        assert rig.swabs == 8 and len(set(rig_swabs)) == 8
        assert not episodes & set(rig_swabs)
        # nor does the rig's first swab repeat the first draws of an episode's generator
        # (default_rng(seed) is default_rng([seed, 0]): episode 0's)
        assert rig_swabs[0] != random_swab(sim, np.random.default_rng([seed, 0]))
    # a rig of the same seed draws the same swabs (reproducible calibrations)
    assert CalibrationRig(sim, np.random.default_rng(7)).specimen == (
        CalibrationRig(sim, np.random.default_rng(7)).specimen
    )


def test_the_calibration_validation_shows_the_swab_to_swab_error(config: Config) -> None:
    # the grey model and the classical extractor: the swabs' variation against the blob's
    # least noisy measurement (the colour extractor's own scatter hides part of it)
    grey = dataclasses.replace(config.sim.renderer, model="grey")
    config = dataclasses.replace(
        config.replace("tactile", extractor="classical"),
        sim=dataclasses.replace(config.sim, renderer=grey),
    )
    flat = dataclasses.replace(config, sim=without_variation(config.sim))
    for seed in (7, 11):
        varied = simulated_force_calibration(config, seed)
        uniform = simulated_force_calibration(flat, seed)
        # judged on swabs the fit has not seen (it fitted swabs 1-4)
        assert list(varied.per_swab) == ["5", "6", "7", "8"]
        assert sum(n for _, _, n in varied.per_swab.values()) == varied.validation_samples
        assert "swabs 5-8" in varied.method
        assert varied.validation_mae_n > 1.3 * uniform.validation_mae_n
        assert varied.validation_max_error_n > uniform.validation_max_error_n
        assert varied.validation_mae_n < config.calibration.force.max_mean_error_n


def test_collected_readings_name_their_swabs_and_cross_validate_one_swab_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    csv = tmp_path / "samples.csv"
    assert main(["calibrate", "force", "--collect-sim", str(csv), "--seed", "5", "--quiet"]) == 0
    rows = [x.split(",") for x in csv.read_text().splitlines() if not x.startswith("#")]
    assert rows[0][-1] == "swab" and {r[-1] for r in rows[1:]} == {"1", "2", "3", "4"}
    out = tmp_path / "force.json"
    assert main(["calibrate", "force", "--samples", str(csv), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "leave-one-swab-out cross-validation (4 swabs)" in printed
    assert "mean/max per swab: 1 " in printed
    # a swab column must name each reading's swab
    text = csv.read_text().replace(",19.00,2\n", ",19.00,\n", 1)
    (tmp_path / "blank.csv").write_text(text)
    args = ["calibrate", "force", "--samples", str(tmp_path / "blank.csv"), "--quiet"]
    assert main([*args, "--out", str(tmp_path / "no.json")]) == 2
    err = capsys.readouterr().err
    assert "column swab: empty" in err and err.count("\n") == 1
    assert not (tmp_path / "no.json").exists()

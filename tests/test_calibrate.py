"""`swabd calibrate reference|force|grip`: each writes a versioned file the daemon's loader
accepts; a poor or malformed input is one line and nothing is written."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from hal_sim.photometric import make_renderer
from hal_sim.rig import GripRig, SensorBench
from swabd.app.calibrate import simulated_force_calibration
from swabd.app.cli import main
from swabd.app.registry import Config, load
from swabd.calibration.files import load_daemon_calibrations, load_force
from swabd.calibration.force_fit import COLUMNS, SampleSet, write_samples
from swabd.calibration.grip import NotCentredError, centre_swab
from swabd.calibration.reference import CalibratedReference, ReferenceCheck
from swabd.core.hal import TactileFrame
from swabd.evaluation.simulate import run_episodes
from swabd.sensing.force import AXES, CalibrationSample, ForceCalibration
from swabd.sensing.perception import Capture, Perception
from swabd.sensing.tactile import ReferenceFrame

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config.toml"


@pytest.fixture(scope="module")
def config() -> Config:
    return load(CONFIG)


def with_files(config: Config, tmp: Path, **names: str) -> Config:
    """The configuration with calibration files in ``tmp`` (force, reference, grip)."""
    shipped = ROOT / "calibration"
    force = str(tmp / names["force"]) if "force" in names else str(shipped / "force.json")
    reference = str(tmp / names.get("reference", "")) if "reference" in names else ""
    grip = str(tmp / names.get("grip", "")) if "grip" in names else ""
    config = config.replace("force", calibration_file=force)
    return config.replace("calibration", reference_file=reference, grip_file=grip)


def one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert "Traceback" not in err
    return err


# -- force -----------------------------------------------------------------------------------------
def test_one_shot_sim_calibration_fits_the_rig_within_target(config: Config) -> None:
    report = simulated_force_calibration(config, seed=11)
    assert report.calibration.samples == 160  # as the paper's 160 gauge readings
    assert report.validation_samples > 50
    assert report.validation_mae_n < 0.02  # the design's target (paper: 0.052 N)
    # the fit recovers the camera mounting as an orthogonal map
    m = report.calibration.image_to_tool
    assert np.allclose(m @ m.T, np.eye(2), atol=1e-9)


def test_shipped_calibration_agrees_with_a_fresh_fit(config: Config) -> None:
    shipped = load_force(config)
    assert shipped.provenance["tool"] == "swabd calibrate force"
    # it is the rig's, as configured: its seed's run (on [sim.rig] swabs swabs) gives it again
    pattern = r"hal_sim rig, seed (\d+), 160 evenly spaced gauge readings on (.*)"
    found = re.fullmatch(pattern, shipped.source)
    assert found is not None, shipped.source
    assert found[2] == f"swabs 1-{config.sim.rig.swabs}"
    again = simulated_force_calibration(config, seed=int(found[1])).calibration
    assert np.allclose(shipped.image_to_tool, again.image_to_tool, atol=1e-4)
    for a, b in zip(shipped.axes, again.axes, strict=True):
        for t in np.linspace(max(a.t_min_px, b.t_min_px), min(a.t_max_px, b.t_max_px), 7):
            assert abs(a.force_n(t) - b.force_n(t)) < 0.002
    # another run (other swabs) agrees within the swab-to-swab spread
    fresh = simulated_force_calibration(config, seed=23).calibration
    assert np.allclose(shipped.image_to_tool, fresh.image_to_tool, atol=0.02)
    for a, b in zip(shipped.axes, fresh.axes, strict=True):
        for t in (5.0, 20.0, 40.0):
            if a.t_min_px <= t <= a.t_max_px or a.t_min_px <= -t <= a.t_max_px:
                tt = t if a.t_min_px <= t <= a.t_max_px else -t
                assert abs(a.force_n(tt) - b.force_n(tt)) < 0.01


def test_collect_sim_then_fit_the_csv_gives_a_file_the_daemon_loads(
    config: Config, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    csv = tmp_path / "samples.csv"
    assert main(["calibrate", "force", "--collect-sim", str(csv), "--seed", "5", "--quiet"]) == 0
    assert capsys.readouterr().err == ""  # --quiet: no progress lines
    lines = [x for x in csv.read_text().splitlines() if not x.startswith("#")]
    assert lines[0] == ",".join((*COLUMNS, "swab")) and len(lines) == 161  # on [sim.rig] swabs
    out = tmp_path / "force.json"
    assert main(["calibrate", "force", "--samples", str(csv), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "leave-one-swab-out cross-validation (4 swabs)" in captured.out
    assert "cross-validation fold 4/4" in captured.err  # progress on stderr
    loaded = load_daemon_calibrations(with_files(config, tmp_path, force="force.json")).force
    validation = loaded.provenance["validation"]
    assert validation["mean_error_n"] < 0.02 and validation["readings"] > 50
    assert loaded.provenance["samples_sha256"] and loaded.samples == 160


IMAGE_FROM_TOOL = np.array([[0.0, 1.0], [1.0, 0.0]])  # image u <- tool y, v <- tool x


def model_samples(noise_n: float, seed: int, per_direction: int = 20) -> SampleSet:
    """Readings of a known sensor: F = a1 t + a2 t|t| per axis, through a known mounting."""
    rng = np.random.default_rng(seed)
    coefficients = ((0.0036, 5.4e-5), (0.0036, 5.4e-5), (0.02, 2.2e-3))
    samples = []
    for axis in range(3):
        a1, a2 = coefficients[axis]
        for sign in (1.0, -1.0) if axis < 2 else (-1.0,):
            limit = 60.0 if axis < 2 else 10.0
            for t in np.linspace(0.05 * limit, limit, per_direction):
                force = sign * (a1 * t + a2 * t * t) + rng.normal(0.0, noise_n)
                if axis < 2:
                    tool = np.zeros(2)
                    tool[axis] = sign * t
                    du, dv = IMAGE_FROM_TOOL @ tool + rng.normal(0.0, 0.05, 2)
                    samples.append(CalibrationSample(axis, float(force), (du, dv, 0.0)))
                else:
                    samples.append(CalibrationSample(axis, float(force), (0.0, 0.0, t)))
    return SampleSet(samples, 19.0, "model")


def test_fit_from_a_csv_reproduces_the_model(tmp_path: Path) -> None:
    csv, out = tmp_path / "model.csv", tmp_path / "force.json"
    write_samples(csv, model_samples(0.002, seed=1), ["a known model"])
    assert main(["calibrate", "force", "--samples", str(csv), "--out", str(out), "--quiet"]) == 0
    cal = ForceCalibration.load(out)
    assert np.allclose(cal.image_to_tool, IMAGE_FROM_TOOL, atol=0.01)
    for axis, (a1, a2) in zip(cal.axes, ((0.0036, 5.4e-5),) * 2 + ((0.02, 2.2e-3),), strict=True):
        for t in (5.0, 10.0) if axis is cal.axes[2] else (10.0, 30.0, 55.0):
            t = -t if axis is cal.axes[2] else t  # z: pushed back, t < 0
            assert axis.force_n(t) == pytest.approx(a1 * t + a2 * t * abs(t), abs=0.003)


def test_poor_fit_is_refused_and_nothing_is_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    csv, out = tmp_path / "noisy.csv", tmp_path / "force.json"
    write_samples(csv, model_samples(0.05, seed=2), ["a gauge read badly"])
    assert main(["calibrate", "force", "--samples", str(csv), "--out", str(out), "--quiet"]) == 2
    err = one_line_error(capsys)
    assert "refused: mean error" in err and "nothing written" in err
    assert not out.exists()


def test_holdout_file_judges_the_fit(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fit_csv, held_csv, out = tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "f.json"
    write_samples(fit_csv, model_samples(0.002, seed=3), [])
    write_samples(held_csv, model_samples(0.002, seed=4, per_direction=12), [])
    args = ["calibrate", "force", "--samples", str(fit_csv), "--holdout", str(held_csv)]
    assert main([*args, "--out", str(out), "--quiet"]) == 0
    assert f"held-out readings ({held_csv})" in capsys.readouterr().out
    assert ForceCalibration.load(out).provenance["holdout"] == str(held_csv)


GOOD_ROWS = [
    f"{AXES[a]},{s * 0.01 * i:.3f},{i * (a == 1) * s:.1f},{i * (a == 0) * s:.1f},"
    f"{-i * 0.2 * (a == 2):.2f},19.0"
    for a in range(3)
    for s in ((1, -1) if a < 2 else (-1,))
    for i in range(1, 11)
]


H = ",".join(COLUMNS) + "\n"  # the header line


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (H + "x,abc,1,2,0,19\n", "line 2: column force_n: 'abc' is not a number"),
        (H + "x,0.1,1,nan,0,19\n", "line 2: column dy_px: 'nan' is not finite"),
        ("axis,force_n,dx_px,dy_px,gripper_kpa\nx,0.1,1,2,19\n", "line 1: missing column 'dr_px'"),
        (H.strip() + ",note\n", "line 1: unknown column 'note'"),
        ("# c\n" + H + "w,0.1,1,2,0,19\n", "line 3: column axis: 'w' is not x, y or z"),
        (H + "x,0.1,1,2\n", "line 2: 4 fields, the header (line 1) has 6"),
        (H + "\n".join(GOOD_ROWS[:25]) + "\n", "too few samples: need 10 per axis"),
        (
            H + "\n".join(GOOD_ROWS[:-1]) + "\nz,-0.1,0,0,-2,15.0\n",
            "column gripper_kpa: 15.0 differs from 19.0",
        ),
        ("# only a comment\n", "no header line"),
    ],
)
def test_malformed_csv_is_one_line_naming_row_and_column(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, message: str
) -> None:
    csv, out = tmp_path / "bad.csv", tmp_path / "force.json"
    csv.write_text(text)
    assert main(["calibrate", "force", "--samples", str(csv), "--out", str(out), "--quiet"]) == 2
    err = one_line_error(capsys)
    assert message in err and str(csv) in err
    assert not out.exists()


# -- versions ------------------------------------------------------------------------------
def test_wrong_version_files_are_rejected_in_one_line(config: Config, tmp_path: Path) -> None:
    data = json.loads((ROOT / "calibration" / "force.json").read_text())
    cases = {
        "v3.json": {**data, "format_version": 3},
        "v1.json": {k: v for k, v in data.items() if k not in ("format_version", "provenance")}
        | {"format": "swabd-force-calibration/1"},
        "bare.json": {k: v for k, v in data.items() if k != "provenance"},
    }
    expected = {"v3.json": "format_version 3 not supported", "v1.json": "format version 1"}
    expected["bare.json"] = "provenance missing"
    for name, content in cases.items():
        (tmp_path / name).write_text(json.dumps(content))
        with pytest.raises(ValueError, match=expected[name]) as info:
            load_daemon_calibrations(with_files(config, tmp_path, force=name))
        assert str(tmp_path / name) in str(info.value) and "\n" not in str(info.value)

    grip = json.loads((ROOT / "calibration" / "grip.json").read_text())
    (tmp_path / "grip.json").write_text(json.dumps({**grip, "format_version": 9}))
    with pytest.raises(ValueError, match="format_version 9 not supported"):
        load_daemon_calibrations(with_files(config, tmp_path, grip="grip.json"))
    (tmp_path / "grip.json").write_text(json.dumps({**grip, "image_px_per_mm": [[1, 2]]}))
    with pytest.raises(ValueError, match="finite 2x2"):
        load_daemon_calibrations(with_files(config, tmp_path, grip="grip.json"))

    shipped = CalibratedReference.load(ROOT / "calibration" / "reference.npz")
    plain = tmp_path / "plain.npz"
    shipped.frame.save(plain)  # a ReferenceFrame file: no kind, no provenance
    with pytest.raises(ValueError, match="not a calibrated bare-film reference"):
        load_daemon_calibrations(with_files(config, tmp_path, reference="plain.npz"))
    small = CalibratedReference(
        ReferenceFrame(np.zeros((240, 320, 3), np.float32), {}), shipped.provenance
    )
    small.save(tmp_path / "small.npz")
    with pytest.raises(ValueError, match=r"is 320x240, \[tactile\] expects 640x480"):
        load_daemon_calibrations(with_files(config, tmp_path, reference="small.npz"))
    np.savez(tmp_path / "v2.npz", kind=np.array("swabd-bare-film-reference"), format_version=2)
    with pytest.raises(ValueError, match="format_version 2 not supported"):
        load_daemon_calibrations(with_files(config, tmp_path, reference="v2.npz"))


def test_force_calibration_made_at_another_pressure_is_refused(
    config: Config, tmp_path: Path
) -> None:
    data = json.loads((ROOT / "calibration" / "force.json").read_text())
    (tmp_path / "f.json").write_text(json.dumps({**data, "gripper_kpa": 15.0}))
    bad = with_files(config, tmp_path, force="f.json")
    with pytest.raises(ValueError, match=r"made at 15\.0 kPa"):
        load_daemon_calibrations(bad)
    with pytest.raises(ValueError, match=r"made at 15\.0 kPa"):  # `swabd sim`: the same loader
        run_episodes(bad, episodes=1, seed=1, jobs=1)


# -- reference -----------------------------------------------------------------------------------
def test_reference_on_the_sim_waits_for_the_lights_and_writes_a_loadable_file(
    config: Config, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "reference.npz"
    assert main(["calibrate", "reference", "--sim", "--seed", "3", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "sensor vacuum settled" in err and "lights and camera settled" in err
    calibrations = load_daemon_calibrations(with_files(config, tmp_path, reference=out.name))
    assert calibrations.reference_check is not None
    settle = CalibratedReference.load(out).provenance["settle"]
    r = config.sim.rig
    # averaging began only once the warming lights had (nearly) settled: <= 5 % of their dip left
    left = r.lights_warmup_fraction * math.exp(
        -settle["lights_settled_s"] / r.lights_warmup_time_constant_s
    )
    assert left < 0.05
    assert settle["lights_settled_s"] >= settle["vacuum_settled_s"]
    # and it is the same film as a capture under settled light
    image = average_bare_film(config, seed=8, time_s=40.0)
    assert calibrations.reference_check(ReferenceFrame(image, {})) == ""


def average_bare_film(config: Config, seed: int, time_s: float) -> np.ndarray:
    renderer = make_renderer(config.sim.renderer, np.random.default_rng(seed))
    frames = [renderer.render(None, time_s + i / 60.0) for i in range(30)]
    return np.mean(frames, axis=0).astype(np.float32)


@pytest.fixture(scope="module")
def check(config: Config) -> ReferenceCheck:
    shipped = CalibratedReference.load(ROOT / "calibration" / "reference.npz")
    return ReferenceCheck(shipped, config.tactile, config.calibration.reference)


def test_reference_check_names_what_changed(config: Config, check: ReferenceCheck) -> None:
    image = average_bare_film(config, seed=9, time_s=100.0)
    assert check(ReferenceFrame(image, {})) == ""
    moved = cv2.warpAffine(image, np.float32([[1, 0, 6], [0, 1, 0]]), (640, 480))
    assert "camera moved" in check(ReferenceFrame(moved, {}))
    # (darker: the photometric film's brightest channel is near 255, brighter would clip it)
    assert "lighting differs" in check(ReferenceFrame(image * 0.6, {}))
    pressed = image.copy()
    cv2.circle(pressed, (300, 250), 14, (0.0, 0.0, 0.0), -1)
    pressed = (0.65 * pressed + 0.35 * image).astype(np.float32)  # the blob darkens by 35 %
    assert "patch at (300, 250) px" in check(ReferenceFrame(pressed, {}))


def test_prepare_capture_refused_by_the_check_is_not_used(
    config: Config, check: ReferenceCheck
) -> None:
    renderer = make_renderer(config.sim.renderer, np.random.default_rng(4))
    perception = Perception(config.tactile, config.force, load_force(config), {})
    perception.set_reference_check(check)

    def frame(i: int, shift_px: int) -> TactileFrame:
        image = renderer.render(None, 50.0 + i / 60.0)
        if shift_px:
            image = cv2.warpAffine(image, np.float32([[1, 0, shift_px], [0, 1, 0]]), (640, 480))
        return TactileFrame(image, i, 50.0 + i / 60.0)

    for i in range(config.tactile.reference_frames):  # the camera has moved by 6 px
        percept = perception.step(i * 0.016, frame(i, 6), Capture.REFERENCE)
    assert not percept.reference_ready and "camera moved" in percept.reference_error
    percept = perception.step(1.0, frame(100, 0), Capture.NONE)
    assert percept.reference_error == ""  # the error belongs to that capture request
    for i in range(200, 200 + config.tactile.reference_frames):
        percept = perception.step(i * 0.016, frame(i, 0), Capture.REFERENCE)
    assert percept.reference_ready and percept.reference_error == ""


# -- grip -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5, 6])
def test_grip_calibration_centres_a_seeded_off_centre_swab(config: Config, seed: int) -> None:
    rig = GripRig(config.sim, np.random.default_rng(seed))
    first = math.hypot(*rig.true_offset_px())
    s = config.calibration.grip
    image_to_tool = load_force(config).image_to_tool
    a, attempts = centre_swab(rig, config.tactile, s, image_to_tool, lambda _: None)
    assert first > s.tolerance_px  # there was something to correct
    residual = math.hypot(*attempts[-1].offset_px)
    assert residual <= s.tolerance_px and len(attempts) <= s.max_attempts
    assert rig.gripped and rig.grips == len(attempts)
    # the reported residual is what the swab really has (blob measurement noise ~0.1 px)
    assert math.hypot(*rig.true_offset_px()) == pytest.approx(residual, abs=0.3)
    # A maps placement to image: about the optics' scale (6 px/mm) and orthogonal
    scale = a / config.sim.sensor_optics.px_per_mm
    assert np.allclose(np.abs(np.linalg.svd(scale)[1]), 1.0, atol=0.3)


def test_grip_cli_writes_a_file_the_daemon_loads(
    config: Config, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "grip.json"
    assert main(["calibrate", "grip", "--sim", "--seed", "2", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "grip 1: blob" in captured.err and "residual" in captured.out
    grip = load_daemon_calibrations(with_files(config, tmp_path, grip=out.name)).grip
    assert grip is not None and grip.residual_px <= config.calibration.grip.tolerance_px
    assert grip.attempts >= 2 and math.hypot(*grip.initial_offset_px) > grip.tolerance_px
    # the stored map turns an offset into the shift that removes it
    shift = grip.shift_for_offset_mm(*grip.initial_offset_px)
    assert np.linalg.norm(shift) == pytest.approx(np.linalg.norm(grip.correction_mm), rel=0.3)


def test_grip_not_centred_in_the_allowed_grips_writes_nothing(
    config: Config, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    s = dataclasses.replace(config.calibration.grip, max_attempts=1)
    rig = GripRig(config.sim, np.random.default_rng(3))
    with pytest.raises(NotCentredError, match="off-centre after 1 grips"):
        centre_swab(rig, config.tactile, s, load_force(config).image_to_tool, print)
    text = CONFIG.read_text().replace("max_attempts = 5", "max_attempts = 1", 1)
    shipped = ROOT / "calibration" / "force.json"
    text = text.replace('"calibration/force.json"', f'"{shipped}"', 1)
    (tmp_path / "config.toml").write_text(text)
    out = tmp_path / "grip.json"
    args = ["--config", str(tmp_path / "config.toml"), "--sim", "--seed", "3", "--quiet"]
    assert main(["calibrate", "grip", *args, "--out", str(out)]) == 2
    assert "nothing written" in one_line_error(capsys)
    assert not out.exists()


def test_camera_settings_of_the_sim_reference(config: Config) -> None:
    shipped = CalibratedReference.load(ROOT / "calibration" / "reference.npz")
    bench = SensorBench(config.sim, np.random.default_rng(1))
    assert shipped.frame.camera_settings == bench.camera.negotiated()
    assert shipped.provenance["tool"] == "swabd calibrate reference"

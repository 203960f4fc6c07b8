"""swabd/sensing/tactile.py: contact extraction, reference frame, zero blob, Kalman filter.

Images come from the simulator's renderer with noise and lighting drift on, so the truth of
every blob is known.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from hal_sim.renderer import BlobTruth, TactileRenderer
from hal_sim.settings import RendererSettings
from swabd.core.config import ConfigError, parse_section
from swabd.core.hal import TactileFrame
from swabd.sensing.blob import BlobMeasurement, ContactStatus
from swabd.sensing.tactile import (
    BlobFilter,
    ContactExtractor,
    ReferenceBuilder,
    ReferenceFrame,
    TactileSettings,
    ZeroBlob,
    ZeroBlobBuilder,
)

ROOT = Path(__file__).resolve().parents[1]
FPS = 60.0


def _raw() -> dict:
    return tomllib.loads((ROOT / "config.toml").read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def settings() -> TactileSettings:
    return parse_section(TactileSettings, _raw()["tactile"], "tactile")


@pytest.fixture(scope="module")
def smoothing(settings: TactileSettings) -> TactileSettings:
    """The filter at a smoothing tuning (the shipped one favours following contact onsets)."""
    return dataclasses.replace(
        settings, filter_accel_psd_xy_px2_s3=200.0, filter_accel_psd_r_px2_s3=200.0
    )


@pytest.fixture(scope="module")
def renderer_settings() -> RendererSettings:
    return parse_section(RendererSettings, _raw()["sim"]["renderer"], "sim.renderer")


class Camera:
    """Renderer + frame numbering, like the simulated camera."""

    def __init__(self, renderer_settings: RendererSettings, seed: int = 0) -> None:
        self.renderer = TactileRenderer(renderer_settings, np.random.default_rng(seed))
        self.sequence = 0

    def frame(self, blob: BlobTruth | None, time_s: float | None = None) -> TactileFrame:
        self.sequence += 1
        t = self.sequence / FPS if time_s is None else time_s
        return TactileFrame(self.renderer.render(blob, t), self.sequence, t)


def _reference(settings: TactileSettings, camera: Camera) -> ReferenceFrame:
    builder = ReferenceBuilder(settings)
    while not builder.add(camera.frame(None)):
        pass
    return builder.result({"exposure_us": 5000.0, "mode": "MJPG"})


@pytest.fixture(scope="module")
def camera(renderer_settings: RendererSettings) -> Camera:
    return Camera(renderer_settings, seed=11)


@pytest.fixture(scope="module")
def reference(settings: TactileSettings, camera: Camera) -> ReferenceFrame:
    return _reference(settings, camera)


def _frame(image: np.ndarray, sequence: int = 1, time_s: float = 0.0) -> TactileFrame:
    return TactileFrame(image, sequence, time_s)


# -- config ------------------------------------------------------------------------------------


def blobs_across_the_film(
    settings: TactileSettings, radii: tuple[float, ...], rng: np.random.Generator
) -> list[BlobTruth]:
    """Blobs of each radius at the centre, half-way and at the edge of the sensing area, in 7
    directions, each jittered by up to half a pixel."""
    cu, cv = settings.sensing_centre_px
    reach = settings.sensing_radius_px - settings.mask_margin_px
    truths = []
    for r in radii:
        for angle in np.linspace(0.0, 2.0 * math.pi, 7, endpoint=False):
            for fraction in (0.0, 0.5, 1.0):
                dist = fraction * (reach - r - 2.0)
                truths.append(
                    BlobTruth(
                        cu + dist * math.cos(angle) + rng.uniform(-0.5, 0.5),
                        cv + dist * math.sin(angle) + rng.uniform(-0.5, 0.5),
                        r,
                    )
                )
    return truths


def test_config_section_parses(settings: TactileSettings) -> None:
    assert settings.coarse_step_px >= 1 and settings.polarity == "darker"


def test_dead_zone_must_be_below_half_threshold() -> None:
    raw = _raw()["tactile"]
    raw["dead_zone_fraction"] = raw["threshold_fraction"]
    with pytest.raises(ConfigError, match="dead_zone_fraction"):
        parse_section(TactileSettings, raw, "tactile")


# -- extraction accuracy -----------------------------------------------------------------------


def test_centre_and_radius_accurate_over_grid(
    settings: TactileSettings, camera: Camera, reference: ReferenceFrame
) -> None:
    """Positions all over the sensing area, radii 8-40 px, noise and drift on."""
    extractor = ContactExtractor(settings, reference)
    rng = np.random.default_rng(3)
    errors_c, errors_r = [], []
    for truth in blobs_across_the_film(settings, (8.0, 15.5, 27.3, 40.0), rng):
        # Drift time anywhere within the slow drift cycles.
        m = extractor.extract(camera.frame(truth, time_s=float(rng.uniform(0, 100))))
        assert m.status is ContactStatus.CONTACT, (truth, m)
        errors_c.append(math.hypot(m.x_px - truth.x_px, m.y_px - truth.y_px))
        errors_r.append(abs(m.r_px - truth.r_px))
        assert m.contrast > 1.0 and m.reason == ""
        assert m.area_px == pytest.approx(math.pi * m.r_px**2)
    assert max(errors_c) < 0.5 and max(errors_r) < 1.0
    assert np.median(errors_c) < 0.2


def test_measurement_carries_frame_identity(
    settings: TactileSettings, camera: Camera, reference: ReferenceFrame
) -> None:
    extractor = ContactExtractor(settings, reference)
    frame = camera.frame(BlobTruth(320.0, 240.0, 20.0))
    m = extractor.extract(frame)
    assert (m.frame_sequence, m.capture_time_s) == (frame.sequence, frame.capture_time_s)


def test_no_contact_on_bare_film_under_drift(
    settings: TactileSettings, camera: Camera, reference: ReferenceFrame
) -> None:
    extractor = ContactExtractor(settings, reference)
    for t in np.linspace(0.0, 60.0, 40):  # covers the drift periods
        m = extractor.extract(camera.frame(None, time_s=float(t)))
        assert m.status is ContactStatus.NO_CONTACT
        assert math.isnan(m.x_px) and math.isnan(m.r_px) and m.reason == ""


def test_tiny_blob_is_no_contact(
    settings: TactileSettings, camera: Camera, reference: ReferenceFrame
) -> None:
    extractor = ContactExtractor(settings, reference)
    m = extractor.extract(camera.frame(BlobTruth(320.0, 240.0, 1.5)))
    assert m.status is ContactStatus.NO_CONTACT


def test_blob_at_sensing_edge_is_invalid(
    settings: TactileSettings, camera: Camera, reference: ReferenceFrame
) -> None:
    extractor = ContactExtractor(settings, reference)
    cu, cv = settings.sensing_centre_px
    truth = BlobTruth(cu + settings.sensing_radius_px - 10.0, cv, 20.0)
    m = extractor.extract(camera.frame(truth))
    assert m.status is ContactStatus.INVALID and "edge" in m.reason


def test_difference_never_wraps(settings: TactileSettings, reference: ReferenceFrame) -> None:
    """A frame darker than the reference at the blob and brighter elsewhere (uint8 wrap-around
    would turn the brighter film into a huge 'darker' blob)."""
    extractor = ContactExtractor(settings, reference)
    image = np.clip(np.rint(reference.image * 1.04 + 3.0), 0, 255).astype(np.uint8)
    v, u = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
    inside = np.hypot(u - 250.0, v - 220.0) <= 20.0
    image[inside] = (reference.image[inside] * 0.6).astype(np.uint8)
    image[::2, ::2, 0] ^= 1  # a little texture so nothing looks frozen
    m = extractor.extract(_frame(image))
    assert m.status is ContactStatus.CONTACT
    assert abs(m.x_px - 250.0) < 0.5 and abs(m.y_px - 220.0) < 0.5
    assert abs(m.r_px - 20.0) < 1.0


# -- invalid frames ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        (lambda img: np.zeros_like(img), "black frame"),
        (lambda img: np.full_like(img, 255), "saturated frame"),
        (lambda img: img[::2, ::2].copy(), "wrong size 320x240"),
        (lambda img: img.astype(np.float32), "not uint8 BGR"),
        (lambda img: img[:, :, 0].copy(), "not uint8 BGR"),
    ],
)
def test_invalid_frames(
    settings: TactileSettings, camera: Camera, reference: ReferenceFrame, make, reason: str
) -> None:
    extractor = ContactExtractor(settings, reference)
    image = camera.frame(BlobTruth(320.0, 240.0, 20.0)).image
    m = extractor.extract(_frame(make(image)))
    assert m.status is ContactStatus.INVALID and m.reason == reason
    assert math.isnan(m.x_px)


def test_frozen_frame_invalid(
    settings: TactileSettings, camera: Camera, reference: ReferenceFrame
) -> None:
    extractor = ContactExtractor(settings, reference)
    frame = camera.frame(BlobTruth(320.0, 240.0, 20.0))
    assert extractor.extract(frame).status is ContactStatus.CONTACT
    again = extractor.extract(TactileFrame(frame.image.copy(), frame.sequence + 1, 1.0))
    assert again.status is ContactStatus.INVALID and again.reason == "frozen frame"
    # The camera recovers: the next live frame is measured again.
    assert extractor.extract(camera.frame(BlobTruth(320.0, 240.0, 20.0))).status is (
        ContactStatus.CONTACT
    )


def test_a_replayed_ring_of_buffers_is_invalid(
    settings: TactileSettings, camera: Camera, reference: ReferenceFrame
) -> None:
    """Issue 12 item 6: a camera replaying two stale buffers (A, B, A, B ...) passed the frozen
    check (consecutive frames differ) and read CONTACT 8/8. From its replay_min_repeats-th
    repeated frame on it is INVALID, for as long as it lasts."""
    extractor = ContactExtractor(settings, reference)
    k = settings.replay_min_repeats

    def replay(ring: list[TactileFrame], frames: int) -> list[BlobMeasurement]:
        first = ring[-1].sequence + 1
        return [
            extractor.extract(TactileFrame(ring[i % len(ring)].image, first + i, (first + i) / FPS))
            for i in range(frames)
        ]

    a, b = (camera.frame(BlobTruth(320.0, 240.0, 20.0)) for _ in range(2))
    assert extractor.extract(a).status is ContactStatus.CONTACT
    assert extractor.extract(b).status is ContactStatus.CONTACT
    replayed = replay([a, b], k + 8)
    statuses = [m.status for m in replayed]
    assert statuses == [ContactStatus.CONTACT] * (k - 1) + [ContactStatus.INVALID] * 9
    assert replayed[k - 1].reason == (
        f"replayed frame ({k} in a row equal to the one 2 back: a ring of stale buffers)"
    )
    # the camera recovering is measured again
    assert extractor.extract(camera.frame(BlobTruth(320.0, 240.0, 20.0))).status is (
        ContactStatus.CONTACT
    )
    # a ring as long as replay_ring_frames is caught too
    n = settings.replay_ring_frames
    ring = [camera.frame(BlobTruth(320.0, 240.0, 20.0)) for _ in range(n)]
    assert all(extractor.extract(f).status is ContactStatus.CONTACT for f in ring)
    last = replay(ring, k + 1)[-2:]
    assert [m.status for m in last] == [ContactStatus.INVALID] * 2
    assert f"equal to the one {n} back" in last[-1].reason
    # a longer ring is beyond this check (replay_ring_frames bounds its memory and cost)
    ring = [camera.frame(BlobTruth(320.0, 240.0, 20.0)) for _ in range(n + 1)]
    assert all(m.status is ContactStatus.CONTACT for m in replay(ring, 3 * (n + 1)))


def test_the_simulated_camera_at_rest_never_looks_replayed(
    settings: TactileSettings, renderer_settings: RendererSettings
) -> None:
    """The renderer draws its noise from a bank of noise_bank_size patterns: frames repeat a
    pattern within the ring, and only the lighting drift tells them apart. Over a whole gain
    drift period at 60 fps (including its turning points, where the drift is slowest) no frame
    equals a recent one."""
    cam = Camera(renderer_settings, seed=3)
    extractor = ContactExtractor(settings, _reference(settings, cam))
    frames = round(renderer_settings.drift_gain_period_s * FPS)
    reasons = {extractor.extract(cam.frame(None)).reason for _ in range(frames)}
    assert not [r for r in reasons if "replayed" in r or "frozen" in r]


def test_same_frame_again_returns_cached_measurement(
    settings: TactileSettings, camera: Camera, reference: ReferenceFrame
) -> None:
    extractor = ContactExtractor(settings, reference)
    frame = camera.frame(BlobTruth(320.0, 240.0, 20.0))
    assert extractor.extract(frame) is extractor.extract(frame)


def test_largest_of_two_blobs_is_the_contact(
    settings: TactileSettings, camera: Camera, reference: ReferenceFrame
) -> None:
    extractor = ContactExtractor(settings, reference)
    image = camera.frame(BlobTruth(250.0, 200.0, 25.0)).image
    small = camera.renderer.render(BlobTruth(400.0, 300.0, 9.0), camera.sequence / FPS)
    image[280:320, 380:420] = small[280:320, 380:420]
    m = extractor.extract(_frame(image))
    assert m.status is ContactStatus.CONTACT
    assert abs(m.x_px - 250.0) < 0.5 and abs(m.r_px - 25.0) < 1.0


def test_brighter_polarity(settings: TactileSettings, renderer_settings: RendererSettings) -> None:
    """A film that brightens where pressed (another silicone/lighting) works the same way."""
    bright = dataclasses.replace(
        renderer_settings, blob_darkening_fraction=-0.3, blob_ring_darkening_fraction=-0.1
    )
    tactile = dataclasses.replace(settings, polarity="brighter")
    camera = Camera(bright, seed=5)
    extractor = ContactExtractor(tactile, _reference(tactile, camera))
    truth = BlobTruth(350.4, 260.8, 17.0)
    m = extractor.extract(camera.frame(truth))
    assert m.status is ContactStatus.CONTACT
    assert math.hypot(m.x_px - truth.x_px, m.y_px - truth.y_px) < 0.5
    assert abs(m.r_px - truth.r_px) < 1.0
    assert extractor.extract(camera.frame(None)).status is ContactStatus.NO_CONTACT


def test_extractor_rejects_reference_of_other_size(settings: TactileSettings) -> None:
    small = ReferenceFrame(np.zeros((240, 320, 3), np.float32), {})
    with pytest.raises(ValueError, match="320x240"):
        ContactExtractor(settings, small)


# -- reference frame ---------------------------------------------------------------------------


def test_reference_builder_rejects_invalid_frames(
    settings: TactileSettings, camera: Camera
) -> None:
    builder = ReferenceBuilder(settings)
    good = camera.frame(None)
    assert not builder.add(good)
    assert not builder.add(good)  # the same image again: frozen
    assert not builder.add(_frame(np.zeros_like(good.image)))
    assert not builder.add(_frame(good.image[::2, ::2].copy()))
    assert builder.count == 1 and builder.rejected == 3
    with pytest.raises(RuntimeError, match="incomplete"):
        builder.result({})


def test_reference_averages_noise(
    settings: TactileSettings, camera: Camera, reference: ReferenceFrame
) -> None:
    single = camera.frame(None, time_s=reference_time(settings)).image.astype(np.float32)
    clean = camera.renderer.background
    inside = _sensing(settings)
    assert np.std((reference.image - clean)[inside]) < 0.5 * np.std((single - clean)[inside])
    assert reference.image.dtype == np.float32
    assert reference.camera_settings == {"exposure_us": 5000.0, "mode": "MJPG"}


def reference_time(settings: TactileSettings) -> float:
    """Mid-time of the module reference's frames (drift there is what it averaged)."""
    return settings.reference_frames / (2.0 * FPS)


def _sensing(settings: TactileSettings) -> np.ndarray:
    v, u = np.mgrid[0 : settings.image_height_px, 0 : settings.image_width_px]
    cu, cv = settings.sensing_centre_px
    return np.hypot(u - cu, v - cv) < settings.sensing_radius_px - settings.mask_margin_px


def test_reference_save_load_round_trip(reference: ReferenceFrame, tmp_path: Path) -> None:
    path = tmp_path / "reference.npz"
    reference.save(path)
    loaded = ReferenceFrame.load(path)
    assert np.array_equal(loaded.image, reference.image)
    assert loaded.camera_settings == reference.camera_settings
    assert (loaded.width_px, loaded.height_px) == (reference.width_px, reference.height_px)


def test_reference_corrupt_file_names_it(reference: ReferenceFrame, tmp_path: Path) -> None:
    path = tmp_path / "reference.npz"
    reference.save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])  # truncated
    with pytest.raises(ValueError, match=r"reference\.npz"):
        ReferenceFrame.load(path)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match=r"garbage\.npz"):
        ReferenceFrame.load(garbage)
    with pytest.raises(ValueError, match=r"missing\.npz"):
        ReferenceFrame.load(tmp_path / "missing.npz")
    other = tmp_path / "other.npz"
    np.savez(other, something=np.zeros(3))
    with pytest.raises(ValueError, match=r"other\.npz"):
        ReferenceFrame.load(other)


# -- zero blob ---------------------------------------------------------------------------------


def _contact(x: float, y: float, r: float, sequence: int = 0, t: float = 0.0) -> BlobMeasurement:
    return BlobMeasurement(ContactStatus.CONTACT, x, y, r, math.pi * r * r, 3.0, "", sequence, t)


def _status(status: ContactStatus, sequence: int = 0, t: float = 0.0) -> BlobMeasurement:
    nan = float("nan")
    reason = "black frame" if status is ContactStatus.INVALID else ""
    return BlobMeasurement(status, nan, nan, nan, 0.0, 0.0, reason, sequence, t)


def test_zero_blob_mean(settings: TactileSettings) -> None:
    builder = ZeroBlobBuilder(settings)
    rng = np.random.default_rng(0)
    n = settings.zero_blob_samples
    assert not builder.add(_status(ContactStatus.NO_CONTACT))
    assert builder.ignored == 1
    done = [
        builder.add(_contact(*(np.array([300, 250, 20]) + rng.normal(0, 0.05, 3))))
        for _ in range(n)
    ]
    assert done[-1] and not any(done[:-1])
    zero = builder.result()
    assert isinstance(zero, ZeroBlob)
    assert zero.x_px == pytest.approx(300, abs=0.05) and zero.r_px == pytest.approx(20, abs=0.05)
    assert builder.unstable_reason() == ""


def test_zero_blob_instability_reported(settings: TactileSettings) -> None:
    builder = ZeroBlobBuilder(settings)
    rng = np.random.default_rng(1)
    big = 3.0 * settings.zero_blob_max_std_px
    while not builder.add(_contact(300.0, 250.0 + rng.normal(0, big), 20.0)):
        pass
    assert builder.unstable_reason().startswith("zero blob unstable: std y")


def test_zero_blob_incomplete_raises(settings: TactileSettings) -> None:
    with pytest.raises(RuntimeError, match="incomplete"):
        ZeroBlobBuilder(settings).result()


def test_zero_blob_from_rendered_frames_is_stable(
    settings: TactileSettings, camera: Camera, reference: ReferenceFrame
) -> None:
    extractor = ContactExtractor(settings, reference)
    builder = ZeroBlobBuilder(settings)
    while not builder.add(extractor.extract(camera.frame(BlobTruth(330.2, 231.7, 12.0)))):
        pass
    assert builder.unstable_reason() == ""
    zero = builder.result()
    assert abs(zero.x_px - 330.2) < 0.2 and abs(zero.r_px - 12.0) < 0.3


# -- Kalman filter -----------------------------------------------------------------------------

CYCLE_S = 0.008


def test_filter_converges_to_constant_blob(smoothing: TactileSettings) -> None:
    settings = smoothing
    kf = BlobFilter(settings)
    rng = np.random.default_rng(2)
    out = kf.step(0.0, None)
    assert not out.valid and out.status is ContactStatus.INVALID
    truth = np.array([310.0, 220.0, 25.0])
    seq, raw_err, filt_err = 0, [], []
    for k in range(1, 600):
        t = k * CYCLE_S
        m = None
        if k % 2 == 0:  # camera at half the cycle rate, 10 ms latency
            seq += 1
            z = truth + rng.normal(0, settings.filter_meas_std_xy_px, 3)
            m = _contact(*z, seq, t - 0.01)
            if k > 300:
                raw_err.append(np.abs(z - truth))
        out = kf.step(t, m)
        if k > 300:
            filt_err.append(np.abs(np.array([out.x_px, out.y_px, out.r_px]) - truth))
    assert out.valid and out.status is ContactStatus.CONTACT and not out.gated
    assert np.all(np.mean(filt_err, axis=0) < 0.9 * np.mean(raw_err, axis=0))  # smoother
    assert abs(out.vx_px_s) < 5.0
    assert out.measurement_age_s == pytest.approx(0.01 + CYCLE_S, abs=1e-9)


def test_filter_equals_filterpy(settings: TactileSettings) -> None:
    """The scalar filter is filterpy's KalmanFilter (predict, Joseph-form update) on the
    6-state constant-velocity model: same state, covariance and gating, to rounding."""
    s = settings
    ref = KalmanFilter(dim_x=6, dim_z=3)
    ref.H = np.hstack((np.eye(3), np.zeros((3, 3))))
    ref.R = np.diag([s.filter_meas_std_xy_px**2] * 2 + [s.filter_meas_std_r_px**2])
    psd = (s.filter_accel_psd_xy_px2_s3,) * 2 + (s.filter_accel_psd_r_px2_s3,)

    def ref_predict(dt: float) -> None:
        ref.F, ref.Q = np.eye(6), np.zeros((6, 6))
        for i, q in enumerate(psd):
            ref.F[i, i + 3] = dt
            ref.Q[i, i] = q * dt**3 / 3.0
            ref.Q[i, i + 3] = ref.Q[i + 3, i] = q * dt**2 / 2.0
            ref.Q[i + 3, i + 3] = q * dt
        ref.predict()

    kf = BlobFilter(settings)
    rng = np.random.default_rng(7)
    t, state_t, gated, run = 0.0, 0.0, 0, 0

    def ref_reset(z: np.ndarray) -> None:
        ref.x = np.concatenate((z, np.zeros(3))).reshape(6, 1)
        ref.P = np.diag(
            [s.filter_meas_std_xy_px**2] * 2
            + [s.filter_meas_std_r_px**2]
            + [s.filter_init_vel_std_px_s**2] * 3
        )

    for seq in range(1, 400):
        t += float(rng.uniform(0.005, 0.03))
        z = np.array([300.0 + 30.0 * math.sin(t), 240.0 + 10.0 * t, 20.0])
        z += rng.normal(0, 0.2, 3)
        if seq % 37 == 0:
            z[0] += 40.0  # an outlier, gated
        out = kf.step(t, _contact(*z, seq, t))
        if seq == 1:
            ref_reset(z)
            state_t = t
            continue
        ref_predict(t - state_t)
        state_t = t
        innovation = z - ref.x[:3, 0]
        d2 = float(innovation @ np.linalg.solve(ref.P[:3, :3] + ref.R, innovation))
        assert out.gated == (d2 > s.filter_gate_chi2)
        if out.gated:
            gated, run = gated + 1, run + 1
            if run >= s.filter_max_gated:  # a persistent jump: both re-initialise
                ref_reset(z)
                run = 0
            continue
        run = 0
        ref.update(z.reshape(3, 1))
        got = [out.x_px, out.y_px, out.r_px, out.vx_px_s, out.vy_px_s, out.vr_px_s]
        np.testing.assert_allclose(got, ref.x[:, 0], rtol=1e-12, atol=1e-9)
        blocks = [[kf._p00[i], kf._p01[i], kf._p11[i]] for i in range(3)]
        expected = [[ref.P[i, i], ref.P[i, i + 3], ref.P[i + 3, i + 3]] for i in range(3)]
        np.testing.assert_allclose(blocks, expected, rtol=1e-12)
    assert gated >= 5  # the outliers were gated, by both


def test_filter_predicts_moving_blob_between_frames(smoothing: TactileSettings) -> None:
    """Camera at 30 fps, 25 ms latency, blob moving 20 px/s: the filtered value at the cycle
    time is closer to the truth than the last measurement held (the filter's own
    extrapolation, [tactile] latency_predictor = "blob")."""
    settings = dataclasses.replace(smoothing, latency_predictor="blob")
    kf = BlobFilter(settings)
    rng = np.random.default_rng(3)
    speed, latency, period = 20.0, 0.025, 1.0 / 30.0
    err_filter, err_hold = [], []
    last: BlobMeasurement | None = None
    next_frame, seq = 0.0, 0
    for k in range(500):
        t = k * CYCLE_S
        m = None
        if t >= next_frame + latency:
            seq += 1
            x = 200.0 + speed * next_frame + rng.normal(0, 0.1)
            m = last = _contact(x, 240.0, 20.0, seq, next_frame)
            next_frame += period
        out = kf.step(t, m)
        if k > 200 and last is not None:
            truth = 200.0 + speed * t
            err_filter.append(abs(out.x_px - truth))
            err_hold.append(abs(last.x_px - truth))
    assert np.mean(err_filter) < 0.3 * np.mean(err_hold)
    assert out.vx_px_s == pytest.approx(speed, abs=2.0)


def _settle(kf: BlobFilter, x: float, frames: int = 60) -> tuple[int, float]:
    seq, t = 0, 0.0
    for seq in range(1, frames + 1):
        t = seq * 2 * CYCLE_S
        kf.step(t, _contact(x, 240.0, 20.0, seq, t))
    return seq, t


def test_filter_gates_single_outlier(settings: TactileSettings) -> None:
    kf = BlobFilter(settings)
    seq, t = _settle(kf, 300.0)
    out = kf.step(t + 0.016, _contact(340.0, 240.0, 20.0, seq + 1, t + 0.016))
    assert out.gated and abs(out.x_px - 300.0) < 0.1 and out.valid
    out = kf.step(t + 0.032, _contact(300.0, 240.0, 20.0, seq + 2, t + 0.032))
    assert not out.gated and abs(out.x_px - 300.0) < 0.1


def test_filter_follows_persistent_jump(settings: TactileSettings) -> None:
    kf = BlobFilter(settings)
    seq, t = _settle(kf, 300.0)
    n = settings.filter_max_gated
    for k in range(1, n):
        out = kf.step(t + k * 0.016, _contact(340.0, 240.0, 20.0, seq + k, t + k * 0.016))
        assert out.gated and abs(out.x_px - 300.0) < 0.1
    out = kf.step(t + n * 0.016, _contact(340.0, 240.0, 20.0, seq + n, t + n * 0.016))
    assert abs(out.x_px - 340.0) < 0.1 and out.valid


def test_filter_valid_flag_rules(settings: TactileSettings) -> None:
    kf = BlobFilter(settings)
    seq, t = _settle(kf, 300.0)
    max_age = settings.filter_valid_max_age_s
    # INVALID frames: valid while the last good measurement is young enough.
    out = kf.step(t + 0.5 * max_age, _status(ContactStatus.INVALID, seq + 1, t))
    assert out.valid and out.status is ContactStatus.INVALID
    out = kf.step(t + 1.5 * max_age, None)
    assert not out.valid and out.measurement_age_s == pytest.approx(1.5 * max_age)
    assert abs(out.x_px - 300.0) < 0.1  # held, not extrapolated for ever
    # A good measurement makes it valid again without re-initialising.
    t2 = t + 2.0 * max_age
    out = kf.step(t2, _contact(300.0, 240.0, 20.0, seq + 2, t2))
    assert out.valid
    # NO_CONTACT: invalid at once; the next contact re-initialises at the new blob.
    out = kf.step(t2 + CYCLE_S, _status(ContactStatus.NO_CONTACT, seq + 3, t2 + CYCLE_S))
    assert not out.valid and out.status is ContactStatus.NO_CONTACT
    t3 = t2 + 2 * CYCLE_S
    out = kf.step(t3, _contact(100.0, 100.0, 10.0, seq + 4, t3))
    assert out.valid and not out.gated and (out.x_px, out.y_px, out.r_px) == (100.0, 100.0, 10.0)


def test_filter_ignores_repeated_measurement(settings: TactileSettings) -> None:
    kf = BlobFilter(settings)
    seq, t = _settle(kf, 300.0)
    m = _contact(340.0, 240.0, 20.0, seq, t)  # same sequence as the last one: not new
    for k in range(1, 2 * settings.filter_max_gated + 2):
        out = kf.step(t + k * CYCLE_S, m)
    assert not out.gated and abs(out.x_px - 300.0) < 0.1


def test_filter_on_rendered_frames(
    settings: TactileSettings, renderer_settings: RendererSettings
) -> None:
    """End to end: renderer -> extractor -> filter on a blob moving in a circle."""
    camera = Camera(dataclasses.replace(renderer_settings), seed=21)
    extractor = ContactExtractor(settings, _reference(settings, camera))
    kf = BlobFilter(settings)
    errors = []
    frame_period = 1.0 / FPS
    next_frame = 1.0
    for k in range(125, 400):
        t = k * CYCLE_S
        m = None
        truth_at = lambda s: BlobTruth(320 + 50 * math.cos(s), 240 + 50 * math.sin(s), 20.0)  # noqa: E731
        if t >= next_frame:
            camera.sequence += 1
            frame = TactileFrame(
                camera.renderer.render(truth_at(next_frame), next_frame),
                camera.sequence,
                next_frame,
            )
            m = extractor.extract(frame)
            next_frame += frame_period
        out = kf.step(t, m)
        if k > 250:
            truth = truth_at(t)
            errors.append(math.hypot(out.x_px - truth.x_px, out.y_px - truth.y_px))
    assert out.valid and np.median(errors) < 0.5


def test_with_the_arm_predictor_the_filter_reports_its_state_at_the_exposure(
    smoothing: TactileSettings,
) -> None:
    """[tactile] latency_predictor = "arm": the filter does not extrapolate; its blob is the
    state at the last frame's exposure (state_time_s), which the arm's motion carries on."""
    kf = BlobFilter(dataclasses.replace(smoothing, latency_predictor="arm"))
    for seq in range(1, 6):
        exposure = seq / 60.0
        out = kf.step(exposure + 0.04, _contact(200.0 + seq, 240.0, 20.0, seq, exposure))
    assert out.state_time_s == pytest.approx(5 / 60.0)
    later = kf.step(5 / 60.0 + 0.06, None)
    assert later.x_px == out.x_px and later.state_time_s == out.state_time_s
    assert later.vx_px_s > 0.0  # the rate is still estimated (the AVF and the log read it)

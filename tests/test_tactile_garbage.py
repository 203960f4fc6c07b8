"""Garbage camera frames are INVALID with a named reason, never CONTACT (issue 5, "Bad input:
camera").

The reference is captured from hal_sim's renderer (noise and drift on). Garbage: noise, salt
and pepper, stripes, checkerboards, another scene, constant frames, the film shifted, a global
brightness jump, local artefacts (a line, a ring, a huge disc), malformed arrays. Real contact
frames (all positions and radii, more noise, JPEG, moderate lighting drift) must stay CONTACT.
Everything is seeded.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import cv2
import numpy as np
import pytest

from hal_sim.renderer import BlobTruth
from hal_sim.settings import RendererSettings
from swabd.core.config import ConfigError, parse_section
from swabd.core.hal import TactileFrame
from swabd.sensing.blob import ContactStatus
from swabd.sensing.tactile import (
    BlobFilter,
    ContactExtractor,
    ReferenceBuilder,
    ReferenceFrame,
    TactileSettings,
)
from tests.test_tactile import FPS, _raw, _reference
from tests.test_tactile import Camera as TactileCamera

H, W = 480, 640
MISMATCH = "frame does not match the reference"
LIGHTING = "lighting changed"


@pytest.fixture(scope="module")
def settings() -> TactileSettings:
    return parse_section(TactileSettings, _raw()["tactile"], "tactile")


@pytest.fixture(scope="module")
def renderer_settings() -> RendererSettings:
    return parse_section(RendererSettings, _raw()["sim"]["renderer"], "sim.renderer")


class Camera(TactileCamera):
    """The simulated sensor camera, handing out images to corrupt before they become frames."""

    def image(self, blob: BlobTruth | None = None, time_s: float = 1.0) -> np.ndarray:
        return self.renderer.render(blob, time_s)

    def framed(self, image: np.ndarray) -> TactileFrame:
        self.sequence += 1
        return TactileFrame(image, self.sequence, self.sequence / FPS)


@pytest.fixture(scope="module")
def camera(renderer_settings: RendererSettings) -> Camera:
    return Camera(renderer_settings, seed=21)


@pytest.fixture(scope="module")
def reference(settings: TactileSettings, camera: Camera) -> ReferenceFrame:
    return _reference(settings, camera)


@pytest.fixture
def extractor(settings: TactileSettings, reference: ReferenceFrame) -> ContactExtractor:
    return ContactExtractor(settings, reference)


def _u8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def _disc(cx: float, cy: float, r: float) -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W]
    return np.hypot(u - cx, v - cy) <= r


# ---- garbage generators: (rng, camera) -> image -------------------------------------------

Make = Callable[[np.random.Generator, Camera], np.ndarray]


def _noise(lo: int, hi: int) -> Make:
    return lambda rng, cam: rng.integers(lo, hi, (H, W, 3), dtype=np.uint8)


def _grey_noise(rng: np.random.Generator, cam: Camera) -> np.ndarray:
    return np.repeat(rng.integers(0, 256, (H, W, 1), dtype=np.uint8), 3, axis=2)


def _salt_and_pepper(density: float) -> Make:
    def make(rng: np.random.Generator, cam: Camera) -> np.ndarray:
        image = cam.image(BlobTruth(320.0, 240.0, 20.0))
        hit = rng.random((H, W)) < density
        image[hit] = np.where(rng.random(int(hit.sum())) < 0.5, 0, 255)[:, None]
        return image

    return make


def _pepper(density: float) -> Make:
    def make(rng: np.random.Generator, cam: Camera) -> np.ndarray:
        image = cam.image(None)
        image[rng.random((H, W)) < density] = 0
        return image

    return make


def _stripes(axis: int) -> Make:
    def make(rng: np.random.Generator, cam: Camera) -> np.ndarray:
        n = H if axis == 0 else W
        widths = rng.integers(2, 40, n)
        levels = rng.integers(0, 256, n).astype(np.uint8)
        index = np.repeat(np.arange(n), widths)[:n]
        line = levels[index]
        grey = np.broadcast_to(line[:, None] if axis == 0 else line[None, :], (H, W))
        return np.repeat(grey[:, :, None], 3, axis=2).copy()

    return make


def _checkerboard(rng: np.random.Generator, cam: Camera) -> np.ndarray:
    size = int(rng.integers(2, 64))
    lo, hi = sorted(rng.integers(0, 256, 2))
    board = ((np.arange(H)[:, None] // size + np.arange(W)[None, :] // size) % 2).astype(bool)
    return np.repeat(np.where(board, hi, lo).astype(np.uint8)[:, :, None], 3, axis=2)


def _gradient(rng: np.random.Generator, cam: Camera) -> np.ndarray:
    """Another scene: a linear colour gradient in a random direction, with a little noise."""
    angle = rng.uniform(0, 2 * math.pi)
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    t = (u * math.cos(angle) + v * math.sin(angle)) / (W + H)
    start, end = rng.uniform(30, 230, 3), rng.uniform(30, 230, 3)
    image = start + (t - t.min())[:, :, None] / np.ptp(t) * (end - start)
    return _u8(image + rng.normal(0, 2, (H, W, 3)))


def _constant(level: int) -> Make:
    return lambda rng, cam: np.full((H, W, 3), level, np.uint8)


def _shifted(du: int, dv: int, blob: bool) -> Make:
    def make(rng: np.random.Generator, cam: Camera) -> np.ndarray:
        image = cam.image(BlobTruth(330.0, 250.0, 22.0) if blob else None)
        return np.roll(image, (dv, du), axis=(0, 1))

    return make


def _brightness(factor: float, blob: bool) -> Make:
    def make(rng: np.random.Generator, cam: Camera) -> np.ndarray:
        image = cam.image(BlobTruth(300.0, 260.0, 25.0) if blob else None)
        return _u8(image.astype(np.float32) * factor)

    return make


def _flipped(rng: np.random.Generator, cam: Camera) -> np.ndarray:
    return cam.image(BlobTruth(300.0, 220.0, 20.0))[::-1, ::-1].copy()


def _channels_swapped(rng: np.random.Generator, cam: Camera) -> np.ndarray:
    return cam.image(BlobTruth(300.0, 220.0, 20.0))[:, :, ::-1].copy()


def _darkened(where: Callable[[], np.ndarray]) -> Make:
    """A local dark artefact on the bare film (dirt, a decoding glitch), 40 % darker."""

    def make(rng: np.random.Generator, cam: Camera) -> np.ndarray:
        image = cam.image(None).astype(np.float32)
        image[where()] *= 0.6
        return _u8(image)

    return make


def _line() -> np.ndarray:
    mask = np.zeros((H, W), bool)
    mask[236:244, 250:390] = True  # 8 x 140 px
    return mask


def _ring() -> np.ndarray:
    return _disc(320.0, 240.0, 45.0) & ~_disc(320.0, 240.0, 33.0)


def _cross() -> np.ndarray:
    mask = np.zeros((H, W), bool)
    mask[200:280, 312:328] = True
    mask[232:248, 280:360] = True
    return mask


GARBAGE: dict[str, tuple[Make, tuple[str, ...]]] = {
    "uniform-noise": (_noise(0, 256), (MISMATCH,)),
    "dim-noise": (_noise(60, 120), (MISMATCH,)),
    "narrow-noise": (_noise(90, 140), (MISMATCH,)),
    "grey-noise": (_grey_noise, (MISMATCH,)),
    "salt-and-pepper-5%": (_salt_and_pepper(0.05), ("saturated frame", MISMATCH)),
    "salt-and-pepper-20%": (_salt_and_pepper(0.2), ("saturated frame", MISMATCH)),
    "pepper-5%": (_pepper(0.05), (MISMATCH,)),
    "pepper-30%": (_pepper(0.3), (MISMATCH,)),
    "horizontal-stripes": (_stripes(0), (MISMATCH, "black frame", "saturated frame")),
    "vertical-stripes": (_stripes(1), (MISMATCH, "black frame", "saturated frame")),
    "checkerboard": (_checkerboard, (MISMATCH, "black frame", "saturated frame")),
    "another-scene-gradient": (_gradient, (MISMATCH,)),
    "all-black": (_constant(0), ("black frame",)),
    "all-white": (_constant(255), ("saturated frame",)),
    "grey-30": (_constant(30), (MISMATCH,)),
    "grey-128": (_constant(128), (MISMATCH,)),
    "grey-220": (_constant(220), (MISMATCH,)),
    "shift-40-u": (_shifted(40, 0, False), (MISMATCH,)),
    "shift-40-v": (_shifted(0, 40, False), (MISMATCH,)),
    "shift-100-diagonal": (_shifted(100, -100, True), (MISMATCH,)),
    "shift-200-u-with-blob": (_shifted(200, 0, True), (MISMATCH,)),
    "brightness-minus-40%": (_brightness(0.6, False), (LIGHTING,)),
    "brightness-plus-40%": (_brightness(1.4, False), (LIGHTING, "saturated frame")),
    "contact-brightness-minus-40%": (_brightness(0.6, True), (LIGHTING,)),
    "contact-brightness-plus-40%": (_brightness(1.4, True), (LIGHTING, "saturated frame")),
    "flipped": (_flipped, (MISMATCH,)),
    "channels-swapped": (_channels_swapped, (MISMATCH,)),
    "dark-cross": (_darkened(_cross), ("blob not round",)),
    "huge-disc": (_darkened(lambda: _disc(320.0, 240.0, 120.0)), ("blob too large",)),
    "large-disc": (_darkened(lambda: _disc(320.0, 240.0, 90.0)), ("blob too large",)),
}


@pytest.mark.parametrize("name", list(GARBAGE))
def test_garbage_is_invalid_with_a_named_reason(
    name: str, extractor: ContactExtractor, camera: Camera
) -> None:
    make, reasons = GARBAGE[name]
    rng = np.random.default_rng(sum(map(ord, name)))  # seeded per case, stable across runs
    for draw in range(5):  # several draws of the same kind
        m = extractor.extract(camera.framed(make(rng, camera)))
        assert m.status is ContactStatus.INVALID, (name, m)
        # a deterministic image drawn again (the renderer at one time repeats its noise bank's
        # patterns) is, first of all, a frozen camera or one replaying stale buffers
        allowed = reasons if draw == 0 else (*reasons, "frozen frame", "replayed frame")
        assert m.reason.startswith(allowed), (name, draw, m.reason)
        assert math.isnan(m.x_px) and math.isnan(m.r_px) and m.area_px == 0.0


@pytest.mark.parametrize("where", [_ring, _line], ids=["ring", "line"])
def test_ring_and_line_artefacts_are_never_a_contact(
    extractor: ContactExtractor, camera: Camera, where: Callable[[], np.ndarray]
) -> None:
    """A ring or a thin line has no dark core where its extent is centred: NO_CONTACT (the
    contrast check) or INVALID ('blob not round'), never CONTACT."""
    m = extractor.extract(camera.framed(_darkened(where)(np.random.default_rng(0), camera)))
    assert m.status is not ContactStatus.CONTACT, m
    assert m.status is ContactStatus.NO_CONTACT or m.reason.startswith("blob not round"), m


def test_garbage_never_makes_the_filtered_blob_valid(
    extractor: ContactExtractor, settings: TactileSettings, camera: Camera
) -> None:
    kalman = BlobFilter(settings)
    rng = np.random.default_rng(4)
    names = list(GARBAGE)
    for i in range(60):
        make, _ = GARBAGE[names[i % len(names)]]
        frame = camera.framed(make(rng, camera))
        blob = kalman.step(frame.capture_time_s, extractor.extract(frame))
        assert not blob.valid and math.isnan(blob.x_px)


# ---- random compositions: without a blob, never CONTACT ------------------------------------

BLOBLESS = [
    "uniform-noise", "dim-noise", "narrow-noise", "grey-noise", "pepper-5%", "pepper-30%",
    "horizontal-stripes", "vertical-stripes", "checkerboard", "another-scene-gradient",
    "all-black", "all-white", "grey-30", "grey-128", "grey-220", "shift-40-u", "shift-40-v",
    "brightness-minus-40%", "brightness-plus-40%",
]  # fmt: skip


def test_random_blobless_compositions_are_never_contact(
    extractor: ContactExtractor, camera: Camera
) -> None:
    """300 seeded frames built from bare film and garbage (blends, gains, shifts, stripes,
    noise patches): whatever comes out, it is never CONTACT."""
    rng = np.random.default_rng(99)
    garbage = [GARBAGE[name][0] for name in BLOBLESS]
    statuses: dict[ContactStatus, int] = dict.fromkeys(ContactStatus, 0)
    for _ in range(300):
        film = camera.image(None, float(rng.uniform(0, 60))).astype(np.float32)
        junk = garbage[int(rng.integers(len(garbage)))](rng, camera).astype(np.float32)
        kind = int(rng.integers(4))
        if kind == 0:  # blend: more garbage than film
            alpha = rng.uniform(0.5, 1.0)
            image = (1 - alpha) * film + alpha * junk
        elif kind == 1:  # gain and offset far beyond the drift
            image = film * rng.choice([0.5, 0.65, 1.35, 1.6]) + rng.uniform(-10, 10)
        elif kind == 2:  # a patch of noise over a third of the film
            image = film.copy()
            y, x = int(rng.integers(0, H // 2)), int(rng.integers(0, W // 2))
            image[y : y + H // 2, x : x + W // 2] = junk[y : y + H // 2, x : x + W // 2]
        else:  # the film shifted by many pixels
            du, dv = (int(d) for d in rng.integers(30, 200, 2) * rng.choice([-1, 1], 2))
            image = np.roll(film, (dv, du), axis=(0, 1))
        m = extractor.extract(camera.framed(_u8(image)))
        statuses[m.status] += 1
        assert m.status is not ContactStatus.CONTACT, (kind, m)
        if m.status is ContactStatus.INVALID:
            assert m.reason
    assert statuses[ContactStatus.INVALID] > 250, statuses


# ---- malformed arrays ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        (lambda img: img[::2, ::2].copy(), "wrong size 320x240"),
        (lambda img: np.zeros((480, 641, 3), np.uint8), "wrong size 641x480"),
        (lambda img: np.zeros((0, 0, 3), np.uint8), "wrong size 0x0"),
        (lambda img: img.transpose(1, 0, 2), "wrong size 480x640"),
        (lambda img: img.astype(np.float32), "not uint8 BGR"),
        (lambda img: img.astype(np.float64) / 255.0, "not uint8 BGR"),
        (lambda img: img.astype(np.uint16) * 256, "not uint8 BGR"),
        (lambda img: img.astype(np.int8), "not uint8 BGR"),
        (lambda img: img > 128, "not uint8 BGR"),
        (lambda img: img[:, :, 0].copy(), "not uint8 BGR"),
        (lambda img: img[:, :, :2].copy(), "not uint8 BGR"),
        (lambda img: np.dstack([img, img[:, :, :1]]), "not uint8 BGR"),
        (lambda img: img[None], "not uint8 BGR"),
        (lambda img: img.tolist()[:2], "not uint8 BGR"),
        (lambda img: None, "not uint8 BGR"),
        (lambda img: b"\xff\xd8 jpeg bytes", "not uint8 BGR"),
    ],
    ids=[
        "half-size", "one-column-more", "empty", "transposed", "float32", "float64", "uint16",
        "int8", "bool", "one-channel-2d", "two-channels", "four-channels", "4d", "list",
        "none", "bytes",
    ],
)  # fmt: skip
def test_malformed_arrays_are_invalid(
    extractor: ContactExtractor, camera: Camera, make: Callable, reason: str
) -> None:
    image = camera.image(BlobTruth(320.0, 240.0, 20.0))
    m = extractor.extract(camera.framed(make(image)))
    assert m.status is ContactStatus.INVALID and m.reason == reason


@pytest.mark.parametrize(
    "view",
    [
        lambda img: np.repeat(img, 2, axis=1)[:, ::2],  # strided columns
        lambda img: np.repeat(img, 2, axis=0)[::2],  # strided rows
        np.asfortranarray,
        lambda img: np.ascontiguousarray(img[::-1])[::-1],  # negative row stride
        lambda img: np.ascontiguousarray(img[:, :, ::-1])[:, :, ::-1],  # negative channel stride
        lambda img: np.frombuffer(img.tobytes(), np.uint8).reshape(H, W, 3),  # read-only
    ],
    ids=["strided-columns", "strided-rows", "fortran", "negative-rows", "negative-channels",
         "read-only"],
)  # fmt: skip
def test_non_contiguous_arrays_are_measured_like_their_copy(
    settings: TactileSettings, reference: ReferenceFrame, camera: Camera, view: Callable
) -> None:
    """Memory layout is not content: a valid frame in any layout gives the measurement of its
    contiguous copy, and garbage in any layout stays INVALID; nothing raises."""
    for image in (
        camera.image(BlobTruth(310.0, 250.0, 21.0)),
        np.random.default_rng(1).integers(0, 256, (H, W, 3), dtype=np.uint8),
    ):
        odd = view(image)
        assert np.array_equal(odd, image)
        a = ContactExtractor(settings, reference).extract(camera.framed(odd))
        b = ContactExtractor(settings, reference).extract(camera.framed(image.copy()))
        assert (a.status, a.reason) == (b.status, b.reason)
        if a.status is ContactStatus.CONTACT:
            assert (a.x_px, a.y_px, a.r_px) == pytest.approx((b.x_px, b.y_px, b.r_px), abs=1e-9)


# ---- real contact frames stay CONTACT --------------------------------------------------------


@pytest.mark.parametrize(
    ("noise_levels", "jpeg_quality"), [(2.0, 0), (4.0, 0), (4.0, 75)], ids=["sim", "2x", "jpeg"]
)
def test_real_contacts_stay_contact(
    settings: TactileSettings,
    renderer_settings: RendererSettings,
    noise_levels: float,
    jpeg_quality: int,
) -> None:
    """Radii 8-40 px all over the sensing area, drift and lighting within its range, sensor
    noise up to twice the simulated one, MJPG-like compression."""
    cam = Camera(dataclasses.replace(renderer_settings, noise_std_levels=noise_levels), seed=7)

    def encode(image: np.ndarray) -> np.ndarray:
        if not jpeg_quality:
            return image
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        assert ok
        return cv2.imdecode(buf, cv2.IMREAD_COLOR)

    builder = ReferenceBuilder(settings)
    while not builder.add(cam.framed(encode(cam.image(None, cam.sequence / FPS)))):
        pass
    extractor = ContactExtractor(settings, builder.result({}))
    cu, cv = settings.sensing_centre_px
    reach = settings.sensing_radius_px - settings.mask_margin_px
    worst_mismatch, worst_roundness = 0.0, 1.0
    truths = [
        BlobTruth(cu + dist * math.cos(angle), cv + dist * math.sin(angle), r)
        for r in (8.0, 14.0, 23.0, 31.0, 40.0)
        for angle in np.linspace(0.0, 2 * math.pi, 8, endpoint=False)
        for dist in (fraction * (reach - r - 4.0) for fraction in (0.0, 0.5, 0.9))
    ]
    # a sequence, as a camera delivers it: the renderer's drift over 100 s and an extra
    # lighting gain drifting from 0.9 to 1.1 (drift is slow: a jump is a fault of its own)
    times = np.linspace(0.0, 100.0, len(truths))
    gains = np.linspace(0.9, 1.1, len(truths))
    for truth, time_s, gain in zip(truths, times, gains, strict=True):
        image = encode(cam.image(truth, float(time_s)))
        m = extractor.extract(cam.framed(_u8(image.astype(np.float32) * gain)))
        assert m.status is ContactStatus.CONTACT, (truth, m)
        assert math.hypot(m.x_px - truth.x_px, m.y_px - truth.y_px) < 1.0
        mismatch, _, roundness = extractor.plausibility
        worst_mismatch = max(worst_mismatch, mismatch)
        worst_roundness = min(worst_roundness, roundness)
    # the margins to the thresholds (documented in config.toml)
    assert worst_mismatch < settings.mismatch_max_fraction / 5
    assert worst_roundness > settings.min_blob_roundness_fraction + 0.15


def test_bare_film_stays_no_contact_under_drift(
    extractor: ContactExtractor, camera: Camera
) -> None:
    for t in np.linspace(0.0, 80.0, 30):
        m = extractor.extract(camera.framed(camera.image(None, float(t))))
        assert m.status is ContactStatus.NO_CONTACT, m
        mismatch, gain, roundness = extractor.plausibility
        assert mismatch < 0.01 and abs(gain - 1.0) < 0.15 and math.isnan(roundness)


def test_plausibility_keys_are_validated() -> None:
    raw = _raw()["tactile"]
    raw["max_blob_area_px2"] = raw["min_blob_area_px2"]
    with pytest.raises(ConfigError, match="max_blob_area_px2"):
        parse_section(TactileSettings, raw, "tactile")
    raw = _raw()["tactile"]
    raw["mismatch_max_fraction"] = 1.5
    with pytest.raises(ConfigError, match=r"tactile\.mismatch_max_fraction = 1\.5"):
        parse_section(TactileSettings, raw, "tactile")

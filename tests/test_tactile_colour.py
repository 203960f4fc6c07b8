"""swabd/sensing/tactile_colour.py: contacts on RGB-lit film images (issue 14 item 2)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from hal_sim.photometric import PhotometricRenderer
from hal_sim.renderer import BlobTruth, TactileRenderer
from swabd.app.registry import load
from swabd.core.config import ConfigError, parse_section
from swabd.core.hal import TactileFrame
from swabd.sensing.blob import ContactStatus
from swabd.sensing.tactile import (
    ColourSettings,
    ReferenceBuilder,
    ReferenceFrame,
    TactileSettings,
    film_geometry,
)
from swabd.sensing.tactile_colour import ColourContactExtractor
from swabd.sensing.tactile_fcn import extractor_factory

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def config():
    return load(ROOT / "config.toml")


@pytest.fixture(scope="module")
def tactile(config) -> TactileSettings:
    return dataclasses.replace(config.tactile, extractor="colour")


def _reference(tactile: TactileSettings, renderer) -> ReferenceFrame:
    builder = ReferenceBuilder(tactile)
    i = 0
    while not builder.add(TactileFrame(renderer.render(None, i / 60.0), i, i / 60.0)):
        i += 1
    return builder.result({"source": "test"})


def _photometric(config, seed: int, **photometric):
    s = dataclasses.replace(
        config.sim.renderer,
        model="photometric",
        noise_bank_size=2,
        photometric=dataclasses.replace(config.sim.renderer.photometric, **photometric),
    )
    return PhotometricRenderer(s, np.random.default_rng(seed))


@pytest.fixture(scope="module")
def one_sided(config, tactile):
    """Two strips, both on the +u side (red at -40 deg, green at +40 deg): the film is lit
    from one side, brighter toward it."""
    r = _photometric(
        config,
        11,
        light_azimuths_deg=(-40.0, 40.0),
        light_bgr=((30.0, 40.0, 200.0), (40.0, 190.0, 40.0)),
        light_falloff_fraction=0.4,
        ambient_bgr=(40.0, 40.0, 40.0),
    )
    return r, _reference(tactile, r)


def _frame(image: np.ndarray, n: int = 1) -> TactileFrame:
    return TactileFrame(image, n, n / 60.0)


def test_the_factory_builds_the_colour_extractor(tactile, one_sided) -> None:
    _, reference = one_sided
    assert isinstance(extractor_factory(tactile)(reference), ColourContactExtractor)


def test_bad_colour_settings_are_one_line_errors(config) -> None:
    raw = {
        f.name: getattr(config.tactile.colour, f.name) for f in dataclasses.fields(ColourSettings)
    }
    raw["edge_level_fraction"] = 2.0
    with pytest.raises(ConfigError) as info:
        parse_section(ColourSettings, raw, "tactile.colour")
    assert str(info.value) == "tactile.colour.edge_level_fraction = 2.0: must be <= 0.95"


def test_the_centre_is_not_pulled_toward_the_lit_side(config, tactile, one_sided) -> None:
    """Issue 14: under one-sided lighting the classical extractor, when it reports a contact at
    all, puts it half a radius or more toward the light. Here: every contact found, within
    0.1 x its radius (the acceptance), and no systematic shift along the light's direction."""
    renderer, reference = one_sided
    errors_u, fractions = [], []
    for i, (x, y, r) in enumerate(
        [(320.0, 240.0, 20.0), (250.0, 200.0, 12.0), (380.0, 300.0, 28.0), (300.0, 170.0, 9.0)]
    ):
        renderer.new_rear_end()
        image = renderer.render(BlobTruth(x, y, r, 0.1, 0.5), 1.0 + i)
        truth = renderer.pressed_truth()
        assert truth is not None
        m = ColourContactExtractor(tactile, reference).extract(_frame(image, i + 1))
        assert m.status is ContactStatus.CONTACT, m.reason
        fractions.append(math.hypot(m.x_px - truth.x_px, m.y_px - truth.y_px) / truth.r_px)
        errors_u.append((m.x_px - truth.x_px) / truth.r_px)
    assert max(fractions) <= 0.1
    assert abs(float(np.mean(errors_u))) <= 0.05


def test_both_signs_of_change_are_contacts(config, tactile) -> None:
    """A press that darkens the film and one that brightens it (the grey model's blob with
    either sign): both contacts, centred."""
    for darkening in (0.35, -0.35):
        s = dataclasses.replace(
            config.sim.renderer,
            blob_darkening_fraction=darkening,
            blob_ring_darkening_fraction=0.0,
            noise_bank_size=2,
        )
        r = TactileRenderer(s, np.random.default_rng(4))
        reference = _reference(tactile, r)
        blob = BlobTruth(300.4, 260.2, 15.0)
        m = ColourContactExtractor(tactile, reference).extract(_frame(r.render(blob, 2.0)))
        assert m.status is ContactStatus.CONTACT, m.reason
        assert math.hypot(m.x_px - blob.x_px, m.y_px - blob.y_px) < 0.3
        assert m.r_px == pytest.approx(15.0, abs=1.0)


def test_an_open_crescent_is_invalid_never_a_centre(tactile, one_sided) -> None:
    """Half of a press's ring hidden (here: replaced by the bare film): what is left is one
    side of the contact; its centre cannot be trusted."""
    renderer, reference = one_sided
    image = renderer.render(BlobTruth(320.0, 240.0, 24.0), 3.0)
    bare = np.clip(np.rint(reference.image), 0, 255).astype(np.uint8)
    image[:, 320:] = bare[:, 320:]
    m = ColourContactExtractor(tactile, reference).extract(_frame(image))
    assert m.status is ContactStatus.INVALID
    assert m.reason.startswith(("blob boundary not closed", "blob not round"))


def test_a_contact_on_the_sensing_edge_is_invalid(tactile, one_sided) -> None:
    renderer, reference = one_sided
    image = renderer.render(BlobTruth(320.0 + 205.0, 240.0, 14.0), 4.0)
    m = ColourContactExtractor(tactile, reference).extract(_frame(image))
    assert (m.status, m.reason) == (ContactStatus.INVALID, "blob clipped by sensing edge")


def test_no_contact_on_the_reference_noisy_copies_and_lighting_changes(tactile, one_sided) -> None:
    renderer, reference = one_sided
    bare = reference.image
    rng = np.random.default_rng(9)
    frames = [np.clip(np.rint(bare), 0, 255).astype(np.uint8)]
    frames += [
        np.clip(np.rint(bare + rng.normal(0.0, 3.0, bare.shape)), 0, 255).astype(np.uint8)
        for _ in range(3)
    ]
    frames += [renderer.render(None, t) for t in (5.0, 17.0, 29.0)]  # the drift's gain/offset
    frames.append(np.clip(np.rint(bare * 1.04 + 2.0), 0, 255).astype(np.uint8))
    for i, image in enumerate(frames):
        m = ColourContactExtractor(tactile, reference).extract(_frame(image, i + 1))
        assert m.status is ContactStatus.NO_CONTACT, (i, m.reason)
    # one colour of the strip dims by a third: not a contact (the film no longer matches)
    dim = bare.copy()
    dim[..., 2] *= 0.67
    image = np.clip(np.rint(dim), 0, 255).astype(np.uint8)
    m = ColourContactExtractor(tactile, reference).extract(_frame(image))
    assert m.status is ContactStatus.INVALID and m.reason.startswith("lighting changed")


def test_the_classical_validity_checks_stay(tactile, one_sided) -> None:
    renderer, reference = one_sided
    extractor = ColourContactExtractor(tactile, reference)
    image = renderer.render(BlobTruth(320.0, 240.0, 20.0), 6.0)
    assert extractor.extract(_frame(image, 1)).status is ContactStatus.CONTACT
    assert 0.0 < extractor.confidence <= 1.0
    frozen = extractor.extract(_frame(image.copy(), 2))
    assert (frozen.status, frozen.reason) == (ContactStatus.INVALID, "frozen frame")
    black = extractor.extract(_frame(np.zeros_like(image), 3))
    assert (black.status, black.reason) == (ContactStatus.INVALID, "black frame")
    small = extractor.extract(_frame(np.zeros((10, 10, 3), np.uint8), 4))
    assert (small.status, small.reason) == (ContactStatus.INVALID, "wrong size 10x10")


def test_the_sensing_area_as_a_polygon_or_a_mask_image(
    config, tactile, one_sided, tmp_path
) -> None:
    """Only the film's left half is sensing area (a polygon, or the same as a mask image): a
    press on the right half is no contact, one on the left is, for both extractors."""
    renderer, _ = one_sided
    left = ((100.0, 0.0), (330.0, 0.0), (330.0, 479.0), (100.0, 479.0))
    mask = np.zeros((480, 640), np.uint8)
    mask[:, :331] = 255
    path = tmp_path / "area.png"
    assert cv2.imwrite(str(path), mask)
    for area in ({"sensing_polygon_px": left}, {"sensing_mask_file": str(path)}):
        for extractor in ("colour", "classical"):
            s = dataclasses.replace(tactile, extractor=extractor, **area)
            geometry = film_geometry(s)
            assert geometry.mask[:, 331:].max() == 0.0 and geometry.mask[240, 300] == 1.0
            reference = _reference(s, renderer)
            factory = extractor_factory(s)
            right = renderer.render(BlobTruth(420.0, 240.0, 16.0), 7.0)
            inside = renderer.render(BlobTruth(240.0, 240.0, 16.0), 8.0)
            if extractor == "classical":  # the grey model's press (a darkening, one sign)
                grey = TactileRenderer(config.sim.renderer, np.random.default_rng(2))
                reference = _reference(s, grey)
                right = grey.render(BlobTruth(420.0, 240.0, 16.0), 7.0)
                inside = grey.render(BlobTruth(240.0, 240.0, 16.0), 8.0)
            assert factory(reference).extract(_frame(right)).status is ContactStatus.NO_CONTACT
            m = factory(reference).extract(_frame(inside))
            assert m.status is ContactStatus.CONTACT, m.reason
            assert math.hypot(m.x_px - 240.0, m.y_px - 240.0) < 1.0


def test_a_mask_image_of_another_size_is_one_line(tactile, tmp_path) -> None:
    path = tmp_path / "small.png"
    assert cv2.imwrite(str(path), np.full((10, 20), 255, np.uint8))
    s = dataclasses.replace(tactile, sensing_mask_file=str(path))
    with pytest.raises(ConfigError) as info:
        film_geometry(s)
    assert str(info.value) == (
        f"tactile.sensing_mask_file = '{path}': is 20x10, the camera's frames are 640x480"
    )
    with pytest.raises(ConfigError, match="sensing_polygon_px has 2 vertices"):
        dataclasses.replace(tactile, sensing_polygon_px=((0.0, 0.0), (1.0, 1.0))).validate()

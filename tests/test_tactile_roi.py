"""The tracked region of interest (issue 14 item 4): once a blob is tracked, the classical and
colour extractors measure it in a window around its prediction, and give what the whole frame
gives; what the window cannot hold goes back to the whole frame in the same frame."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from hal_sim.photometric import PhotometricRenderer
from hal_sim.renderer import BlobTruth, TactileRenderer
from swabd.app.registry import load
from swabd.core.hal import TactileFrame
from swabd.sensing.blob import ContactStatus
from swabd.sensing.tactile import ReferenceBuilder, ReferenceFrame
from swabd.sensing.tactile_fcn import extractor_factory

ROOT = Path(__file__).resolve().parents[1]
FPS = 60.0


@pytest.fixture(scope="module")
def config():
    return load(ROOT / "config.toml")


def _reference(tactile, renderer) -> ReferenceFrame:
    builder = ReferenceBuilder(tactile)
    i = 0
    while not builder.add(TactileFrame(renderer.render(None, i / FPS), i, i / FPS)):
        i += 1
    return builder.result({"source": "test"})


@pytest.fixture(scope="module", params=["classical", "colour"])
def setup(request, config):
    """(settings, renderer, reference): the classical extractor on the grey model's frames,
    the colour one on the photometric model's (each on the film it is built for)."""
    name = request.param
    tactile = dataclasses.replace(config.tactile, extractor=name)
    model = "grey" if name == "classical" else "photometric"
    settings = dataclasses.replace(config.sim.renderer, model=model, noise_bank_size=3)
    rng = np.random.default_rng(5)
    renderer = (
        TactileRenderer(settings, rng) if model == "grey" else PhotometricRenderer(settings, rng)
    )
    return tactile, renderer, _reference(tactile, renderer)


def _path(n: int) -> list[BlobTruth]:
    """A press that grows, then slides across the film at ~60 px/s (1 px a frame)."""
    return [
        BlobTruth(260.0 + 1.1 * i, 230.0 + 0.6 * i, min(8.0 + 0.8 * i, 20.0), 0.1, 0.4)
        for i in range(n)
    ]


def _frame(renderer, blob: BlobTruth | None, i: int) -> TactileFrame:
    return TactileFrame(renderer.render(blob, 1.0 + i / FPS), i + 1, 1.0 + i / FPS)


def test_a_tracked_blob_is_measured_as_on_the_whole_frame(setup) -> None:
    tactile, renderer, reference = setup
    tracking = extractor_factory(tactile)(reference)
    tracked = 0
    for i, blob in enumerate(_path(30)):
        frame = _frame(renderer, blob, i)
        m = tracking.extract(frame)
        whole = extractor_factory(tactile)(reference).extract(frame)  # a fresh one: acquires
        assert m.status is ContactStatus.CONTACT, m.reason
        assert whole.status is ContactStatus.CONTACT, whole.reason
        tracked += tracking.tracked
        assert (m.x_px, m.y_px, m.r_px) == pytest.approx(
            (whole.x_px, whole.y_px, whole.r_px), abs=0.05
        )
    assert tracked == 29  # every frame after the first


def test_a_fast_growing_blob_is_measured_as_on_the_whole_frame(setup) -> None:
    """A press whose radius grows 3 px a frame and then stops (its extent outruns the last
    frame's annulus at the stop): still what the whole frame measures, in the window or on the
    whole frame."""
    tactile, renderer, reference = setup
    tracking = extractor_factory(tactile)(reference)
    for i in range(10):
        blob = BlobTruth(300.0, 240.0, min(7.0 + 3.0 * i, 22.0), 0.1, 0.4)
        frame = _frame(renderer, blob, i)
        m = tracking.extract(frame)
        whole = extractor_factory(tactile)(reference).extract(frame)
        assert m.status is whole.status is ContactStatus.CONTACT, (m.reason, whole.reason)
        assert (m.x_px, m.y_px, m.r_px) == pytest.approx(
            (whole.x_px, whole.y_px, whole.r_px), abs=0.05
        )


def test_a_jump_out_of_the_window_is_found_on_the_whole_frame(setup) -> None:
    tactile, renderer, reference = setup
    extractor = extractor_factory(tactile)(reference)
    for i in range(3):
        assert extractor.extract(_frame(renderer, BlobTruth(250.0, 220.0, 14.0), i)).status is (
            ContactStatus.CONTACT
        )
    far = BlobTruth(380.0, 300.0, 14.0)
    m = extractor.extract(_frame(renderer, far, 3))
    assert m.status is ContactStatus.CONTACT, m.reason
    assert not extractor.tracked
    assert math.hypot(m.x_px - 380.0, m.y_px - 300.0) < 2.5
    m = extractor.extract(_frame(renderer, far, 4))
    assert m.status is ContactStatus.CONTACT and extractor.tracked


def test_the_end_of_a_contact_and_a_stale_track_acquire_again(setup) -> None:
    tactile, renderer, reference = setup
    extractor = extractor_factory(tactile)(reference)
    blob = BlobTruth(300.0, 250.0, 15.0)
    extractor.extract(_frame(renderer, blob, 0))
    extractor.extract(_frame(renderer, blob, 1))
    assert extractor.tracked
    assert extractor.extract(_frame(renderer, None, 2)).status is ContactStatus.NO_CONTACT
    extractor.extract(_frame(renderer, blob, 3))
    assert not extractor.tracked  # a new contact: acquired
    late = 4 + int(tactile.filter_valid_max_age_s * FPS) + 2
    extractor.extract(_frame(renderer, blob, late))
    assert not extractor.tracked  # the last contact is too old to predict from


def test_the_film_outside_the_window_is_still_checked(setup) -> None:
    """A tracked frame whose film elsewhere no longer matches the reference (a quarter of it
    replaced by another scene) is INVALID, as on the whole frame."""
    tactile, renderer, reference = setup
    extractor = extractor_factory(tactile)(reference)
    blob = BlobTruth(260.0, 200.0, 15.0)
    extractor.extract(_frame(renderer, blob, 0))
    extractor.extract(_frame(renderer, blob, 1))
    assert extractor.tracked
    frame = _frame(renderer, blob, 2)
    image = frame.image.copy()
    image[260:460, 330:540] = np.random.default_rng(1).integers(0, 256, (200, 210, 3))
    m = extractor.extract(TactileFrame(image, frame.sequence, frame.capture_time_s))
    assert m.status is ContactStatus.INVALID
    assert m.reason.startswith("frame does not match the reference"), m.reason

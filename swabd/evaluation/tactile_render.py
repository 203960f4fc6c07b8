"""`swabd tactile render`: a labelled tactile dataset from hal_sim's renderer and its truth.

Seeded and deterministic (the same seed and options write the same pixels). Each frame is a
rendered contact (its label is the renderer's truth: the ellipse of the blob's 50 % coverage
contour, in swabd's pixel-centre coordinates) or, for ``no_contact_fraction`` of them, the bare
film. Frames are taken at random times of the renderer's lighting drift, each judged against
the reference of its *device* (a film appearance), averaged from ``[tactile] reference_frames``
bare-film frames at the start, as the daemon takes it.

Variations, so a held-out set can be rendered (issue 14: lighting and shapes the extractor was
not tuned on):

- ``lighting``: ``configured`` renders [sim.renderer] as it is (one device); ``varied`` draws
  ``devices`` film appearances from the seed (film colours +- 35 levels, the light strips'
  direction anywhere, vignetting 0.2-0.45, noise 1.2-3 levels: another film, strip and camera
  around the configured one). Only the renderer keys that exist are varied (a renderer with
  other keys gets what applies; the keys varied are recorded in the dataset's info);
- ``shape``: ``disc`` (round contacts) or ``ellipse`` (the rear end's patch elongated up to
  ``ELLIPTICITY_MAX`` and tilted anywhere).

Contact radii are log-uniform in ``RADIUS_RANGE_PX`` (the simulated swab's patch is 8-25 px at
6 px/mm; a little wider either side), centres uniform over the film, the whole ellipse at least
``EDGE_CLEARANCE_PX`` inside the eroded sensing area (a blob on the edge is INVALID by design,
not a detection miss).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from hal_sim.photometric import (
    PhotometricRenderer,
    make_renderer,
    photometric_background,
    pressed_truth,
)
from hal_sim.renderer import BlobTruth, TactileRenderer
from hal_sim.settings import RendererSettings
from swabd.core.errors import DataError
from swabd.core.hal import TactileFrame
from swabd.evaluation.tactile_dataset import ContactLabel, DatasetWriter, TactileDataset
from swabd.sensing.tactile import ReferenceBuilder, TactileSettings

LIGHTINGS = ("configured", "varied")
SHAPES = ("disc", "ellipse")
MODELS = ("grey", "photometric")
RADIUS_RANGE_PX = (6.0, 32.0)
ELLIPTICITY_MAX = 0.3
EDGE_CLEARANCE_PX = 4.0
#: the frames' times: spread over the drift's periods (tens of seconds)
TIME_RANGE_S = (0.0, 100.0)
FPS = 60.0
#: varied photometric films: the bare film's brightest channel is exposed to at most this level
EXPOSURE_MAX_LEVEL = 235.0
#: ``not_contacts``: frames that must never be a contact (issue 14), cycled through: the
#: reference itself; copies of it with Gaussian noise (std, levels: the camera's 1-3 and far
#: beyond); bare frames under a global lighting gain (the drift's range and a jump beyond
#: [tactile] gain_max_change_fraction) or one channel's (a strip's colour drifting), or a
#: level offset (black level)
NOT_CONTACT_NOISE_LEVELS = (2.0, 4.0, 8.0)
NOT_CONTACT_GAINS = (0.8, 1.12, 0.6)
NOT_CONTACT_CHANNEL_GAIN = 1.1
NOT_CONTACT_OFFSET_LEVELS = 8.0
#: the kinds, cycled through: ("reference" | "noise" | "gain" | "channel" | "offset", value)
NOT_CONTACTS: tuple[tuple[str, float], ...] = (
    ("reference", 0.0),
    *(("noise", n) for n in NOT_CONTACT_NOISE_LEVELS),
    *(("gain", g) for g in NOT_CONTACT_GAINS),
    *(("channel", float(c)) for c in range(3)),
    ("offset", NOT_CONTACT_OFFSET_LEVELS),
)


def _not_contact(
    index: int, reference: np.ndarray, bare: np.ndarray, rng: np.random.Generator
) -> tuple[str, np.ndarray]:
    """The ``index``-th kind of :data:`NOT_CONTACTS` (its name and its uint8 frame), from the
    look's reference and a bare frame of it."""
    kind, value = NOT_CONTACTS[index % len(NOT_CONTACTS)]
    if kind == "reference":
        image, name = reference, "reference"
    elif kind == "noise":
        image = reference + rng.normal(0.0, value, reference.shape)
        name = f"reference + noise {value:g} levels"
    elif kind == "gain":
        image, name = bare * value, f"lighting gain {value:g}"
    elif kind == "channel":
        image = bare.astype(np.float64)
        image[..., int(value)] *= NOT_CONTACT_CHANNEL_GAIN
        name = f"channel {'BGR'[int(value)]} gain {NOT_CONTACT_CHANNEL_GAIN:g}"
    else:
        image, name = bare + value, f"offset {value:+g} levels"
    return name, np.clip(np.rint(image), 0, 255).astype(np.uint8)


def _varied(base: RendererSettings, rng: np.random.Generator) -> tuple[RendererSettings, dict]:
    """Another film appearance around ``base`` (the keys this renderer has)."""

    def jitter(colour: tuple[float, ...]) -> list[float]:
        return [float(np.clip(c + rng.uniform(-35.0, 35.0), 30.0, 235.0)) for c in colour]

    draws: dict[str, Any] = {}
    names = {f.name for f in dataclasses.fields(base)}
    for key, draw in (
        ("film_start_bgr", lambda: jitter(base.film_start_bgr)),
        ("film_end_bgr", lambda: jitter(base.film_end_bgr)),
        ("gradient_angle_deg", lambda: float(rng.uniform(-180.0, 180.0))),
        ("vignetting_fraction", lambda: float(rng.uniform(0.2, 0.45))),
        ("noise_std_levels", lambda: float(rng.uniform(1.2, 3.0))),
    ):
        value = draw()  # drawn whatever the renderer has: the stream does not depend on it
        if key in names:
            draws[key] = value
    changes: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in draws.items()}
    settings = dataclasses.replace(base, **changes)
    if base.model == "photometric":  # a stream of its own: the grey model's draws stay as they were
        settings, more = _varied_photometric(settings, np.random.default_rng(rng.integers(2**63)))
        draws["photometric"] = more
    return settings, draws


def _varied_photometric(
    base: RendererSettings, rng: np.random.Generator
) -> tuple[RendererSettings, dict[str, Any]]:
    """Another RGB-lit film, strip and camera: the strips turned anywhere, their colours
    +-30 %, lower or higher; another film curvature, imprint, rear ends and JPEG quality."""
    p = base.photometric
    turn = float(rng.uniform(0.0, 360.0))
    draws: dict[str, Any] = {
        "light_azimuths_deg": [
            float((a + turn + rng.uniform(-20.0, 20.0)) % 360.0) for a in p.light_azimuths_deg
        ],
        "light_bgr": [[float(v * rng.uniform(0.7, 1.3)) for v in colour] for colour in p.light_bgr],
        "light_elevation_deg": float(rng.uniform(25.0, 50.0)),
        "light_falloff_fraction": float(rng.uniform(0.1, 0.45)),
        "film_rim_slope": float(rng.uniform(0.2, 0.5)),
        "indent_depth_fraction": float(rng.uniform(0.1, 0.22)),
        "edge_width_fraction": float(rng.uniform(0.1, 0.22)),
        "halo_depth_fraction": float(rng.uniform(0.15, 0.45)),
        "halo_width_fraction": float(rng.uniform(0.2, 0.5)),
        "outline_harmonic_max_fraction": float(rng.uniform(0.03, 0.09)),
        "tilt_max_fraction": float(rng.uniform(0.1, 0.45)),
        "jpeg_quality": int(rng.integers(60, 91)),
    }
    changes = {
        k: tuple(tuple(c) for c in v)
        if k == "light_bgr"
        else tuple(v)
        if isinstance(v, list)
        else v
        for k, v in draws.items()
    }
    settings = dataclasses.replace(base, photometric=dataclasses.replace(p, **changes))  # type: ignore[arg-type]  # the keys' own types, from draws
    # the commissioning's exposure: brighter strips are met by a shorter exposure, so the bare
    # film's brightest channel stays below saturation (a real device is set up that way)
    brightest = float(photometric_background(settings).max())
    if brightest > EXPOSURE_MAX_LEVEL:
        scale = EXPOSURE_MAX_LEVEL / brightest
        lights = tuple(
            (b * scale, g * scale, r * scale) for b, g, r in settings.photometric.light_bgr
        )
        draws["exposure_scale"] = scale
        settings = dataclasses.replace(
            settings, photometric=dataclasses.replace(settings.photometric, light_bgr=lights)
        )
    return settings, draws


def _truth(
    rng: np.random.Generator, tactile: TactileSettings, shape: str
) -> tuple[BlobTruth, ContactLabel]:
    lo, hi = RADIUS_RANGE_PX
    r = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    ellipticity = float(rng.uniform(0.0, ELLIPTICITY_MAX)) if shape == "ellipse" else 0.0
    angle = float(rng.uniform(0.0, math.pi)) if shape == "ellipse" else 0.0
    q = 1.0 - ellipticity
    major = r / math.sqrt(q)
    cu, cv = tactile.sensing_centre_px
    reach = tactile.sensing_radius_px - tactile.mask_margin_px - major - EDGE_CLEARANCE_PX
    rho = max(reach, 0.0) * math.sqrt(float(rng.random()))
    phi = float(rng.uniform(0.0, 2.0 * math.pi))
    x, y = cu + rho * math.cos(phi), cv + rho * math.sin(phi)
    truth = BlobTruth(x, y, r, ellipticity, angle)
    label = ContactLabel(x, y, major, r * math.sqrt(q), math.degrees(angle))
    return truth, label


def _label(truth: BlobTruth) -> ContactLabel:
    q = 1.0 - truth.ellipticity
    return ContactLabel(
        truth.x_px,
        truth.y_px,
        truth.r_px / math.sqrt(q),
        truth.r_px * math.sqrt(q),
        math.degrees(truth.angle_rad),
    )


def render_dataset(
    out: str | Path,
    tactile: TactileSettings,
    renderer: RendererSettings,
    *,
    frames: int,
    seed: int,
    no_contact_fraction: float,
    lighting: str,
    shape: str,
    devices: int,
    not_contacts: bool = False,
) -> TactileDataset:
    """Render ``frames`` labelled frames into the dataset folder ``out``; ``not_contacts``:
    every frame one of :data:`NOT_CONTACTS` of a look, labelled no contact (issue 14: the
    reference, noisy copies and lighting changes stay no contact)."""
    if frames < 1:
        raise DataError(f"--frames {frames}: must be >= 1")
    if not 0.0 <= no_contact_fraction <= 1.0:
        raise DataError(f"--no-contact {no_contact_fraction}: must be within [0, 1]")
    if lighting not in LIGHTINGS or shape not in SHAPES:
        raise DataError(f"lighting {lighting!r} / shape {shape!r}: not one of {LIGHTINGS}/{SHAPES}")
    if devices < 1:
        raise DataError(f"--devices {devices}: must be >= 1")
    if (renderer.image_width_px, renderer.image_height_px) != (
        tactile.image_width_px,
        tactile.image_height_px,
    ):
        raise DataError("[sim.renderer] and [tactile] image sizes differ: make them equal")
    count = 1 if lighting == "configured" else devices
    rng = np.random.default_rng([seed, 14])
    writer = DatasetWriter(out)
    looks: list[tuple[TactileRenderer | PhotometricRenderer, str]] = []
    references: list[np.ndarray] = []
    varied: list[dict[str, Any]] = []
    for device in range(count):
        settings, draws = (renderer, {}) if lighting == "configured" else _varied(renderer, rng)
        varied.append(draws)
        look = make_renderer(settings, np.random.default_rng([seed, 14, device]))
        builder = ReferenceBuilder(tactile)
        t, sequence = 0.0, 0
        while not builder.add(TactileFrame(look.render(None, t), sequence, t)):
            sequence += 1
            t = sequence / FPS
            if sequence > 100 * tactile.reference_frames:
                raise DataError(f"device {device}: the renderer's frames never made a reference")
        settings_of: dict[str, float | str] = {"source": "hal_sim renderer", "device": device}
        reference_frame = builder.result(settings_of)
        references.append(reference_frame.image)
        looks.append((look, writer.add_reference(reference_frame)))
    n_bare = round(no_contact_fraction * frames)
    bare = np.zeros(frames, bool)
    bare[rng.permutation(frames)[:n_bare]] = True
    for index in range(frames):
        device = int(rng.integers(count))
        look, reference = looks[device]
        time_s = float(rng.uniform(*TIME_RANGE_S))
        if not_contacts:
            kind, image = _not_contact(index, references[device], look.render(None, time_s), rng)
            what = {"renderer_time_s": time_s, "device": device, "not_contact": kind}
            writer.add_frame(image, reference, None, what)
            continue
        truth, label = (None, None) if bare[index] else _truth(rng, tactile, shape)
        if truth is not None and isinstance(look, PhotometricRenderer):
            look.new_rear_end()  # every frame another contact: another rear end
        image = look.render(truth, time_s)
        source: dict[str, Any] = {"renderer_time_s": time_s, "device": device}
        if truth is not None:
            source["truth"] = dataclasses.asdict(truth)
            pressed = pressed_truth(look, truth)
            if pressed is not None and pressed is not truth:
                # the label is where the film is pressed (the drawn outline's moments)
                source["drawn"] = source["truth"]
                source["truth"] = dataclasses.asdict(pressed)
                label = _label(pressed)
        writer.add_frame(image, reference, label, source)
    info = {
        "tool": "swabd tactile render",
        "seed": seed,
        "frames": frames,
        "no_contact_fraction": no_contact_fraction,
        "lighting": lighting,
        "shape": shape,
        "devices": count,
        "varied": varied,
        "model": renderer.model,
        "not_contacts": not_contacts,
    }
    return writer.finish(labelled=True, info=info)

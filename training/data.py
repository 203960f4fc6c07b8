"""Rendered, seeded training and evaluation data for the contact FCN (docs/fcn.md).

Frames come from hal_sim's tactile renderer (the simulator's own images), with the blob's
truth known exactly; the truth mask is the renderer's blob coverage (anti-aliased disc, 50 %
at the truth radius) times its film alpha, averaged over each network cell. On top of the
renderer's own noise and slow drift, the hard cases a real sensor shows are added here (the
renderer's default output is untouched):

- ``lighting``: global gain and offset change and a linear lighting gradient across the film;
- ``fold``: creases in the film, thin dark lines with a bright flank, also across the blob;
- ``low_contrast``: blobs that darken the film by 8-12 % (the classical threshold is 12 %);
- ``noise``: extra sensor noise; ``jpeg``: MJPG-like compression artefacts;
- ``edge``: blobs reaching the sensing edge (partly outside the film);
- ``no_contact``: bare film, with the other variations.

Film appearances (RGB-strip colours, gradient direction, vignetting, noise) are drawn per
"device" around the configured one; each device gets its own bare-film reference, averaged
from rendered frames as PREPARE does. Everything is a function of the seed.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
import types
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from hal_sim.renderer import BlobTruth, TactileRenderer
from hal_sim.settings import RendererSettings
from swabd.core.config import ConfigError, parse_section
from swabd.core.hal import TactileFrame
from swabd.sensing.tactile import ReferenceBuilder, ReferenceFrame, TactileSettings
from swabd.sensing.tactile_fcn import FcnContactExtractor, ModelInfo

#: The network's input scale: full-resolution pixels per cell, and the size multiple its
#: stride-2 encoder needs. Part of the model (written to the sidecar).
CELL_PX = 8
SIZE_MULTIPLE = 2

KINDS = ("plain", "lighting", "fold", "low_contrast", "noise", "jpeg", "edge", "no_contact")
#: Blob darkening levels (the renderer's default is 0.35; below 0.12 the classical
#: threshold misses the blob).
CONTRASTS = (0.08, 0.10, 0.12, 0.18, 0.25, 0.35, 0.5)
LOW_CONTRASTS = (0.08, 0.10, 0.12)


def load_settings(config_path: str | Path) -> tuple[TactileSettings, RendererSettings]:
    """[tactile] and [sim.renderer] of ``config_path`` (only these two are parsed)."""
    path = Path(config_path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
        tactile = parse_section(TactileSettings, raw["tactile"], "tactile")
        renderer = parse_section(RendererSettings, raw["sim"]["renderer"], "sim.renderer")
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, KeyError) as exc:
        raise ConfigError(f"{path}: cannot read [tactile] and [sim.renderer]: {exc}") from None
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return tactile, renderer


@dataclass(frozen=True)
class Sample:
    image: np.ndarray  # uint8 BGR, full resolution
    truth: BlobTruth | None  # the blob drawn (None: no contact)
    kind: str  # the hard case it was made for (one of KINDS)
    device: int  # index of the film appearance (and reference)


def _untrained():
    """A model stand-in with only the input spec: FcnContactExtractor.network_input works."""
    info = ModelInfo(
        CELL_PX, SIZE_MULTIPLE, "input", "untrained", {}, threshold_logit=0.0, output_stride=1
    )
    return types.SimpleNamespace(info=info, run=None)


class Device:
    """One film appearance: renderers per blob contrast, its reference, its input pipeline."""

    def __init__(
        self, tactile: TactileSettings, renderer: RendererSettings, seed: int, vary: bool
    ) -> None:
        rng = np.random.default_rng([seed, 17])
        if vary:  # another film, strip and camera around the configured one
            jitter = lambda c: tuple(float(np.clip(x + rng.uniform(-35, 35), 30, 235)) for x in c)  # noqa: E731
            renderer = dataclasses.replace(
                renderer,
                film_start_bgr=jitter(renderer.film_start_bgr),
                film_end_bgr=jitter(renderer.film_end_bgr),
                gradient_angle_deg=float(rng.uniform(-180, 180)),
                vignetting_fraction=float(rng.uniform(0.2, 0.45)),
                noise_std_levels=float(rng.uniform(1.2, 3.0)),
            )
        self.renderer_settings = renderer
        self._rng = rng
        self._renderers: dict[float, TactileRenderer] = {}
        base = self.renderer(renderer.blob_darkening_fraction)
        builder = ReferenceBuilder(tactile)
        t = 0.0
        while not builder.add(TactileFrame(base.render(None, t), int(t * 60) + 1, t)):
            t += 1.0 / 60.0
        self.reference: ReferenceFrame = builder.result({"source": "training"})
        self.extractor = FcnContactExtractor(tactile, self.reference, _untrained())

    def renderer(self, darkening: float) -> TactileRenderer:
        r = self._renderers.get(darkening)
        if r is None:
            s = dataclasses.replace(
                self.renderer_settings,
                blob_darkening_fraction=darkening,
                blob_ring_darkening_fraction=0.43 * darkening,
                noise_bank_size=3,
            )
            r = self._renderers[darkening] = TactileRenderer(s, np.random.default_rng(self._rng))
        return r


def film_alpha(renderer: RendererSettings, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The renderer's film/housing blend at pixel centres (u, v)."""
    cu, cv = renderer.sensing_centre_px
    dist = np.hypot(u - cu, v - cv)
    return np.clip((renderer.sensing_radius_px - dist) / renderer.sensing_edge_width_px + 0.5, 0, 1)


def truth_cells(
    extractor: FcnContactExtractor, renderer: RendererSettings, truth: BlobTruth | None
) -> np.ndarray:
    """Contact fraction of each network cell (float32, the grid's shape)."""
    grid = extractor.grid
    nr, nc = grid.shape
    out = np.zeros((nr, nc), np.float32)
    if truth is None:
        return out
    cell = grid.cell_px
    u0, v0 = grid.origin_px
    reach = truth.r_px + 2.0 * renderer.blob_edge_width_px + 1.0
    j0 = max(int((truth.x_px - reach - u0) // cell), 0)
    j1 = min(int((truth.x_px + reach - u0) // cell) + 1, nc)
    i0 = max(int((truth.y_px - reach - v0) // cell), 0)
    i1 = min(int((truth.y_px + reach - v0) // cell) + 1, nr)
    if j0 >= j1 or i0 >= i1:
        return out
    u = (u0 + np.arange(j0 * cell, j1 * cell)).astype(np.float32)[None, :]
    v = (v0 + np.arange(i0 * cell, i1 * cell)).astype(np.float32)[:, None]
    d = np.hypot(u - truth.x_px, v - truth.y_px)
    coverage = np.clip((truth.r_px - d) / renderer.blob_edge_width_px + 0.5, 0.0, 1.0)
    full = (coverage * film_alpha(renderer, u, v)).astype(np.float32)
    out[i0:i1, j0:j1] = cv2.resize(full, (j1 - j0, i1 - i0), interpolation=cv2.INTER_AREA)
    return out


def target_cells(
    extractor: FcnContactExtractor, renderer: RendererSettings, truth: BlobTruth | None
) -> np.ndarray:
    """The training target: :func:`truth_cells`, with the cell holding the blob's centre set
    to 1 when it is on the film, so that a blob smaller than a cell (r < ~8 px, at most ~30 %
    of any cell) still has a positive cell to learn (without it the network ignored them)."""
    out = truth_cells(extractor, renderer, truth)
    if truth is None:
        return out
    u0, v0 = extractor.grid.origin_px
    cell = extractor.grid.cell_px
    j, i = int((truth.x_px - u0) // cell), int((truth.y_px - v0) // cell)
    cu, cv = renderer.sensing_centre_px
    on_film = math.hypot(truth.x_px - cu, truth.y_px - cv) < renderer.sensing_radius_px
    if on_film and 0 <= i < out.shape[0] and 0 <= j < out.shape[1]:
        out[i, j] = 1.0
    return out


# ---- hard cases -----------------------------------------------------------------------------


@functools.lru_cache(maxsize=4)
def _geometry(renderer: RendererSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates u, v relative to the sensing centre, and the film alpha (cached)."""
    h, w = renderer.image_height_px, renderer.image_width_px
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    alpha = film_alpha(renderer, u, v).astype(np.float32)
    cu, cv = renderer.sensing_centre_px
    return u - np.float32(cu), v - np.float32(cv), alpha


def _lighting(rng: np.random.Generator, image: np.ndarray, renderer: RendererSettings) -> None:
    """Gain/offset change and a linear lighting gradient, in place (float32 image)."""
    du, dv, _ = _geometry(renderer)
    angle = rng.uniform(0, 2 * math.pi)
    slope = rng.uniform(-0.06, 0.06) / renderer.sensing_radius_px
    factor = du * np.float32(slope * math.cos(angle)) + dv * np.float32(slope * math.sin(angle))
    factor += 1.0
    factor *= np.float32(rng.uniform(0.85, 1.15))
    image *= factor[..., None]
    image += rng.uniform(-6.0, 6.0)


def _creases(
    rng: np.random.Generator,
    image: np.ndarray,
    renderer: RendererSettings,
    near: BlobTruth | None,
) -> None:
    """1-3 creases (dark line, often with a bright flank), in place; one may cross ``near``."""
    h, w = image.shape[:2]
    cu, cv = renderer.sensing_centre_px
    radius = renderer.sensing_radius_px
    canvas = np.zeros((h, w), np.float32)
    for k in range(int(rng.integers(1, 4))):
        if k == 0 and near is not None and rng.random() < 0.6:
            # through or just beside the blob
            off = rng.uniform(-1.5, 1.5) * near.r_px
            a = rng.uniform(0, 2 * math.pi)
            mid = np.array([near.x_px - off * math.sin(a), near.y_px + off * math.cos(a)])
        else:
            rho, phi = radius * math.sqrt(rng.random()), rng.uniform(0, 2 * math.pi)
            mid = np.array([cu + rho * math.cos(phi), cv + rho * math.sin(phi)])
            a = rng.uniform(0, 2 * math.pi)
        half = rng.uniform(20, 150)
        direction = np.array([math.cos(a), math.sin(a)])
        bend = rng.uniform(-0.3, 0.3) * half * np.array([-direction[1], direction[0]])
        t = np.linspace(-1.0, 1.0, 40)[:, None]
        points = mid + t * half * direction + (1.0 - t * t) * bend
        strength = rng.uniform(0.06, 0.3)
        width = int(rng.integers(1, 4))
        pts = np.rint(points * 16).astype(np.int32)  # 4 fractional bits
        cv2.polylines(canvas, [pts], False, strength, width, cv2.LINE_AA, shift=4)
        if rng.random() < 0.6:
            flank = pts + np.rint(16 * (width + 1.5) * np.array([-direction[1], direction[0]]))
            cv2.polylines(
                canvas, [flank.astype(np.int32)], False, -0.5 * strength, width, cv2.LINE_AA, 4
            )
    canvas = cv2.GaussianBlur(canvas, (0, 0), 0.8)
    canvas *= _geometry(renderer)[2]
    image *= (1.0 - canvas)[..., None]


def _jpeg(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 96))])
    assert ok
    return cv2.imdecode(data, cv2.IMREAD_COLOR)


# ---- samples --------------------------------------------------------------------------------


def _blob(
    rng: np.random.Generator, tactile: TactileSettings, renderer: RendererSettings, edge: bool
) -> BlobTruth:
    cu, cv = renderer.sensing_centre_px
    radius = renderer.sensing_radius_px
    r = float(math.exp(rng.uniform(math.log(5.0), math.log(55.0))))
    inner = tactile.sensing_radius_px - tactile.mask_margin_px
    if edge:  # the blob reaches into the edge band or beyond the film
        rho = rng.uniform(inner - r, radius + 0.3 * r)
    else:
        rho = (inner - r - 2.0) * math.sqrt(rng.random())
    phi = rng.uniform(0, 2 * math.pi)
    return BlobTruth(cu + rho * math.cos(phi), cv + rho * math.sin(phi), r)


def make_sample(
    rng: np.random.Generator,
    tactile: TactileSettings,
    devices: list[Device],
    kind: str | None = None,
) -> Sample:
    """One frame. ``kind`` None: a random mix of every hard case (training); else a frame made
    for that case alone (evaluation subsets; 'plain' has only the renderer's noise/drift)."""
    index = int(rng.integers(len(devices)))
    device = devices[index]
    rs = device.renderer_settings
    mixed = kind is None
    contact = rng.random() < 0.8 if mixed else kind != "no_contact"
    edge = contact and (rng.random() < 0.12 if mixed else kind == "edge")
    truth = _blob(rng, tactile, rs, edge) if contact else None
    if kind == "low_contrast" or (mixed and rng.random() < 0.25):
        darkening = float(rng.choice(LOW_CONTRASTS))
    elif mixed:
        darkening = float(rng.choice(CONTRASTS))
    else:
        darkening = rs.blob_darkening_fraction
    image = device.renderer(darkening).render(truth, float(rng.uniform(0, 100)))
    work = image.astype(np.float32)
    if kind == "lighting" or (mixed and rng.random() < 0.4):
        _lighting(rng, work, rs)
    if kind == "fold" or (mixed and rng.random() < 0.4):
        _creases(rng, work, rs, truth)
    if kind == "noise" or (mixed and rng.random() < 0.3):
        noise = np.empty_like(work)
        cv2.setRNGSeed(int(rng.integers(2**31)))  # cv2.randn: 10x faster than numpy's
        cv2.randn(noise, 0.0, float(rng.uniform(1.0, 5.0)))
        work += noise
    image = np.clip(np.rint(work), 0, 255).astype(np.uint8)
    if kind == "jpeg" or (mixed and rng.random() < 0.35):
        image = _jpeg(rng, image)
    return Sample(image, truth, kind or "mixed", index)


def make_devices(
    tactile: TactileSettings, renderer: RendererSettings, seed: int, count: int
) -> list[Device]:
    """The configured film (device 0) and ``count - 1`` varied ones."""
    return [Device(tactile, renderer, seed * 1000 + i, vary=i > 0) for i in range(count)]


def arrays(samples: list[Sample], devices: list[Device]) -> tuple[np.ndarray, np.ndarray]:
    """Network inputs (N, 2, H, W) and training targets (N, 1, H, W), float32."""
    x, y = [], []
    for s in samples:
        device = devices[s.device]
        x.append(device.extractor.network_input(s.image)[0][0])
        y.append(target_cells(device.extractor, device.renderer_settings, s.truth)[None])
    return np.stack(x), np.stack(y)


def dataset(
    tactile: TactileSettings,
    renderer: RendererSettings,
    seed: int,
    count: int,
    devices: int,
    kind: str | None = None,
) -> tuple[list[Sample], list[Device]]:
    """``count`` seeded samples over ``devices`` film appearances."""
    devs = make_devices(tactile, renderer, seed, devices)
    rng = np.random.default_rng([seed, 1])
    return [make_sample(rng, tactile, devs, kind) for _ in range(count)], devs

"""Training data for the contact FCN (docs/fcn.md): rendered frames with augmentation, or the
labelled frames of a dataset folder (fine-tuning on a real device).

**Rendered** (seeded): hal_sim's renderers, mostly the photometric one (the RGB-lit film,
``[sim.renderer] model = "photometric"``) and a share of the grey one, each "look" a film
appearance drawn around the configured one the way ``swabd tactile render --lighting varied``
draws them (the strips turned anywhere, their colours, elevation, the film's curvature, the
imprint, the JPEG quality, ...), with its reference averaged from bare-film frames as PREPARE
takes it. Contacts: radii log-uniform in ``RADIUS_RANGE_PX``, discs and ellipses (up to
``ELLIPTICITY_MAX``), the photometric rear end's outline harmonics and tilt new for every
frame, some reaching the sensing edge; ``NO_CONTACT_SHARE`` bare-film frames. The label is
where the film is pressed (the renderer's truth).

**Augmentation**, on top of the renderer's own camera (noise, MJPEG, drift), so the network
does not learn one camera: auto-gain drift (global gain and offset, each channel's gain), a
lighting gradient across the film, extra sensor noise, another MJPEG pass at a random quality.

**A dataset** (``swabd tactile record`` + labels through ``swabd tactile import``, COCO): its
labelled frames against their references, each used ``copies`` times with fresh augmentation.

Every frame gives the network input over the whole film and, for a contact, a tracking window
round it (the extractor's region of interest, at the sizes it uses); windows without a contact
are drawn too (a contact that was tracked and is gone). Targets are on the output cells:
the contact fraction of each cell, and each cell's vote for the centre and the radius.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hal_sim.photometric import PhotometricRenderer, make_renderer, pressed_truth
from hal_sim.renderer import BlobTruth
from hal_sim.settings import RendererSettings
from swabd.core.config import ConfigError, parse_section
from swabd.core.hal import TactileFrame
from swabd.evaluation.tactile_dataset import ContactLabel, load_dataset
from swabd.evaluation.tactile_render import _label, _varied
from swabd.sensing.tactile import ReferenceBuilder, ReferenceFrame, TactileSettings
from swabd.sensing.tactile_fcn import (
    ROI_MARGIN_PX,
    ROI_REACH,
    FcnContactExtractor,
    ModelInfo,
    Window,
)

#: The network's scale: full-resolution pixels per input cell, the size multiple of its
#: stride-2 encoder, and the output stride. Part of the model (written to the sidecar).
CELL_PX = 8
SIZE_MULTIPLE = 2
STRIDE = 2
RADIUS_RANGE_PX = (5.0, 50.0)
ELLIPTICITY_MAX = 0.35
NO_CONTACT_SHARE = 0.2
#: share of contacts placed so they reach the sensing edge (the extractor must refuse them)
EDGE_SHARE = 0.08
#: share of looks rendered by the grey model (the default simulator's images)
GREY_SHARE = 0.2
FPS = 60.0
TIME_RANGE_S = (0.0, 100.0)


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
    label: ContactLabel | None  # where the film is pressed (None: no contact)
    look: int  # index of its reference (film appearance / dataset reference)


def untrained() -> Any:
    """A model stand-in with only the input spec: FcnContactExtractor.network_input works."""
    info = ModelInfo(
        CELL_PX,
        SIZE_MULTIPLE,
        "input",
        "untrained",
        {},
        threshold_logit=0.0,
        output_stride=STRIDE,
        vote_spread_max_fraction=1.0,
    )
    return types.SimpleNamespace(info=info, run=None)


def extractor(tactile: TactileSettings, reference: ReferenceFrame) -> FcnContactExtractor:
    return FcnContactExtractor(tactile, reference, untrained())


def _reference(tactile: TactileSettings, look: Any) -> ReferenceFrame:
    builder = ReferenceBuilder(tactile)
    t, sequence = 0.0, 0
    while not builder.add(TactileFrame(look.render(None, t), sequence, t)):
        sequence += 1
        t = sequence / FPS
        if sequence > 100 * tactile.reference_frames:
            raise ValueError("the renderer's frames never made a reference")
    return builder.result({"source": "training"})


# ---- augmentation ---------------------------------------------------------------------------


def augment(rng: np.random.Generator, image: np.ndarray, tactile: TactileSettings) -> np.ndarray:
    """Gain drift, a lighting gradient, noise and another MJPEG pass (each sometimes)."""
    work = image.astype(np.float32)
    h, w = work.shape[:2]
    if rng.random() < 0.6:  # auto-gain / LED drift: global, then per channel
        work *= np.float32(rng.uniform(0.88, 1.12))
        work *= rng.uniform(0.96, 1.04, 3).astype(np.float32)
        work += np.float32(rng.uniform(-6.0, 6.0))
    if rng.random() < 0.4:  # a lighting gradient across the film (+-6 % at its rim)
        cu, cv = tactile.sensing_centre_px
        angle = rng.uniform(0.0, 2.0 * math.pi)
        slope = rng.uniform(-0.06, 0.06) / tactile.sensing_radius_px
        u = (np.arange(w, dtype=np.float32) - np.float32(cu)) * np.float32(slope * math.cos(angle))
        v = (np.arange(h, dtype=np.float32) - np.float32(cv)) * np.float32(slope * math.sin(angle))
        work *= (1.0 + u[None, :] + v[:, None])[..., None]
    if rng.random() < 0.35:  # more sensor noise (a noisier camera, higher gain)
        noise = np.empty_like(work)
        cv2.setRNGSeed(int(rng.integers(2**31)))
        cv2.randn(noise, 0.0, float(rng.uniform(1.0, 4.0)))
        work += noise
    out = np.clip(np.rint(work), 0, 255).astype(np.uint8)
    if rng.random() < 0.4:  # another MJPEG pass
        quality = int(rng.integers(50, 96))
        ok, data = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert ok
        out = cv2.imdecode(data, cv2.IMREAD_COLOR)
    return out


# ---- rendered samples -----------------------------------------------------------------------


def _truth(rng: np.random.Generator, tactile: TactileSettings, edge: bool) -> BlobTruth:
    lo, hi = RADIUS_RANGE_PX
    r = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    ellipse = rng.random() < 0.6
    ellipticity = float(rng.uniform(0.0, ELLIPTICITY_MAX)) if ellipse else 0.0
    angle = float(rng.uniform(0.0, math.pi)) if ellipse else 0.0
    major = r / math.sqrt(1.0 - ellipticity)
    inner = tactile.sensing_radius_px - tactile.mask_margin_px
    if edge:
        rho = float(rng.uniform(inner - major, tactile.sensing_radius_px + 0.3 * r))
    else:
        rho = max(inner - major - 2.0, 0.0) * math.sqrt(float(rng.random()))
    phi = float(rng.uniform(0.0, 2.0 * math.pi))
    cu, cv = tactile.sensing_centre_px
    return BlobTruth(cu + rho * math.cos(phi), cv + rho * math.sin(phi), r, ellipticity, angle)


def rendered(
    tactile: TactileSettings,
    renderer: RendererSettings,
    seed: int,
    count: int,
    looks: int,
) -> tuple[list[Sample], list[ReferenceFrame]]:
    """``count`` augmented frames over ``looks`` film appearances (the first the configured
    photometric film; a ``GREY_SHARE`` of the rest grey-model films)."""
    rng = np.random.default_rng([seed, 41])
    base = dataclasses.replace(renderer, model="photometric")
    renderers, references = [], []
    for k in range(looks):
        grey = k > 0 and rng.random() < GREY_SHARE
        start = dataclasses.replace(base, model="grey") if grey else base
        settings = start if k == 0 else _varied(start, rng)[0]
        look = make_renderer(settings, np.random.default_rng([seed, 41, k]))
        renderers.append(look)
        references.append(_reference(tactile, look))
    samples = []
    for _ in range(count):
        k = int(rng.integers(looks))
        look = renderers[k]
        time_s = float(rng.uniform(*TIME_RANGE_S))
        label = None
        if rng.random() >= NO_CONTACT_SHARE:
            truth = _truth(rng, tactile, rng.random() < EDGE_SHARE)
            if isinstance(look, PhotometricRenderer):
                look.new_rear_end()
            image = look.render(truth, time_s)
            pressed = pressed_truth(look, truth)
            label = _label(pressed) if pressed is not None else None
        else:
            image = look.render(None, time_s)
        samples.append(Sample(augment(rng, image, tactile), label, k))
    return samples, references


def from_dataset(
    path: str | Path, tactile: TactileSettings, seed: int, copies: int
) -> tuple[list[Sample], list[ReferenceFrame]]:
    """A labelled dataset folder's frames (``copies`` each: the first as recorded, the rest
    augmented) against their references."""
    dataset = load_dataset(path)
    if not dataset.labelled:
        raise ValueError(f"{dataset.root}: not labelled yet (swabd tactile import)")
    names = sorted(dataset.references)
    references = [dataset.load_reference(name) for name in names]
    index = {name: i for i, name in enumerate(names)}
    rng = np.random.default_rng([seed, 43])
    samples = []
    for image in dataset.images:
        pixels = dataset.load_image(image)
        for copy in range(copies):
            frame = pixels if copy == 0 else augment(rng, pixels, tactile)
            samples.append(Sample(frame, image.label, index[image.reference]))
    return samples, references


# ---- inputs and targets ---------------------------------------------------------------------


def targets(grid: Any, win: Window, label: ContactLabel | None) -> np.ndarray:
    """(5, rows, cols) on the window's output cells: contact fraction, votes (centre offset u,
    v and radius, in output cells) and the votes' weight (the contact fraction, 1 at the cell
    holding the centre)."""
    uc, vc = grid.out_centres(win)
    rows, cols = len(vc), len(uc)
    out = np.zeros((5, rows, cols), np.float32)
    if label is None:
        return out
    cell = grid.out_px
    half = (cell - 1) / 2.0
    ex, ey = label.half_extent_px()
    b0 = max(int((label.x_px - ex - uc[0] + half) // cell) - 1, 0)
    b1 = min(int((label.x_px + ex - uc[0] + half) // cell) + 2, cols)
    a0 = max(int((label.y_px - ey - vc[0] + half) // cell) - 1, 0)
    a1 = min(int((label.y_px + ey - vc[0] + half) // cell) + 2, rows)
    if b0 < b1 and a0 < a1:
        # the ellipse at 4 x 4 points per pixel over those cells, averaged per cell
        sub = 4
        n_u, n_v = (b1 - b0) * cell * sub, (a1 - a0) * cell * sub
        u = uc[b0] - half - 0.5 + (np.arange(n_u, dtype=np.float32) + 0.5) / sub
        v = vc[a0] - half - 0.5 + (np.arange(n_v, dtype=np.float32) + 0.5) / sub
        c, s = (
            math.cos(math.radians(label.rotation_deg)),
            math.sin(math.radians(label.rotation_deg)),
        )
        du, dv = u[None, :] - label.x_px, v[:, None] - label.y_px
        along, across = du * c + dv * s, dv * c - du * s
        inside = ((along / label.rx_px) ** 2 + (across / label.ry_px) ** 2 <= 1.0).astype(
            np.float32
        )
        k = cell * sub
        fraction = inside.reshape(a1 - a0, k, b1 - b0, k).mean(axis=(1, 3))
        out[0, a0:a1, b0:b1] = fraction
    out[1] = (label.x_px - uc[None, :]) / cell
    out[2] = (label.y_px - vc[:, None]) / cell
    out[3] = label.r_px / cell
    out[4] = out[0]
    b = round(float(label.x_px - uc[0]) / cell)
    a = round(float(label.y_px - vc[0]) / cell)
    if 0 <= a < rows and 0 <= b < cols:  # a blob smaller than a cell still has its cell
        out[0, a, b] = out[4, a, b] = 1.0
    return out


def roi_window(grid: Any, rng: np.random.Generator, label: ContactLabel | None) -> Window:
    """A tracking window as the extractor would take it: round the last blob (a few px from
    this frame's), or anywhere for a frame without a contact."""
    if label is not None:
        last_r = label.r_px * float(rng.uniform(0.85, 1.15))
        x = label.x_px + float(rng.normal(0.0, 4.0))
        y = label.y_px + float(rng.normal(0.0, 4.0))
    else:
        last_r = float(math.exp(rng.uniform(math.log(5.0), math.log(40.0))))
        u0, v0 = grid.origin_px
        nr, nc = grid.shape
        x = u0 + float(rng.uniform(0, nc * grid.cell_px))
        y = v0 + float(rng.uniform(0, nr * grid.cell_px))
    return grid.window_around(x, y, ROI_REACH * last_r + ROI_MARGIN_PX)


def arrays(
    samples: list[Sample],
    references: list[ReferenceFrame],
    tactile: TactileSettings,
    seed: int,
    windows: bool,
) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """Inputs (N, 3, rows, cols) and targets (N, 5, rows / 2, cols / 2) by window size: every
    frame over the whole film, and with ``windows`` a tracking window per frame too."""
    extractors = [extractor(tactile, r) for r in references]
    rng = np.random.default_rng([seed, 47])
    groups: dict[tuple[int, int], tuple[list[np.ndarray], list[np.ndarray]]] = {}
    for s in samples:
        ex = extractors[s.look]
        wins = [ex.grid.full]
        if windows:
            wins.append(roi_window(ex.grid, rng, s.label))
        for win in wins:
            key = (win.i1 - win.i0, win.j1 - win.j0)
            xs, ys = groups.setdefault(key, ([], []))
            xs.append(ex.network_input(s.image, win)[0])
            ys.append(targets(ex.grid, win, s.label))
    return {k: (np.stack(x), np.stack(y)) for k, (x, y) in groups.items()}

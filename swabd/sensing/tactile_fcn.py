"""Contact extraction with a small fully convolutional network (paper: "Tactile Information
Extraction Algorithm"), an alternative to the classical
:class:`swabd.sensing.tactile.ContactExtractor`
with the same interface and output. Selected by ``[tactile] extractor = "fcn"``.

Per new frame (docs/fcn.md has the numbers):

1. **validity**, as the classical extractor: format, frozen, black, saturated, on the coarse
   sample (every ``coarse_step_px``-th pixel), then the frame/reference ratio and the global
   gain ('lighting changed').
2. **segmentation**: the relative change ``rel = s (1 - ratio / gain)`` (``s`` the polarity,
   so the network always sees a press as positive), cropped to the sensing circle, averaged to
   cells of ``cell_px`` full-resolution pixels (the model's scale, from its JSON sidecar), 0
   outside the film, plus the film fraction of each cell as a second channel. The network
   returns a contact logit per cell; the largest connected region with logit > 0 is the blob.
3. **plausibility**, as the classical extractor: the coarse samples *outside* the segmented
   blob (dilated by the refinement margin) must still match the reference ('frame does not
   match the reference'); then 'blob too large'.
4. **refinement** at full resolution inside the segmented region only (so a crease or a fold
   next to the blob is not counted in its moments): local gain from the window's border, the
   blob's contrast from its centre, a soft coverage ``clip((rel - d) / (c - 2 d), 0, 1)`` whose
   moments give the sub-pixel centre and the radius ``sqrt(area / pi)``; 'blob clipped by
   sensing edge' and 'blob not round' as the classical extractor. Unlike it, a blob is accepted
   down to ``fcn_min_contrast_fraction`` (below the classical threshold): the network, not a
   fixed threshold, decides what is a contact.

The model is loaded once (:class:`ContactModel`, at start-up); the extractor for a reference
is built from it without touching the disk. Backends: OpenCV's DNN module (the default, no
extra dependency) or onnxruntime (the optional ``onnx`` extra), both single-threaded.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

from swabd.core.config import ConfigError
from swabd.core.errors import DataError
from swabd.core.hal import TactileFrame
from swabd.sensing.blob import BlobMeasurement, ContactStatus, no_blob
from swabd.sensing.tactile import (
    BACKENDS,
    ContactExtractor,
    ReferenceFrame,
    TactileSettings,
    film_geometry,
)
from swabd.sensing.tactile_colour import ColourContactExtractor

#: The model shipped in the package (``fcn_model_file = ""``).
DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "contact_fcn.onnx"
SIDECAR_FORMAT_VERSION = 1


def model_path(settings: TactileSettings) -> Path:
    """The ONNX file the settings name: the shipped one for '', else the path (relative to the
    working directory, as [daemon] log_dir)."""
    return Path(settings.fcn_model_file) if settings.fcn_model_file else DEFAULT_MODEL


def sidecar_path(model: Path) -> Path:
    return model.with_suffix(".json")


@dataclass(frozen=True, slots=True)
class ModelInfo:
    """What the JSON sidecar says about the network (the rest of it is for people)."""

    cell_px: int  # full-resolution pixels per input cell (the scale it was trained at)
    size_multiple: int  # input height and width must be multiples of this
    input_name: str
    version: str
    raw: dict[str, object]  # the whole sidecar (for tools and tests)
    threshold_logit: float  # a cell is contact above this logit (0: p = 0.5)
    output_stride: int  # the output is upsampled (bilinear) by this to the input cells


def read_sidecar(model: Path) -> ModelInfo:
    """The sidecar of ``model``; raises DataError with one line naming the file."""
    path = sidecar_path(model)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise DataError(f"{path}: cannot read the model's sidecar: {exc.strerror}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: not a JSON model sidecar ({exc})") from None
    try:
        if raw["format_version"] != SIDECAR_FORMAT_VERSION:
            raise DataError(
                f"{path}: sidecar format_version {raw['format_version']!r} not supported"
            )
        info = ModelInfo(
            cell_px=int(raw["input"]["cell_px"]),
            size_multiple=int(raw["input"]["size_multiple"]),
            input_name=str(raw["input"]["name"]),
            version=str(raw["model_version"]),
            raw=raw,
            threshold_logit=float(raw["output"].get("threshold_logit", 0.0)),
            output_stride=int(raw["output"].get("output_stride", 1)),
        )
    except (KeyError, TypeError, AttributeError) as exc:
        raise DataError(f"{path}: model sidecar lacks {exc}") from None
    if not (1 <= info.cell_px <= 64 and 1 <= info.size_multiple <= 64) or (
        info.output_stride not in (1, 2, 4, 8) or info.size_multiple % info.output_stride
    ):
        raise DataError(f"{path}: implausible cell_px / size_multiple in the model sidecar")
    return info


class MissingBackendError(DataError):
    """The backend's package is not installed (the configured ``fcn_backend`` is at fault,
    not the model file)."""


class ContactModel:
    """The network and its sidecar, loaded once; ``run`` maps an input blob to logits."""

    def __init__(self, path: Path, backend: str) -> None:
        self.path = path
        self.backend = backend
        if not path.is_file():
            raise DataError(f"{path}: no such model file")
        self.info = read_sidecar(path)
        self.run: Callable[[NDArray[np.float32]], NDArray[np.float32]]
        if backend == "opencv":
            try:
                self._net = cv2.dnn.readNetFromONNX(str(path))
            except cv2.error as exc:
                detail = " ".join(str(exc).split())[-160:]
                raise DataError(f"{path}: OpenCV cannot load the ONNX model ({detail})") from None
            self.run = self._run_opencv
        elif backend == "onnxruntime":
            try:
                import onnxruntime
            except ImportError:
                raise MissingBackendError(
                    "onnxruntime is not installed (pip install 'swabd[onnx]')"
                ) from None
            options = onnxruntime.SessionOptions()
            # one core, no thread pool spinning next to the real-time cycle
            options.intra_op_num_threads = 1
            options.inter_op_num_threads = 1
            options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
            try:
                self._session = onnxruntime.InferenceSession(
                    str(path), options, providers=["CPUExecutionProvider"]
                )
            except Exception as exc:  # onnxruntime raises its own exception types
                detail = " ".join(str(exc).split())[-160:]
                raise DataError(f"{path}: onnxruntime cannot load the model ({detail})") from None
            self.run = self._run_onnxruntime
        else:
            raise DataError(f"unknown backend {backend!r} (allowed: {', '.join(BACKENDS)})")

    def _upsample(
        self, logits: NDArray[np.float32], blob: NDArray[np.float32]
    ) -> NDArray[np.float32]:
        if self.info.output_stride == 1:
            return logits
        size = (blob.shape[3], blob.shape[2])
        # (cv2's stubs do not carry the dtype: resize keeps float32)
        return cast("NDArray[np.float32]", cv2.resize(logits, size, interpolation=cv2.INTER_LINEAR))

    def _run_opencv(self, blob: NDArray[np.float32]) -> NDArray[np.float32]:
        self._net.setInput(blob)
        return self._upsample(self._net.forward()[0, 0], blob)

    def _run_onnxruntime(self, blob: NDArray[np.float32]) -> NDArray[np.float32]:
        return self._upsample(self._session.run(None, {self.info.input_name: blob})[0][0, 0], blob)


def _load(settings: TactileSettings, prefix: str) -> ContactModel:
    try:
        return ContactModel(model_path(settings), settings.fcn_backend)
    except MissingBackendError as exc:
        raise ConfigError(f"{prefix}fcn_backend = {settings.fcn_backend!r}: {exc}") from None
    except DataError as exc:
        raise ConfigError(f"{prefix}fcn_model_file = {settings.fcn_model_file!r}: {exc}") from None


def check_model(settings: TactileSettings) -> None:
    """The configured extractor's model loads (a no-op for the classical extractor): the
    command line's check after loading the configuration, so a bad path is one line before any
    device opens. ConfigError naming the key without its section, as a section's ``validate``
    does (the caller adds the file and the section)."""
    if settings.extractor == "fcn":
        _load(settings, "")


def load_model(settings: TactileSettings) -> ContactModel:
    """The configured model; any failure is a ConfigError naming the key."""
    return _load(settings, "tactile.")


def extractor_factory(
    settings: TactileSettings,
) -> Callable[[ReferenceFrame], ContactExtractor]:
    """reference -> extractor, for the configured extractor; the FCN model is loaded here,
    once (start-up), not when a reference is captured in the cycle."""
    film_geometry(settings)  # computed now, so the reference's first extractor costs ~1 ms
    if settings.extractor == "classical":
        return lambda reference: ContactExtractor(settings, reference)
    if settings.extractor == "colour":
        return lambda reference: ColourContactExtractor(settings, reference)
    model = load_model(settings)
    return lambda reference: FcnContactExtractor(settings, reference, model)


# ---------------------------------------------------------------------------------------------
# The network's input grid


class InputGrid:
    """Coarse grid <-> network cells: the sensing circle's bounding square, on the coarse grid,
    padded to whole cells (``pool`` coarse samples a side) and to ``size_multiple`` cells.

    Cell (i, j) covers the full-resolution pixels ``u0 + j * cell_px ... + cell_px`` (and the
    same in v), ``u0 = c0 * step - step // 2``: the coarse samples it averages are the centres
    of those pixel squares. Training (``training/data.py``) builds its truth on the same cells.
    """

    def __init__(
        self, settings: TactileSettings, cell_px: int, size_multiple: int, sign: float
    ) -> None:
        s = settings
        step = s.coarse_step_px
        if cell_px % step:
            raise ConfigError(
                f"tactile.coarse_step_px = {step}: must divide the FCN model's input cell "
                f"of {cell_px} px"
            )
        self.step, self.cell_px, self.sign = step, cell_px, sign
        self.pool = pool = cell_px // step
        h, w = s.image_height_px, s.image_width_px
        ch, cw = len(range(0, h, step)), len(range(0, w, step))
        cu, cv = s.sensing_centre_px
        radius = s.sensing_radius_px
        c0, r0 = math.floor((cu - radius) / step), math.floor((cv - radius) / step)
        c1, r1 = math.ceil((cu + radius) / step) + 1, math.ceil((cv + radius) / step) + 1

        def cells(n_samples: int) -> int:
            n = -(-n_samples // pool)
            return -(-n // size_multiple) * size_multiple

        self.shape = (cells(r1 - r0), cells(c1 - c0))  # network input (rows, cols)
        nr, nc = self.shape
        self.origin_px = (c0 * step - step // 2, r0 * step - step // 2)  # (u0, v0)
        # overlap of the padded crop [r0, r0 + nr*pool) x [c0, ...) with the coarse grid
        ys, xs = max(r0, 0), max(c0, 0)
        ye, xe = min(r0 + nr * pool, ch), min(c0 + nc * pool, cw)
        self.src = (slice(ys, ye), slice(xs, xe))  # in the coarse grid
        self.dst = (slice(ys - r0, ye - r0), slice(xs - c0, xe - c0))  # in the padded crop
        # the film (the whole sensing circle: the network sees the shaded rim band too)
        v, u = np.mgrid[r0 : r0 + nr * pool, c0 : c0 + nc * pool].astype(np.float32) * step
        film = (np.hypot(u - cu, v - cv) <= radius).astype(np.float32)
        self._film = film
        self._rel = np.zeros((nr * pool, nc * pool), np.float32)
        self.blob = np.zeros((1, 2, nr, nc), np.float32)
        self.blob[0, 1] = cv2.resize(film, (nc, nr), interpolation=cv2.INTER_AREA)

    def fill(self, ratio_c: NDArray[np.float32], gain: float) -> NDArray[np.float32]:
        """The network input for the coarse frame/reference ratio and the global gain."""
        rel, sign = self._rel, self.sign
        # rel = sign * (1 - ratio / gain), as one affine map, written into the padded crop
        np.multiply(ratio_c[self.src], np.float32(-sign / gain), out=rel[self.dst])
        rel[self.dst] += np.float32(sign)
        np.clip(rel, -1.0, 1.0, out=rel)
        rel *= self._film
        nr, nc = self.shape
        cv2.resize(rel, (nc, nr), dst=self.blob[0, 0], interpolation=cv2.INTER_AREA)
        return self.blob


# ---------------------------------------------------------------------------------------------
# The extractor


class FcnContactExtractor(ContactExtractor):
    """:class:`ContactExtractor`'s interface and statuses, with the contact region from the
    network. Reuses the classical extractor's reference and coarse-grid buffers (built once in
    its ``__init__``); one instance per camera, called from one thread."""

    def __init__(
        self, settings: TactileSettings, reference: ReferenceFrame, model: ContactModel
    ) -> None:
        super().__init__(settings, reference)
        self.model = model
        info = model.info
        self.grid = InputGrid(settings, info.cell_px, info.size_multiple, self._sign)
        self._threshold = info.threshold_logit
        # dilation of the segmented region: the refinement margin, in whole cells (>= 1)
        self._margin_cells = max(1, math.ceil(settings.refine_margin_px / info.cell_px))
        k = 2 * self._margin_cells + 1
        self._kernel = np.ones((k, k), np.uint8)
        nr, nc = self.grid.shape
        p = self.grid.pool
        self._member_c = np.zeros((nr * p, nc * p), np.uint8)
        self._mask_u8 = np.zeros((nr, nc), np.uint8)
        #: the last frame's network logits (for tools and tests)
        self.logits: NDArray[np.float32] | None = None

    def network_input(self, image: NDArray[np.uint8]) -> tuple[NDArray[np.float32], float]:
        """The network's input for a valid frame and the global gain, computed exactly as in
        :meth:`extract` (for training and tools; no validity checks, no state change)."""
        s = self.settings
        step = s.coarse_step_px
        ch, cw = self._coarse_shape
        if self._use_resize:
            sample = cv2.resize(image, (cw, ch), interpolation=cv2.INTER_NEAREST)
        else:
            sample = np.ascontiguousarray(image[::step, ::step])
        grey = cv2.cvtColor(sample, cv2.COLOR_BGR2GRAY)
        # (cv2's stubs do not carry the dtype: CV_32F)
        ratio = cast("NDArray[np.float32]", cv2.multiply(grey, self._inv_ref_c, dtype=cv2.CV_32F))
        gain = self._gain(ratio)
        return self.grid.fill(ratio, gain).copy(), gain

    def _extract(self, frame: TactileFrame) -> BlobMeasurement:
        s = self.settings
        # -- validity, ratio and gain: the classical extractor's checks, same buffers
        reason, ratio, gain = self._coarse_ratio(frame)
        if reason:
            return no_blob(ContactStatus.INVALID, frame, reason)
        # -- segmentation
        logits = self.model.run(self.grid.fill(ratio, gain))
        self.logits = logits
        cv2.compare(logits, self._threshold, cv2.CMP_GT, dst=self._mask_u8)  # type: ignore[call-overload]  # OpenCV takes a scalar src2
        n, labels, stats, centroids = cv2.connectedComponentsWithStats(
            self._mask_u8, connectivity=8, ltype=cv2.CV_16U
        )
        component = None
        if n > 1:
            largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
            component = (labels == largest).astype(np.uint8)
        # -- plausibility on the coarse grid: what is not the segmented blob must match
        blob_c, pressed, other = self._threshold_coarse(ratio, gain)
        in_blob = 0
        member: NDArray[np.uint8] | None = None
        if component is not None:
            # (cv2's stubs do not carry the dtype: dilate keeps uint8)
            member = cast("NDArray[np.uint8]", cv2.dilate(component, self._kernel))
            if pressed:
                p = self.grid.pool
                cv2.resize(
                    member,
                    None,
                    dst=self._member_c,
                    fx=p,
                    fy=p,
                    interpolation=cv2.INTER_NEAREST,
                )
                src, dst = self.grid.src, self.grid.dst
                in_blob = cv2.countNonZero(cv2.bitwise_and(blob_c[src], self._member_c[dst]))
        implausible = self._plausibility_reason(pressed, in_blob, other, gain)
        if implausible:
            return no_blob(ContactStatus.INVALID, frame, implausible)
        if component is None or member is None:
            return no_blob(ContactStatus.NO_CONTACT, frame)
        cell = self.grid.cell_px
        area_cells = int(stats[largest, cv2.CC_STAT_AREA])
        coarse_area = area_cells * cell * cell
        if coarse_area < 0.25 * s.min_blob_area_px2:
            return no_blob(ContactStatus.NO_CONTACT, frame)
        if coarse_area > 2.0 * s.max_blob_area_px2:
            return no_blob(ContactStatus.INVALID, frame, "blob too large")
        bx, by = int(stats[largest, cv2.CC_STAT_LEFT]), int(stats[largest, cv2.CC_STAT_TOP])
        bw, bh = int(stats[largest, cv2.CC_STAT_WIDTH]), int(stats[largest, cv2.CC_STAT_HEIGHT])
        cx, cy = centroids[largest]
        return self._refine_fcn(frame, gain, member, (bx, by, bw, bh), (cx, cy), area_cells)

    def _refine_fcn(
        self,
        frame: TactileFrame,
        gain: float,
        member: NDArray[np.uint8],
        box: tuple[int, int, int, int],
        centroid: tuple[float, float],
        area_cells: int,
    ) -> BlobMeasurement:
        """Sub-pixel centre and radius at full resolution, inside the segmented region."""
        s = self.settings
        image = frame.image
        h, w = image.shape[:2]
        grid, cell, m = self.grid, self.grid.cell_px, self._margin_cells
        nr, nc = grid.shape
        u0, v0 = grid.origin_px
        bx, by, bw, bh = box
        # the window: the dilated region's box, in whole cells, clipped to the image
        j0, j1 = max(bx - m, 0), min(bx + bw + m, nc)
        i0, i1 = max(by - m, 0), min(by + bh + m, nr)
        x0, x1 = u0 + j0 * cell, u0 + j1 * cell
        y0, y1 = v0 + i0 * cell, v0 + i1 * cell
        ox, oy = max(-x0, 0), max(-y0, 0)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 - x0 < 3 or y1 - y0 < 3:
            return no_blob(ContactStatus.NO_CONTACT, frame)
        member_full = cv2.resize(
            member[i0:i1, j0:j1], None, fx=cell, fy=cell, interpolation=cv2.INTER_NEAREST
        )[oy : oy + y1 - y0, ox : ox + x1 - x0]
        grey = cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY)
        ratio = cv2.multiply(grey, self._inv_ref[y0:y1, x0:x1], dtype=cv2.CV_32F)
        cu, cv = s.sensing_centre_px
        far_u, far_v = max(abs(x0 - cu), abs(x1 - 1 - cu)), max(abs(y0 - cv), abs(y1 - 1 - cv))
        inside = math.hypot(far_u, far_v) <= self._inner_radius_px
        mask = None if inside else self._mask[y0:y1, x0:x1]
        # local gain from the window's border (film, at least a margin away from the blob)
        border = np.concatenate((ratio[0], ratio[-1], ratio[1:-1, 0], ratio[1:-1, -1]))
        if mask is not None:
            ok = np.concatenate((mask[0], mask[-1], mask[1:-1, 0], mask[1:-1, -1])) > 0
            border = border[ok]
        if border.size >= 16:
            gain = float(np.partition(border, border.size // 2)[border.size // 2])
        # contrast: median relative change in a square ~0.35 r around the segment's centroid
        sign = self._sign
        radius_est = math.sqrt(area_cells / math.pi) * cell
        half = max(1, int(0.35 * radius_est))
        cxp = math.floor(u0 + (centroid[0] + 0.5) * cell) - x0  # the centre pixel
        cyp = math.floor(v0 + (centroid[1] + 0.5) * cell) - y0
        core = ratio[max(cyp - half, 0) : cyp + half + 1, max(cxp - half, 0) : cxp + half + 1]
        if core.size == 0:
            return no_blob(ContactStatus.NO_CONTACT, frame)
        core = core.ravel()
        contrast = sign * (1.0 - float(np.partition(core, core.size // 2)[core.size // 2]) / gain)
        if contrast < s.fcn_min_contrast_fraction:
            return no_blob(ContactStatus.NO_CONTACT, frame)
        if mask is not None:
            # a blob reaching the removed edge band would be biased: refuse it
            edge = self._band[y0:y1, x0:x1]
            level = min(s.threshold_fraction, 0.5 * contrast)
            limit = gain * (1.0 - sign * level)
            pressed = ratio < limit if sign > 0 else ratio > limit
            if np.any(pressed & (edge > 0) & (member_full > 0)):
                return no_blob(ContactStatus.INVALID, frame, "blob clipped by sensing edge")
        # soft coverage, as the classical refinement, restricted to the segmented region; the
        # dead zone shrinks for weak blobs (it must stay below c / 2)
        dead = min(s.dead_zone_fraction, 0.25 * contrast)
        span = contrast - 2.0 * dead
        weight = ratio * np.float32(-sign / (gain * span))
        weight += np.float32((sign - dead) / span)
        np.maximum(weight, 0.0, out=weight)
        np.minimum(weight, 1.0, out=weight)
        weight *= member_full
        if mask is not None:
            weight *= mask
        return self._measure_weighted(frame, weight, x0, y0, contrast)

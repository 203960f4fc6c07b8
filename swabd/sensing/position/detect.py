"""Lip landmarks + registered depth -> lips' centre, insertion direction, sampling point.

Camera frame: OpenCV's (x right, y down, z forward), metres. Depth images are registered to
the RGB image (one depth per RGB pixel, the same intrinsics), float metres, 0 or NaN invalid.

Per frame (:func:`detect_frame`):

1. exactly one face (else rejected: ``no_face`` / ``several_faces``);
2. the mouth rectangle: the bounding rectangle of landmarks 48-67, clipped to the image;
   at least ``min_valid_depth_fraction`` of it must have depth (``depth``);
3. the outer lip landmarks 48-59 in 3-D: a low percentile of the depths in a small window
   around each (``landmark_depth_percentile``: the lips are the nearest surface there, so a
   landmark placed on the lips' inner rim still reads the lip, not the mouth behind it; one
   noisy or missing pixel does not move it), back-projected; at least ``min_lip_points`` of
   them (``depth``);
4. the lip plane: MSAC over every triple of those points (at most 220, so exhaustive and
   deterministic), then least squares on the inliers (``plane_inlier_mm``), twice; at least
   ``min_lip_points`` inliers (``depth``). Its normal, oriented away from the camera, is the
   insertion direction; turned more than ``max_face_angle_deg`` from the line of sight to the
   lips the view into the mouth is too oblique (``turned``);
5. the lips' centre: the 12 outer lip landmarks' rays cut with the plane (all 12, also those
   without depth), averaged;
6. the sampling point ("the deepest point in the rectangle"): every valid pixel of the
   rectangle in 3-D, its depth *behind the lip plane* (along the normal, so the answer does not
   depend on the camera's viewing angle); the pixels at or beyond the ``deepest_percentile``
   of that depth are the deepest region, and its coordinate-wise median is the point (robust
   to single noisy or flying pixels, which one deepest pixel is not). If it lies less than
   ``min_mouth_depth_mm`` behind the lips, the mouth is not open (``mouth_closed``).

:class:`TargetAverager` averages ``frames_averaged`` accepted frames (points as means, the
axis as the normalised sum of unit vectors); a lips' centre that moved more than
``head_jump_limit_mm`` since the previous accepted frame aborts it (``head_jump``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

from swabd.core.errors import DataError
from swabd.core.hal import MouthPose
from swabd.core.transforms import rotvec_to_matrix

from . import PositionSettings
from .landmarks import LandmarkProvider, check_faces

#: iBUG 68-point indices
MOUTH = slice(48, 68)
OUTER_LIPS = slice(48, 60)

#: rejection kinds (``Rejection.kind``)
REJECTION_KINDS = (
    "unpaired",
    "no_face",
    "several_faces",
    "depth",
    "turned",
    "mouth_closed",
    "head_jump",
)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the RGB camera (the depth is registered to it), pixels."""

    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def parse(cls, text: str) -> Intrinsics:
        """``"fx,fy,cx,cy"``; DataError with one line if malformed."""
        parts = text.split(",")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            values = []
        if len(values) != 4 or not all(math.isfinite(v) for v in values):
            raise DataError(f"intrinsics {text!r}: expected four numbers fx,fy,cx,cy")
        if values[0] <= 0.0 or values[1] <= 0.0:
            raise DataError(f"intrinsics {text!r}: focal lengths must be > 0")
        return cls(*values)

    @classmethod
    def from_settings(cls, settings: PositionSettings) -> Intrinsics:
        return cls(*(float(v) for v in settings.camera_intrinsics_px))

    def rays(
        self, u: NDArray[np.float64] | NDArray[np.intp], v: NDArray[np.float64] | NDArray[np.intp]
    ) -> NDArray[np.float64]:
        """(N, 3) rays through pixels (u, v) with z = 1 (times depth: the 3-D point)."""
        u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
        return np.column_stack(((u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones(u.size)))


@dataclass(frozen=True)
class Rejection:
    """Why a frame (or an averaging) gave no target; ``kind`` is one of REJECTION_KINDS."""

    kind: str
    reason: str
    time_s: float


@dataclass(frozen=True)
class FrameDetection:
    """One accepted frame, camera frame."""

    time_s: float
    lips_centre_m: NDArray[np.float64]  # (3,)
    axis: NDArray[np.float64]  # (3,) unit, into the mouth (away from the camera)
    sampling_point_m: NDArray[np.float64]  # (3,) the deepest region of the mouth rectangle
    mouth_depth_m: float  # the sampling point behind the lip plane
    face_angle_deg: float  # lip normal vs the line of sight to the lips' centre
    valid_depth_fraction: float  # of the mouth rectangle
    lip_points: int  # outer lip landmarks in the plane fit (inliers)


@dataclass(frozen=True)
class Target:
    """Frames averaged into one sampling target, camera frame."""

    time_s: float  # capture time of the newest frame in it
    lips_centre_m: NDArray[np.float64]
    axis: NDArray[np.float64]
    sampling_point_m: NDArray[np.float64]
    mouth_depth_m: float
    frames: int

    def pose(self) -> MouthPose:
        """The target as the sequencer's MouthPose (the lips' centre and the axis)."""
        return MouthPose(self.lips_centre_m.copy(), self.axis.copy(), self.time_s)


@dataclass(frozen=True)
class CameraExtrinsics:
    """The RGB-D camera's pose in the world (arm base): world <- camera."""

    rotation: NDArray[np.float64]  # (3, 3)
    position_m: NDArray[np.float64]  # (3,) camera centre

    @classmethod
    def from_settings(cls, settings: PositionSettings) -> CameraExtrinsics:
        return cls(
            rotvec_to_matrix(np.asarray(settings.camera_rotvec_rad, dtype=float)),
            np.asarray(settings.camera_position_world_m, dtype=float),
        )

    def pose_to_world(self, pose: MouthPose) -> MouthPose:
        return MouthPose(
            self.rotation @ pose.point_m + self.position_m,
            self.rotation @ pose.axis,
            pose.capture_time_s,
        )


def valid_depth(depth_m: NDArray[np.float32]) -> NDArray[np.bool_]:
    """Mask of pixels with depth (finite and > 0)."""
    return np.isfinite(depth_m) & (depth_m > 0.0)


@lru_cache(maxsize=16)
def _triples(k: int) -> NDArray[np.intp]:
    return np.array(list(itertools.combinations(range(k), 3)), dtype=np.intp).reshape(-1, 3)


def fit_plane(
    points_m: NDArray[np.float64], inlier_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Robust plane through 3-D points: (unit normal, a point on it, inlier mask).

    MSAC over every triple (exhaustive: a handful of landmarks), then least squares (SVD) on
    the inliers, twice. The normal's sign is arbitrary."""
    p = np.asarray(points_m, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise ValueError("fit_plane: needs at least 3 points (N, 3)")
    tri = _triples(len(p))
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    normals = np.cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1)
    ok = length > 1e-12
    if not np.any(ok):  # measured data, not a caller's mistake: the detection rejects it
        raise DataError("the lip points are collinear: no plane through them")
    normals, a = normals[ok] / length[ok, None], a[ok]
    dist = np.abs(np.einsum("tkj,tj->tk", p[None, :, :] - a[:, None, :], normals))
    cost = (np.minimum(dist, inlier_m) ** 2).sum(axis=1)  # MSAC: outliers cost a constant
    best = int(np.argmin(cost))
    normal, mask = normals[best], dist[best] <= inlier_m
    centre = p[mask].mean(axis=0)
    for _ in range(2):
        if mask.sum() < 3:
            break
        centre = p[mask].mean(axis=0)
        normal = np.linalg.svd(p[mask] - centre)[2][2]
        mask = np.abs((p - centre) @ normal) <= inlier_m
    return normal, centre, mask


def _window_depth(
    depth: NDArray[np.float32],
    valid: NDArray[np.bool_],
    u: float,
    v: float,
    r: int,
    percentile: float,
) -> float:
    """The ``percentile`` of the valid depths within ``r`` px of (u, v); NaN if none."""
    h, w = depth.shape
    x, y = round(u), round(v)
    x0, x1, y0, y1 = max(x - r, 0), min(x + r + 1, w), max(y - r, 0), min(y + r + 1, h)
    if x0 >= x1 or y0 >= y1:
        return math.nan
    win, ok = depth[y0:y1, x0:x1], valid[y0:y1, x0:x1]
    return float(np.percentile(win[ok], percentile)) if ok.any() else math.nan


def check_images(rgb: object, depth_m: object) -> None:
    """DataError (one line) unless ``rgb`` is HxWx3 and ``depth_m`` a float HxW like it (the
    images come from files or another process: anything may arrive)."""
    if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3:
        shape = getattr(rgb, "shape", None)
        raise DataError(f"rgb image: expected H x W x 3, got shape {shape}")
    if not isinstance(depth_m, np.ndarray) or depth_m.ndim != 2:
        raise DataError(f"depth image: expected H x W, got shape {getattr(depth_m, 'shape', None)}")
    if depth_m.dtype.kind != "f":
        raise DataError(
            f"depth image: expected float metres, got {depth_m.dtype} (millimetres? divide by 1000)"
        )
    if depth_m.shape != rgb.shape[:2]:
        raise DataError(
            f"depth image {depth_m.shape[1]}x{depth_m.shape[0]} is not registered to the "
            f"{rgb.shape[1]}x{rgb.shape[0]} rgb image (sizes differ)"
        )


def detect_frame(
    depth_m: NDArray[np.floating[Any]],
    faces: Sequence[NDArray[np.float64]],
    intrinsics: Intrinsics,
    settings: PositionSettings,
    time_s: float,
) -> FrameDetection | Rejection:
    """One frame: the faces' landmarks (each (68, 2), pixels) and the registered depth;
    ``time_s`` its capture time (NaN for a frame without one), carried into the result."""
    s = settings
    faces = check_faces(faces)
    if not faces:
        return Rejection("no_face", "no face found", time_s)
    if len(faces) > 1:
        return Rejection("several_faces", f"{len(faces)} faces found (need exactly one)", time_s)
    lm = faces[0]
    depth = np.asarray(depth_m, dtype=np.float32)
    valid = valid_depth(depth)
    h, w = depth.shape
    mouth = lm[MOUTH]
    (x0, y0), (x1, y1) = np.floor(mouth.min(axis=0)), np.ceil(mouth.max(axis=0)) + 1
    x0, y0, x1, y1 = max(int(x0), 0), max(int(y0), 0), min(int(x1), w), min(int(y1), h)
    if x0 >= x1 or y0 >= y1:
        return Rejection("depth", "the mouth is outside the depth image", time_s)
    roi_valid = valid[y0:y1, x0:x1]
    fraction = float(roi_valid.mean())
    if fraction < s.min_valid_depth_fraction:
        return Rejection(
            "depth",
            f"too little valid depth in the mouth rectangle: {fraction:.0%} "
            f"(min {s.min_valid_depth_fraction:.0%})",
            time_s,
        )
    # the outer lips in 3-D
    outer = lm[OUTER_LIPS]
    r, q = s.landmark_depth_radius_px, s.landmark_depth_percentile
    z = np.array([_window_depth(depth, valid, u, v, r, q) for u, v in outer])
    rays = intrinsics.rays(outer[:, 0], outer[:, 1])
    have = np.isfinite(z)
    if int(have.sum()) < s.min_lip_points:
        return Rejection(
            "depth",
            f"too little valid depth at the lips: {int(have.sum())} of 12 outer lip landmarks "
            f"(min {s.min_lip_points})",
            time_s,
        )
    points = rays[have] * z[have, None]
    try:
        normal, centre, inliers = fit_plane(points, s.plane_inlier_mm * 1e-3)
    except DataError as exc:
        return Rejection("depth", str(exc), time_s)
    if int(inliers.sum()) < s.min_lip_points:
        return Rejection(
            "depth",
            f"the lips do not fit a plane: {int(inliers.sum())} of {len(points)} landmarks "
            f"within {s.plane_inlier_mm} mm (min {s.min_lip_points})",
            time_s,
        )
    if normal @ centre < 0.0:
        normal = -normal  # into the mouth: away from the camera
    along = rays @ normal
    if np.any(along <= 1e-9):
        return Rejection("turned", "the lip plane is seen edge-on", time_s)
    lips = ((centre @ normal) / along)[:, None] * rays
    lips_centre = lips.mean(axis=0)
    sight = lips_centre / np.linalg.norm(lips_centre)
    angle = math.degrees(math.acos(min(1.0, float(normal @ sight))))
    if angle > s.max_face_angle_deg:
        return Rejection(
            "turned",
            f"face turned {angle:.0f} deg from the camera (max {s.max_face_angle_deg:g} deg)",
            time_s,
        )
    # the deepest region of the rectangle, measured behind the lip plane
    vs, us = np.nonzero(roi_valid)
    pts = intrinsics.rays(us + x0, vs + y0) * depth[vs + y0, us + x0][:, None]
    behind = (pts - lips_centre) @ normal
    deepest = behind >= np.percentile(behind, s.deepest_percentile)
    sampling = np.median(pts[deepest], axis=0)
    mouth_depth = float((sampling - lips_centre) @ normal)
    if mouth_depth < s.min_mouth_depth_mm * 1e-3:
        return Rejection(
            "mouth_closed",
            f"mouth not open: the deepest point is {mouth_depth * 1e3:.0f} mm behind the lips "
            f"(min {s.min_mouth_depth_mm:g} mm)",
            time_s,
        )
    return FrameDetection(
        time_s=time_s,
        lips_centre_m=lips_centre,
        axis=normal,
        sampling_point_m=sampling,
        mouth_depth_m=mouth_depth,
        face_angle_deg=angle,
        valid_depth_fraction=fraction,
        lip_points=int(inliers.sum()),
    )


class MouthDetector:
    """A landmark provider plus :func:`detect_frame` for one camera."""

    def __init__(
        self, settings: PositionSettings, intrinsics: Intrinsics, provider: LandmarkProvider
    ) -> None:
        self.settings = settings
        self.intrinsics = intrinsics
        self.provider = provider

    def detect(
        self, rgb: NDArray[np.uint8], depth_m: NDArray[np.floating[Any]], time_s: float
    ) -> FrameDetection | Rejection:
        check_images(rgb, depth_m)
        faces = self.provider.faces(rgb)
        return detect_frame(depth_m, faces, self.intrinsics, self.settings, time_s)


class TargetAverager:
    """Averages accepted frames into a :class:`Target`; a head jump aborts (and restarts)."""

    def __init__(self, frames: int, head_jump_limit_m: float) -> None:
        if frames < 1:
            raise ValueError("frames must be >= 1")
        self.frames = frames
        self.head_jump_limit_m = head_jump_limit_m
        self._kept: list[FrameDetection] = []

    @classmethod
    def from_settings(cls, settings: PositionSettings) -> TargetAverager:
        return cls(settings.frames_averaged, settings.head_jump_limit_mm * 1e-3)

    @property
    def collected(self) -> int:
        return len(self._kept)

    def reset(self) -> None:
        self._kept.clear()

    def add(self, detection: FrameDetection) -> Target | Rejection | None:
        """None while collecting; the Target once complete (then it starts over); a
        ``head_jump`` Rejection if the lips moved too far since the previous accepted frame
        (the frames so far are dropped and collecting starts again from this one)."""
        if self._kept:
            jump = float(np.linalg.norm(detection.lips_centre_m - self._kept[-1].lips_centre_m))
            if jump > self.head_jump_limit_m:
                self._kept = [detection]
                return Rejection(
                    "head_jump",
                    f"head moved {jump * 1e3:.0f} mm between frames "
                    f"(limit {self.head_jump_limit_m * 1e3:g} mm): averaging restarted",
                    detection.time_s,
                )
        self._kept.append(detection)
        if len(self._kept) < self.frames:
            return None
        kept, self._kept = self._kept, []
        axis = np.sum([d.axis for d in kept], axis=0)
        return Target(
            time_s=kept[-1].time_s,
            lips_centre_m=np.mean([d.lips_centre_m for d in kept], axis=0),
            axis=axis / np.linalg.norm(axis),
            sampling_point_m=np.mean([d.sampling_point_m for d in kept], axis=0),
            mouth_depth_m=float(np.mean([d.mouth_depth_m for d in kept])),
            frames=len(kept),
        )


RgbT = TypeVar("RgbT")
DepthT = TypeVar("DepthT")


@dataclass(frozen=True)
class RgbdPair(Generic[RgbT, DepthT]):
    """An RGB image and its depth image, of whatever type the caller pairs."""

    time_s: float  # the RGB frame's
    rgb: RgbT
    depth: DepthT
    offset_s: float  # depth time - RGB time


def nearest_by_timestamp(
    rgb_times_s: Sequence[float], depth_times_s: Sequence[float], tolerance_s: float
) -> list[int | None]:
    """For each RGB time, the index of the nearest depth time if within ``tolerance_s``."""
    d = np.asarray(depth_times_s, dtype=float)
    if d.size == 0:
        return [None] * len(rgb_times_s)
    order = np.argsort(d, kind="stable")
    ds = d[order]
    out: list[int | None] = []
    for t in rgb_times_s:
        i = int(np.searchsorted(ds, t))
        best = min((j for j in (i - 1, i) if 0 <= j < ds.size), key=lambda j: abs(ds[j] - t))
        out.append(int(order[best]) if abs(ds[best] - t) <= tolerance_s else None)
    return out


def pair_frames(
    rgb: Sequence[tuple[float, RgbT]], depth: Sequence[tuple[float, DepthT]], tolerance_s: float
) -> list[RgbdPair[RgbT, DepthT] | Rejection]:
    """Each (time, RGB image) with its nearest (time, depth image), or an ``unpaired``
    Rejection naming the gap."""
    index = nearest_by_timestamp([t for t, _ in rgb], [t for t, _ in depth], tolerance_s)
    out: list[RgbdPair[RgbT, DepthT] | Rejection] = []
    for (t, image), j in zip(rgb, index, strict=True):
        if j is None:
            gap = min((abs(td - t) for td, _ in depth), default=math.inf)
            out.append(
                Rejection(
                    "unpaired",
                    f"no depth frame within {tolerance_s * 1e3:g} ms of the RGB frame at "
                    f"{t:.3f} s (nearest {gap * 1e3:.0f} ms)",
                    t,
                )
            )
        else:
            out.append(RgbdPair(t, image, depth[j][1], depth[j][0] - t))
    return out

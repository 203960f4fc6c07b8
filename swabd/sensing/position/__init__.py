"""Sampling position detection (paper: "Sampling Position Detection Algorithm").

An RGB image and the depth image registered to it (metres; 0 or NaN = no depth), the camera's
pinhole intrinsics, and 68 iBUG face landmarks from a pluggable provider give, per frame:

- the **mouth rectangle**: the bounding rectangle of the mouth landmarks 48-67 in the depth;
- the **lip plane**: a robust plane through the outer lip landmarks 48-59 in 3-D; its normal,
  oriented away from the camera (into the mouth), is the **insertion direction**;
- the **lips' centre**: the mean of the outer lip landmarks' rays cut with that plane;
- the **sampling point**: the deepest part of the mouth rectangle behind the lip plane.

Frames are paired by timestamp, rejected with a reason (no face, several faces, too little
valid depth, a face turned too far from the camera, a closed mouth) and averaged into one
target; a head jump between accepted frames aborts the averaging. See ``docs/position.md``.

Modules: :mod:`.detect` (geometry, per-frame detection, averaging, pairing, extrinsics),
:mod:`.landmarks` (providers: given landmarks, dlib), :mod:`.cli` (``swabd locate``).
"""

from __future__ import annotations

from swabd.core.config import ConfigError, param, settings_class


@settings_class
class PositionSettings:
    """[position]"""

    camera_image_size_px: tuple[int, int] = param("RGB-D image width, height", min=16)
    camera_intrinsics_px: tuple[float, float, float, float] = param(
        "fx, fy, cx, cy of the RGB camera"
    )
    camera_position_world_m: tuple[float, float, float] = param("camera centre in world")
    camera_rotvec_rad: tuple[float, float, float] = param("world <- camera rotation (OpenCV axes)")
    pairing_tolerance_s: float = param("largest RGB/depth timestamp difference", min=0, max=1)
    frames_averaged: int = param("accepted frames averaged into one target", min=1, max=100)
    min_valid_depth_fraction: float = param("of the mouth rectangle", min=0.0, max=1.0)
    min_lip_points: int = param("outer lip landmarks with depth (and in the plane)", min=3, max=12)
    landmark_depth_radius_px: int = param("depth window around a landmark", min=0, max=10)
    landmark_depth_percentile: float = param("a landmark's depth in its window", min=0, max=100)
    plane_inlier_mm: float = param("largest distance of a lip point from the plane", min=0.1)
    max_face_angle_deg: float = param("lip normal vs line of sight, at most", min=1.0, max=89.0)
    deepest_percentile: float = param("depth percentile that starts 'deepest'", min=50, max=100)
    min_mouth_depth_mm: float = param("deepest point behind the lips, at least", min=0.0)
    head_jump_limit_mm: float = param("lips' centre move between accepted frames", min=0.1)
    dlib_upsample: int = param(
        "dlib provider: times the image is upsampled before face detection", min=0, max=3
    )
    mediapipe_max_faces: int = param("mediapipe provider: faces looked for", min=1, max=10)
    mediapipe_min_confidence: float = param(
        "mediapipe provider: the face detector's score, at least", min=0.0, max=1.0
    )
    landmark_provider: str = param("the locator process's provider", choices=("dlib", "mediapipe"))

    def validate(self) -> None:
        fx, fy, cx, cy = self.camera_intrinsics_px
        w, h = self.camera_image_size_px
        if not (fx > 0.0 and fy > 0.0):
            raise ConfigError(
                f"camera_intrinsics_px = {list(self.camera_intrinsics_px)}: "
                "focal lengths must be > 0"
            )
        if not (0.0 <= cx < w and 0.0 <= cy < h):
            raise ConfigError(
                f"camera_intrinsics_px = {list(self.camera_intrinsics_px)}: the principal point "
                f"must lie inside the {w}x{h} image"
            )

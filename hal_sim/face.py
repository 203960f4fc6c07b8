"""RGB-D renderer of a face with an open mouth, with the truth a detector should find.

What an RGB-D camera (colour and depth registered to the colour camera, pinhole intrinsics)
sees of a patient saying "ah": a flat face with lips around an elliptic opening, and through
the opening the inside of the mouth of :mod:`hal_sim.throat` (the lips/teeth tunnel, tongue,
palate, the pharyngeal side walls and the posterior wall), plus a render-only cheek line where
the throat model has no surface. Everything inside the mouth is in the throat frame (origin
the lips' centre, z into the mouth, y up, x the patient's right), so the truth is exactly the
world's :meth:`~hal_sim.world.SimWorld.mouth_pose_world`:

- lips' centre: the throat origin; insertion direction: throat z;
- sampling point: the posterior wall on the axis (``throat_depth_m`` along z);
- the 68 iBUG landmarks: a face template on the face plane (the outer lip contour 48-59 an
  ellipse ``lip_margin_mm`` / ``lip_thickness_mm`` outside the opening, the inner contour
  60-67 on the opening's rim), projected into the image.

The face plane (and its landmarks) may be tilted from the throat axis by a small per-patient
rotation about the lips' centre (``throat_from_face``): real lips are not exactly square to the
throat, which is what limits a lip-plane detector's axis accuracy.

Depth: the camera distance of the surface hit (z of the camera frame, metres, float32), with
Gaussian noise growing with distance squared (stereo), pixels seen at a grazing angle
invalid, random hole blobs and speckle dropout (0 = invalid). RGB: flat colours per surface
with Lambert shading from a light at the camera, darker deeper in the mouth, and eyes, brows
and nostrils drawn at their landmarks (so a person, and maybe a face detector, sees a face).

Speed: rays are cast only inside the head's bounding box and, for the mouth's inside, only
through the opening; a 640x480 frame takes a few ms.

Limits: the face is a flat plane (no nose or chin relief, so nothing occludes the lips); the
landmarks are exact (detector error is added by the caller, :mod:`hal_sim.locator`); the
colours are not photometric; the background is a flat wall at ``background_distance_m``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

from swabd.core.transforms import rotvec_to_matrix

from .patient import random_patient
from .settings import FaceSettings, SimSettings
from .throat import ThroatGeometry

#: RGB colours of the surfaces (appearance only: nothing measures them)
_SKIN = (222.0, 176.0, 148.0)
_LIPS = (186.0, 88.0, 96.0)
_TEETH = (236.0, 232.0, 214.0)
_TONGUE = (206.0, 104.0, 116.0)
_PALATE = (196.0, 120.0, 128.0)
_CHEEK = (168.0, 78.0, 90.0)
_WALL = (150.0, 58.0, 70.0)
_POSTERIOR = (132.0, 44.0, 56.0)
_BACKGROUND = (118.0, 124.0, 130.0)
_EYE_WHITE, _IRIS, _BROW = (235, 235, 228), (58, 42, 36), (84, 60, 44)
_NOSE, _NOSTRIL = (190, 140, 118), (120, 70, 60)
_SURFACE_RGB = np.array(
    [_BACKGROUND, _SKIN, _LIPS, _TEETH, _TONGUE, _PALATE, _CHEEK, _WALL, _POSTERIOR],
    dtype=np.float32,
)
_BG, _SKIN_ID, _LIP_ID, _TEETH_ID, _TONGUE_ID, _PALATE_ID, _CHEEK_ID, _WALL_ID, _POST_ID = range(9)

#: camera <- throat of a face looking straight into the camera (throat x = -camera x,
#: throat y (up) = -camera y (down), throat z = camera z)
FACING_CAMERA = np.diag([-1.0, -1.0, 1.0])


@dataclass(frozen=True)
class MouthGeometry:
    """The mouth the renderer draws (metres; the throat model's names)."""

    opening_half_width_m: float
    opening_half_height_m: float
    lip_depth_m: float
    tongue_height_m: float
    palate_height_m: float
    wall_half_width_m: float
    pillar_length_m: float
    throat_depth_m: float


@dataclass(frozen=True)
class FaceScene:
    """Where the face is: camera <- throat rotation and the lips' centre in the camera."""

    camera_from_throat: np.ndarray  # (3, 3)
    lips_centre_camera_m: np.ndarray  # (3,)
    throat_from_face: np.ndarray  # (3, 3) the lips' plane tilt (identity: square to the axis)
    mouth: MouthGeometry


@dataclass(frozen=True)
class FaceFrame:
    """One rendered RGB-D frame and its truth (camera frame: x right, y down, z forward)."""

    rgb: np.ndarray  # (H, W, 3) uint8, RGB order
    depth_m: np.ndarray  # (H, W) float32, 0 = invalid
    landmarks_px: np.ndarray  # (68, 2) x right, y down
    lips_centre_m: np.ndarray  # (3,)
    insertion_axis: np.ndarray  # (3,) unit, into the mouth
    sampling_point_m: np.ndarray  # (3,) the posterior wall on the axis


def mouth_from_geometry(geometry: ThroatGeometry) -> MouthGeometry:
    """The renderer's mouth for a :class:`hal_sim.throat.ThroatGeometry`."""
    g = geometry
    return MouthGeometry(
        g.opening_half_width_m,
        g.opening_half_height_m,
        g.lip_depth_m,
        g.tongue_height_m,
        g.palate_height_m,
        g.wall_half_width_m,
        g.pillar_length_m,
        g.depth_m,
    )


def tilt_rotation(rng: np.random.Generator, std_deg: float) -> np.ndarray:
    """A small random rotation: a rotation vector with ``std_deg`` per axis about x and y."""
    wx, wy = rng.normal(0.0, math.radians(std_deg), 2)
    return rotvec_to_matrix(np.array([wx, wy, 0.0]))


def face_landmarks_mm(settings: FaceSettings, mouth: MouthGeometry) -> np.ndarray:
    """The 68 iBUG landmarks on the face plane (face frame, mm; x the patient's right, y up).

    iBUG numbering as an image shows it: 0-16 jaw from the image's left (the patient's right),
    17-26 brows, 27-35 nose, 36-47 eyes, 48-59 outer lips from the left corner over the upper
    lip, 60-67 inner lips likewise."""
    a, b = mouth.opening_half_width_m * 1e3, mouth.opening_half_height_m * 1e3
    ao, bo = a + settings.lip_margin_mm, b + settings.lip_thickness_mm
    pts = np.zeros((68, 2))
    k = np.arange(17)
    hw, hh, hc = (
        settings.head_half_width_mm,
        settings.head_half_height_mm,
        settings.head_centre_height_mm,
    )
    jaw_w, jaw_h = 0.93 * hw, 0.85 * hh
    pts[0:17] = np.column_stack(
        (jaw_w * np.cos(np.pi * k / 16), hc + 5.0 - (jaw_h + 5.0) * np.sin(np.pi * k / 16))
    )
    brow_y = hc + 0.5 * hh
    brow = np.linspace(0.72, 0.16, 5) * hw
    arc = 4.0 * np.sin(np.linspace(0.2, 2.9, 5))
    pts[17:22] = np.column_stack((brow, brow_y + arc))
    pts[22:27] = np.column_stack((-brow[::-1], brow_y + arc[::-1]))
    nose_top, nose_tip = hc + 0.36 * hh, bo + 0.3 * (hc + 0.36 * hh - bo)
    pts[27:31] = np.column_stack((np.zeros(4), np.linspace(nose_top, nose_tip, 4)))
    pts[31:36] = np.column_stack(
        (np.linspace(14.0, -14.0, 5), nose_tip - 8.0 + np.abs(np.linspace(-4, 4, 5)))
    )
    eye_y, eye_x, eye_w, eye_h = hc + 0.3 * hh, 0.42 * hw, 0.17 * hw, 5.0
    u = np.array([1.0, 0.5, -0.5, -1.0, -0.5, 0.5])  # outer/inner corner order below
    v = np.array([0.0, 1.0, 1.0, 0.0, -1.0, -1.0])
    pts[36:42] = np.column_stack((eye_x + eye_w * u, eye_y + eye_h * v))  # right: outer first
    pts[42:48] = np.column_stack((-eye_x + eye_w * u, eye_y + eye_h * v))  # left: inner first
    theta = np.radians(np.arange(12) * 30.0)
    pts[48:60] = np.column_stack((ao * np.cos(theta), bo * np.sin(theta)))
    theta = np.radians(np.array([0, 45, 90, 135, 180, 225, 270, 315], dtype=float))
    pts[60:68] = np.column_stack((a * np.cos(theta), b * np.sin(theta)))
    return pts


class FaceRenderer:
    """Renders :class:`FaceFrame` s for one camera (intrinsics, image size)."""

    def __init__(
        self,
        settings: FaceSettings,
        intrinsics: tuple[float, ...],
        image_size_px: tuple[int, ...],
    ) -> None:
        self.settings = settings
        self.fx, self.fy, self.cx, self.cy = (float(v) for v in intrinsics)
        self.width, self.height = int(image_size_px[0]), int(image_size_px[1])
        # normalised ray of every pixel centre (separable: one row, one column)
        self._xn = ((np.arange(self.width) - self.cx) / self.fx).astype(np.float32)
        self._yn = ((np.arange(self.height) - self.cy) / self.fy).astype(np.float32)

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        return self.fx, self.fy, self.cx, self.cy

    def project(self, points_camera_m: np.ndarray) -> np.ndarray:
        p = np.asarray(points_camera_m, dtype=float)
        return np.column_stack(
            (self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy)
        )

    def render(self, scene: FaceScene, rng: np.random.Generator) -> FaceFrame:
        """One frame of ``scene``; ``rng`` draws the depth noise and holes."""
        r_ct = np.asarray(scene.camera_from_throat, dtype=float)
        t_ct = np.asarray(scene.lips_centre_camera_m, dtype=float)
        r_cf = r_ct @ np.asarray(scene.throat_from_face, dtype=float)
        lm_face = np.column_stack(
            (face_landmarks_mm(self.settings, scene.mouth) * 1e-3, np.zeros(68))
        )
        landmarks = self.project(lm_face @ r_cf.T + t_ct)
        h, w = self.height, self.width
        depth = np.full((h, w), self.settings.background_distance_m, dtype=np.float32)
        rgb = np.empty((h, w, 3), dtype=np.uint8)
        rgb[:] = np.asarray(_BACKGROUND, dtype=np.uint8)
        box = self._head_box(r_cf, t_ct)
        if box is not None:
            x0, x1, y0, y1 = box
            d, sid, shade, grazing = (a.reshape(y1 - y0, x1 - x0) for a in self._cast(scene, box))
            rgb[y0:y1, x0:x1] = self._colour(sid, shade)
            depth[y0:y1, x0:x1] = self._degrade(d, sid, grazing, rng)
        self._draw_features(rgb, landmarks)
        axis = r_ct[:, 2].copy()
        return FaceFrame(
            rgb=rgb,
            depth_m=depth,
            landmarks_px=landmarks,
            lips_centre_m=t_ct.copy(),
            insertion_axis=axis,
            sampling_point_m=t_ct + scene.mouth.throat_depth_m * axis,
        )

    # --- geometry ------------------------------------------------------------------------
    def _head_box(self, r_cf: np.ndarray, t_ct: np.ndarray) -> tuple[int, int, int, int] | None:
        """Pixel box (x0, x1, y0, y1) around the face ellipse; None if it is not in view."""
        s = self.settings
        phi = np.linspace(0.0, 2.0 * math.pi, 48, endpoint=False)
        rim = np.column_stack(
            (
                s.head_half_width_mm * np.cos(phi),
                s.head_centre_height_mm + s.head_half_height_mm * np.sin(phi),
                np.zeros_like(phi),
            )
        )
        cam = (rim * 1e-3) @ r_cf.T + t_ct
        if np.any(cam[:, 2] <= 1e-3):
            return None
        uv = self.project(cam)
        x0, y0 = (int(v) - 1 for v in np.floor(uv.min(axis=0)))
        x1, y1 = (int(v) + 2 for v in np.ceil(uv.max(axis=0)))
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, self.width), min(y1, self.height)
        if x0 >= x1 or y0 >= y1:
            return None
        return x0, x1, y0, y1

    def _cast(self, scene: FaceScene, box: tuple[int, int, int, int]):
        """Depth, surface id, shade and grazing flag of every pixel of ``box`` (flat arrays).

        Rays have camera z = 1, so the ray parameter is the depth; their components are
        separable in the pixel row and column, so the face plane costs a few float32 passes."""
        s, m = self.settings, scene.mouth
        r_ct = np.asarray(scene.camera_from_throat, dtype=float)
        r_cf = r_ct @ np.asarray(scene.throat_from_face, dtype=float)
        x0, x1, y0, y1 = box
        xn, yn = self._xn[None, x0:x1], self._yn[y0:y1, None]
        to_camera = -np.asarray(scene.lips_centre_camera_m, dtype=float)
        o_t, o_f = r_ct.T @ to_camera, r_cf.T @ to_camera  # the camera centre (throat, face)

        def ray(rot: np.ndarray, k: int) -> np.ndarray:  # component k of the rays in a frame
            return (np.float32(rot[0, k]) * xn + np.float32(rot[1, k]) * yn) + np.float32(rot[2, k])

        fz = ray(r_cf, 2).ravel()
        with np.errstate(divide="ignore", invalid="ignore"):
            t_face = np.float32(-o_f[2]) / fz  # the face plane z_f = 0, seen from the front
        px = (np.float32(o_f[0]) + t_face * ray(r_cf, 0).ravel()).astype(np.float32)
        py = (np.float32(o_f[1]) + t_face * ray(r_cf, 1).ravel()).astype(np.float32)
        inv_len = (1.0 / np.sqrt(xn * xn + yn * yn + np.float32(1.0))).ravel()
        hw, hh = s.head_half_width_mm * 1e-3, s.head_half_height_mm * 1e-3
        rho_head = (px * np.float32(1.0 / hw)) ** 2 + (
            (py - np.float32(s.head_centre_height_mm * 1e-3)) * np.float32(1.0 / hh)
        ) ** 2
        a, b = m.opening_half_width_m, m.opening_half_height_m
        ao, bo = a + s.lip_margin_mm * 1e-3, b + s.lip_thickness_mm * 1e-3
        on_head = (fz > 1e-9) & (t_face > 0.0) & (rho_head <= 1.0)
        opening = on_head & ((px / np.float32(a)) ** 2 + (py / np.float32(b)) ** 2 < 1.0)
        skin = on_head & ~opening

        n = fz.size
        depth = np.full(n, s.background_distance_m, dtype=np.float32)
        sid = np.zeros(n, dtype=np.uint8)
        cos_true = np.ones(n, dtype=np.float32)  # |cos| between ray and surface normal
        light = np.zeros(n, dtype=np.float32)  # Lambert term with the fall-offs
        depth[skin] = t_face[skin]
        lips = ((px / np.float32(ao)) ** 2 + (py / np.float32(bo)) ** 2) <= 1.0
        sid[skin] = _SKIN_ID
        sid[skin & lips] = _LIP_ID
        cos_face = np.abs(fz) * inv_len
        cos_true[skin] = cos_face[skin]
        light[skin] = (cos_face * (1.0 - np.float32(0.45) * rho_head * rho_head))[skin]
        idx = np.flatnonzero(opening)
        if idx.size:
            d_t = np.column_stack([ray(r_ct, k).ravel()[idx] for k in range(3)]).astype(float)
            ti, si, dot, zi = _cast_inside(
                o_t, d_t, t_face[idx].astype(float), m, s.cheek_half_width_mm
            )
            hit = np.isfinite(ti)
            depth[idx] = np.where(hit, ti, s.background_distance_m)
            sid[idx] = np.where(hit, si, _BG)
            cos_true[idx] = np.abs(dot) * inv_len[idx]
            # darker deeper in: the light is at the camera and the mouth is a cavity
            light[idx] = cos_true[idx] / (1.0 + (zi / 0.06) ** 2)
        face = sid != _BG
        shade = np.where(face, np.float32(0.35) + np.float32(0.65) * light, np.float32(1.0))
        grazing = face & (cos_true < math.cos(math.radians(s.max_view_angle_deg)))
        return depth, sid, shade.astype(np.float32), grazing

    # --- appearance and sensor -----------------------------------------------------------
    @staticmethod
    def _colour(surface: np.ndarray, shade: np.ndarray) -> np.ndarray:
        rgb = _SURFACE_RGB[surface]
        rgb *= shade[..., None]
        np.clip(rgb, 0.0, 255.0, out=rgb)
        return rgb.astype(np.uint8)

    @staticmethod
    def _draw_features(image: np.ndarray, landmarks: np.ndarray) -> None:
        """Eyes, brows, nose line and nostrils at their landmarks (appearance only)."""
        lm = np.round(landmarks).astype(np.int32)
        size = max(2.0, float(np.ptp(lm[17:27, 0])))  # brow span, px
        thick = max(1, round(0.04 * size))
        for start in (36, 42):
            eye = lm[start : start + 6]
            cv2.fillPoly(image, [eye], _EYE_WHITE, lineType=cv2.LINE_AA)
            centre = eye.mean(axis=0)
            radius = max(1, round(0.45 * float(np.ptp(eye[:, 1]))))
            cv2.circle(image, (int(centre[0]), int(centre[1])), radius, _IRIS, -1, cv2.LINE_AA)
        for start in (17, 22):
            cv2.polylines(image, [lm[start : start + 5]], False, _BROW, thick, cv2.LINE_AA)
        cv2.polylines(image, [lm[27:31]], False, _NOSE, max(1, thick // 2), cv2.LINE_AA)
        for k in (32, 34):
            cv2.circle(image, (int(lm[k, 0]), int(lm[k, 1])), thick, _NOSTRIL, -1, cv2.LINE_AA)

    def _degrade(self, depth, surface, grazing, rng: np.random.Generator) -> np.ndarray:
        """Noise (sigma ~ z^2), grazing-angle dropout, speckle and hole blobs (one box)."""
        s = self.settings
        face = surface != _BG
        noise = rng.standard_normal(depth.shape, dtype=np.float32)
        noise *= np.float32(s.depth_noise_at_1m_mm * 1e-3) * depth * depth
        out = np.where(face, depth + noise, depth)
        invalid = grazing.copy()
        if s.dropout_fraction > 0.0:
            invalid |= face & (rng.random(depth.shape, dtype=np.float32) < s.dropout_fraction)
        holes = int(rng.poisson(s.hole_count)) if s.hole_count > 0.0 else 0
        if holes:
            mask = np.zeros(depth.shape, dtype=np.uint8)
            lo, hi = s.hole_radius_px
            rows, cols = depth.shape
            for _ in range(holes):
                centre = (int(rng.integers(0, cols)), int(rng.integers(0, rows)))
                cv2.circle(mask, centre, max(1, round(float(rng.uniform(lo, hi)))), 1, -1)
            invalid |= mask.astype(bool)
        out[invalid] = 0.0
        return out


def _cast_inside(o, d, t0, m: MouthGeometry, cheek_half_width_mm: float):
    """Cast rays that entered the opening at ``t0`` into the mouth (throat frame).

    Returns (t of the hit, surface id, ray·normal (unnormalised ray), depth z of the hit)."""
    ox, oy, oz = (float(v) for v in o)
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    a, b, lip = m.opening_half_width_m, m.opening_half_height_m, m.lip_depth_m
    w, cheek = m.wall_half_width_m, max(cheek_half_width_mm * 1e-3, m.wall_half_width_m)
    floor, ceil, back = m.tongue_height_m, m.palate_height_m, m.throat_depth_m
    pillar = back - m.pillar_length_m
    k = len(dx)
    with np.errstate(divide="ignore", invalid="ignore"):
        # the lips/teeth tunnel: exit through the elliptic wall before z = lip depth
        qa = (dx / a) ** 2 + (dy / b) ** 2
        qb = 2.0 * (ox * dx / a**2 + oy * dy / b**2)
        qc = (ox / a) ** 2 + (oy / b) ** 2 - 1.0
        disc = np.maximum(qb * qb - 4.0 * qa * qc, 0.0)
        t_tunnel = np.maximum((-qb + np.sqrt(disc)) / (2.0 * qa), t0)
        t_lip = (lip - oz) / dz
        in_tunnel = t_tunnel < t_lip
        x1, y1 = ox + t_lip * dx, oy + t_lip * dy
        # behind the teeth: the front faces of tongue, palate and cheeks at z = lip depth
        blocked = ~in_tunnel & ((y1 < floor) | (y1 > ceil) | (np.abs(x1) > cheek))
        inf = np.full(k, np.inf)
        t_floor = np.where(dy < 0.0, (floor - oy) / dy, inf)
        t_ceil = np.where(dy > 0.0, (ceil - oy) / dy, inf)
        t_back = (back - oz) / dz
        t_pillar = (pillar - oz) / dz
        x_pillar = ox + t_pillar * dx
        side = np.where(dx >= 0.0, 1.0, -1.0)
        t_cheek = np.where(dx != 0.0, (side * cheek - ox) / dx, inf)
        t_cheek = np.where(t_cheek < t_pillar, t_cheek, inf)
        t_front = np.where(np.abs(x_pillar) > w, t_pillar, inf)
        t_wall = np.where((dx != 0.0) & (np.abs(x_pillar) <= w), (side * w - ox) / dx, inf)
    cands = np.column_stack((t_floor, t_ceil, t_back, t_cheek, t_front, t_wall))
    which = np.argmin(cands, axis=1)
    t = cands[np.arange(k), which]
    ids = np.array([_TONGUE_ID, _PALATE_ID, _POST_ID, _CHEEK_ID, _WALL_ID, _WALL_ID], np.uint8)
    sid = ids[which]
    # ray . outward normal, per surface
    normal_dot = np.choose(which, [dy, -dy, -dz, -side * dx, -dz, -side * dx])
    # the tunnel and the blocked front faces take precedence
    xt, yt = ox + t_tunnel * dx, oy + t_tunnel * dy
    tun_dot = -(xt * dx / a**2 + yt * dy / b**2) / np.sqrt((xt / a**2) ** 2 + (yt / b**2) ** 2)
    t = np.where(in_tunnel, t_tunnel, np.where(blocked, t_lip, t))
    sid = np.where(in_tunnel, _TEETH_ID, sid).astype(np.uint8)
    front_id = np.where(y1 < floor, _TONGUE_ID, np.where(y1 > ceil, _PALATE_ID, _CHEEK_ID))
    sid = np.where(blocked, front_id, sid).astype(np.uint8)
    normal_dot = np.where(in_tunnel, tun_dot, np.where(blocked, -dz, normal_dot))
    z = oz + t * dz
    return t, sid, normal_dot, z


# --- scenes ------------------------------------------------------------------------------
def scene_in_camera(
    world_from_throat: np.ndarray,
    lips_world_m: np.ndarray,
    world_from_camera: np.ndarray,
    camera_world_m: np.ndarray,
    throat_from_face: np.ndarray,
    mouth: MouthGeometry,
) -> FaceScene:
    """The scene for a patient in the world seen by a camera with pose (rotation, position)."""
    r_cw = np.asarray(world_from_camera, dtype=float).T
    return FaceScene(
        camera_from_throat=r_cw @ np.asarray(world_from_throat, dtype=float),
        lips_centre_camera_m=r_cw @ (np.asarray(lips_world_m, float) - np.asarray(camera_world_m)),
        throat_from_face=np.asarray(throat_from_face, dtype=float),
        mouth=mouth,
    )


def random_scene(sim_settings: SimSettings, rng: np.random.Generator) -> FaceScene:
    """A stand-alone scene (tests, ``swabd locate --render-sim``): a random patient of
    ``[sim.patient]`` at a random distance, head pose and mouth opening, in front of the
    camera (the camera frame is the world frame)."""
    f = sim_settings.face
    patient = random_patient(sim_settings, rng)
    g = patient.throat_geometry(sim_settings)
    scale = float(rng.uniform(*f.opening_scale))
    mouth = mouth_from_geometry(g)
    mouth = dataclasses.replace(
        mouth,
        opening_half_width_m=mouth.opening_half_width_m * scale,
        opening_half_height_m=mouth.opening_half_height_m * scale,
    )
    view = math.radians(f.view_angle_max_deg)
    vx, vy = rng.uniform(-view, view, 2)
    tx, ty = patient.tilt_x_rad + vx, patient.tilt_y_rad + vy
    rx = rotvec_to_matrix(np.array([tx, 0.0, 0.0]))
    ry = rotvec_to_matrix(np.array([0.0, ty, 0.0]))
    distance = float(rng.uniform(*f.distance_m))
    lateral = rng.uniform(-0.03, 0.03, 2) * distance / 0.4
    return FaceScene(
        camera_from_throat=FACING_CAMERA @ rx @ ry,
        lips_centre_camera_m=np.array([lateral[0], lateral[1], distance]),
        throat_from_face=tilt_rotation(rng, f.lip_plane_tilt_std_deg),
        mouth=mouth,
    )

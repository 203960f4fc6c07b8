"""The photometric renderer's patch as plain formulas: the code before it was made faster
(issue 13 item 5), kept so tests/test_photometric.py can require the fast one to draw the same
bytes. Not collected by pytest."""

from __future__ import annotations

import math

import cv2
import numpy as np

from hal_sim.photometric import (
    BLOCK_PX,
    HALO_REACH,
    HARMONICS,
    PhotometricRenderer,
    _moments_truth,
)
from hal_sim.renderer import BlobTruth
from hal_sim.settings import PhotometricSettings


def shade_reference(
    p: PhotometricSettings,
    hx: np.ndarray,
    hy: np.ndarray,
    weight: np.ndarray,
    light: np.ndarray,
    half: np.ndarray,
) -> np.ndarray:
    """BGR radiance (rows x cols x 3, float32) of a surface with slopes (hx, hy) (rows x cols),
    lit by the strips with colour weights ``weight`` (rows x cols x K): one matrix product per
    term (every strip at once)."""
    rows, cols = hx.shape
    norm = cv2.magnitude(cv2.magnitude(hx, hy), np.ones_like(hx))
    inv = np.reciprocal(norm)
    normal = cv2.merge((-hx * inv, -hy * inv, inv))
    colours = np.asarray(p.light_bgr, np.float32)
    k = len(colours)
    if k > 4:  # cv2.transform takes at most 4 channels: the general product
        flat = normal.reshape(-1, 3)
        lam = flat @ light.T
        spec = flat @ half.T if p.specular_fraction > 0.0 else None
    else:
        lam = cv2.transform(normal, light).reshape(-1, k)
        spec = cv2.transform(normal, half).reshape(-1, k) if p.specular_fraction > 0.0 else None
    np.maximum(lam, 0.0, out=lam)
    if spec is not None:
        np.maximum(spec, 0.0, out=spec)
        spec = cv2.pow(spec, p.specular_exponent)
        spec *= np.float32(p.specular_fraction)
        lam += spec
    lam *= weight.reshape(-1, k)
    if k == 1:
        out = lam * colours
    elif k <= 4:
        out = cv2.transform(lam.reshape(rows, cols, k), colours.T.copy()).reshape(-1, 3)
    else:
        out = lam @ colours
    out += np.asarray(p.ambient_bgr, np.float32)
    return out.reshape(rows, cols, 3)


def camera_reference(
    self: PhotometricRenderer, radiance: np.ndarray, gain: float, offset: float
) -> np.ndarray:
    """Sensor (gain, shot and read noise, 8-bit) then MJPEG: uint8 BGR."""
    s, p = self.settings, self.settings.photometric
    signal = radiance * np.float32(gain) + np.float32(offset)
    np.maximum(signal, 0.0, out=signal)
    var = signal * np.float32(p.shot_noise_levels2_per_level)
    var += np.float32(s.noise_std_levels**2)
    size = signal.size
    if size >= self._normals.size:
        noise = self._rng.standard_normal(signal.shape, dtype=np.float32)
    else:
        start = int(self._rng.integers(self._normals.size - size))
        noise = self._normals[start : start + size].reshape(signal.shape).copy()
    noise *= np.sqrt(var)
    signal += noise
    out = np.clip(np.rint(signal), 0.0, 255.0).astype(np.uint8)
    return self._jpeg(out)


def draw_reference(
    self: PhotometricRenderer,
    image: np.ndarray,
    blob: BlobTruth,
    velocity: tuple[float, float],
    gain: float,
    offset: float,
) -> None:
    s, p = self.settings, self.settings.photometric
    rear = self._rear
    assert rear is not None
    h, w = image.shape[:2]
    r = blob.r_px
    q = 1.0 - blob.ellipticity
    major = r / math.sqrt(q) * (1.0 + sum(rear.amplitudes))
    reach = major + HALO_REACH * p.halo_width_fraction * r + 2.0
    line_s = p.rolling_shutter_line_s
    shear = abs(velocity[0]) + abs(velocity[1])
    reach += shear * line_s * (2.0 * reach)
    b = BLOCK_PX
    x0 = max(math.floor((blob.x_px - reach) / b) * b, 0)
    y0 = max(math.floor((blob.y_px - reach) / b) * b, 0)
    x1 = min(math.ceil((blob.x_px + reach) / b) * b, w)
    y1 = min(math.ceil((blob.y_px + reach) / b) * b, h)
    if x0 >= x1 or y0 >= y1:
        return
    # pixel centres relative to the contact's centre at the capture instant; with a rolling
    # shutter, row v sees the centre where it was (v - v_c) * line_s later
    u = np.arange(x0, x1, dtype=np.float32)[None, :]
    v = np.arange(y0, y1, dtype=np.float32)[:, None]
    late = (v - np.float32(blob.y_px)) * np.float32(line_s)
    du = u - (np.float32(blob.x_px) + np.float32(velocity[0]) * late)
    dv = v - (np.float32(blob.y_px) + np.float32(velocity[1]) * late)
    c, sn = np.float32(math.cos(blob.angle_rad)), np.float32(math.sin(blob.angle_rad))
    along = du * c + dv * sn
    across = dv * c - du * sn
    rho = np.sqrt(np.float32(q) * along * along + across * across / np.float32(q))
    # the outline's harmonics: cos(k theta - phi) = Re(z^k e^{-i phi}), z = e^{i theta}
    z = (along + 1j * across).astype(np.complex64)
    z /= np.maximum(np.abs(z), np.float32(1e-6))
    scale = np.ones(rho.shape, np.float32)
    power = z * z
    k_now = 2
    for k, a, ph in zip(HARMONICS, rear.amplitudes, rear.phases_rad, strict=True):
        while k_now < k:
            power *= z
            k_now += 1
        scale += np.float32(a) * (power * np.complex64(complex(math.cos(ph), -math.sin(ph)))).real
    sdist = rho / scale - np.float32(r)  # ~ signed distance from the outline (px)
    # depth: the indentation, tilted (linear across the contact), never negative
    depth0 = np.float32(p.indent_depth_fraction * r)
    ct, st = math.cos(rear.tilt_angle_rad), math.sin(rear.tilt_angle_rad)
    tilt = 1.0 + np.float32(rear.tilt_fraction / r) * (du * np.float32(ct) + dv * np.float32(st))
    depth = depth0 * np.maximum(tilt, np.float32(0.1))
    edge = np.float32(p.edge_width_fraction * r)
    halo_w = np.float32(p.halo_width_fraction * r)
    rim_w = np.float32(p.rim_width_fraction * r)
    # the rounded edge: 0.5 (1 - tanh(s / edge)) = 1 / (1 + exp(2 s / edge))
    core = 1.0 / (1.0 + cv2.exp(sdist * (2.0 / edge)))
    # the halo: the film dragged down beyond the outline, ~exp(-s / halo_w) outside
    halo = 1.0 / (1.0 + cv2.exp(sdist * (1.0 / halo_w)))
    halo *= np.float32(p.halo_depth_fraction)
    profile = (1.0 - np.float32(p.halo_depth_fraction)) * core + halo
    bump = np.exp(-(((sdist - rim_w) / rim_w) ** 2))
    height = -depth * profile + np.float32(p.rim_height_fraction) * depth0 * bump
    hy, hx = np.gradient(height)
    cu, cv = s.sensing_centre_px
    slope = np.float32(p.film_rim_slope / s.sensing_radius_px)
    hx -= slope * (u - np.float32(cu))
    hy -= slope * (v - np.float32(cv))
    film = self._film
    radiance = shade_reference(
        p, hx, hy, film.light_weight[y0:y1, x0:x1], film.light_dir, film.half_dir
    )
    coverage = np.clip(0.5 - sdist, 0.0, 1.0)
    if p.contact_darkening_fraction > 0.0:
        radiance *= (1.0 - np.float32(p.contact_darkening_fraction) * coverage)[..., None]
    radiance *= film.vig_alpha[y0:y1, x0:x1, None]
    radiance += film.housing[y0:y1, x0:x1]
    image[y0:y1, x0:x1] = camera_reference(self, radiance, gain, offset)
    self._truth = _moments_truth(coverage * film.vig_alpha[y0:y1, x0:x1].astype(bool), x0, y0)

"""Rotations (rotation vectors, Rodrigues) and the insertion frame.

The insertion frame (docs/architecture.md) has its origin at the detected sampling point
(the lips' centre), z along the detected insertion direction, y as close to world up as
z allows, and x = y × z (a proper, right-handed rotation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

WORLD_UP: NDArray[np.float64] = np.array([0.0, 0.0, 1.0])


def rotvec_to_matrix(rotvec: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rodrigues' formula."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    k = np.asarray(rotvec, dtype=float) / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], dtype=np.float64)
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def matrix_to_rotvec(matrix: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse of :func:`rotvec_to_matrix`, robust near 0 and pi."""
    cos_angle = max(-1.0, min(1.0, (float(np.trace(matrix)) - 1.0) / 2.0))
    angle = math.acos(cos_angle)
    if angle < 1e-9:  # first order: R ~ I + [w]x
        return 0.5 * np.array(
            [matrix[2, 1] - matrix[1, 2], matrix[0, 2] - matrix[2, 0], matrix[1, 0] - matrix[0, 1]]
        )
    if math.pi - angle < 1e-6:
        # axis from the largest diagonal term of (R + I) / 2
        b = (matrix + np.eye(3)) / 2.0
        i = int(np.argmax(np.diag(b)))
        axis = b[:, i] / math.sqrt(b[i, i])
        return axis * angle
    axis = np.array(
        [matrix[2, 1] - matrix[1, 2], matrix[0, 2] - matrix[2, 0], matrix[1, 0] - matrix[0, 1]]
    ) / (2.0 * math.sin(angle))
    return axis * angle


@dataclass(frozen=True)
class InsertionFrame:
    origin_m: NDArray[np.float64]  # world
    rotation: NDArray[np.float64]  # world <- insertion (columns: x, y, z axes in world)
    rotvec: NDArray[np.float64]  # the same rotation as a rotation vector (tool orientation target)

    def to_world(self, point_m: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.origin_m + self.rotation @ point_m

    def to_frame(self, point_world_m: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.rotation.T @ (point_world_m - self.origin_m)

    def vector_to_world(self, vector: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.rotation @ vector

    def vector_to_frame(self, vector_world: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.rotation.T @ vector_world


def insertion_frame(point_m: NDArray[np.float64], axis: NDArray[np.float64]) -> InsertionFrame:
    """The insertion frame for a sampling point and an insertion direction (world)."""
    z = np.asarray(axis, dtype=float)
    norm = float(np.linalg.norm(z))
    if not norm > 0.0 or not math.isfinite(norm):
        raise ValueError(f"insertion axis {axis!r} is not a direction")
    z = z / norm
    y = WORLD_UP - float(WORLD_UP @ z) * z
    if float(np.linalg.norm(y)) < 1e-6:
        raise ValueError("insertion axis is vertical: no 'up' for the frame")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    rotation = np.column_stack([x, y, z])
    return InsertionFrame(
        np.asarray(point_m, dtype=float).copy(), rotation, matrix_to_rotvec(rotation)
    )

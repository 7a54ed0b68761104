"""Camera projection, rigid transforms and rotation conversions.

Conventions (see ``DESIGN.md``): metres; object-to-camera pose ``x_cam = R @ X + t`` with
``R (..., 3, 3)`` and ``t (..., 3)``; OpenCV camera (x right, y down, z forward) with pixel
centres at integer coordinates.

``transform_points``, ``project_points`` and ``project`` accept either NumPy arrays or torch
tensors (they only use operators both share), so the same code serves the metrics (NumPy) and
the network/PnP hot paths (batched torch). Rotation conversions on tensors use kornia.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_axis_angle

Array = TypeVar("Array", np.ndarray, torch.Tensor)

__all__ = [
    "transform_points",
    "project",
    "project_points",
    "intrinsics_matrix",
    "pose_matrix",
    "random_rotation",
    "axis_angle_to_rotation_matrix",
    "rotation_matrix_to_axis_angle",
]


def transform_points(R: Array, t: Array, points: Array) -> Array:
    """Apply the rigid transform ``x -> R x + t`` to a set of points.

    Args:
        R: rotations ``(..., 3, 3)``.
        t: translations ``(..., 3)``.
        points: points ``(..., P, 3)`` in the source frame.

    Returns:
        Transformed points ``(..., P, 3)``.
    """
    return points @ R.swapaxes(-1, -2) + t[..., None, :]


def project(points_cam: Array, K: Array) -> Array:
    """Pinhole projection of camera-frame points to pixels.

    Args:
        points_cam: points ``(..., P, 3)`` in the camera frame (z > 0 in front of the camera).
        K: intrinsics ``(..., 3, 3)``.

    Returns:
        Pixel coordinates ``(..., P, 2)``; pixel centres are at integer coordinates.
    """
    uvw = points_cam @ K.swapaxes(-1, -2)
    return uvw[..., :2] / uvw[..., 2:3]


def project_points(points: Array, K: Array, R: Array, t: Array) -> Array:
    """Project object-frame points with pose ``(R, t)`` and intrinsics ``K``.

    Args:
        points: object points ``(..., P, 3)``.
        K: intrinsics ``(..., 3, 3)``.
        R: rotations ``(..., 3, 3)``.
        t: translations ``(..., 3)``.

    Returns:
        Pixel coordinates ``(..., P, 2)``.
    """
    return project(transform_points(R, t, points), K)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The ``(3, 3)`` float64 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def pose_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack ``R (3, 3)`` and ``t (3,)`` into the homogeneous ``(4, 4)`` matrix ``[[R, t], [0, 1]]``."""
    T = np.eye(4, dtype=np.float64)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation ``(3, 3)`` drawn uniformly from SO(3) (unit quaternion from a 4D Gaussian)."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )

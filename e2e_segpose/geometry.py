"""Camera projection, rigid transforms, camera and pose matrices, random rotations.

Conventions: metres; object-to-camera pose ``x_cam = R @ X + t`` with ``R (..., 3, 3)`` and
``t (..., 3)``; OpenCV camera (x right, y down, z forward) with pixel centres at integer
coordinates.

``transform_points``, ``project`` and ``project_points`` (from :mod:`e2e_segpose.layers.camera`)
accept either NumPy arrays or torch tensors (they only use operators both share), so the same
code serves the metrics (NumPy) and the network/PnP hot paths (batched torch).
"""

from __future__ import annotations

import numpy as np

from e2e_segpose.layers.camera import project, project_points, transform_points

__all__ = [
    "transform_points",
    "project",
    "project_points",
    "intrinsics_matrix",
    "pose_matrix",
    "random_rotation",
]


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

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
    "check_camera_matrix",
    "pose_matrix",
    "random_rotation",
]


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The ``(3, 3)`` float64 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def _pinhole_problem(K: np.ndarray) -> str | None:
    """What keeps one finite ``K (3, 3)`` from being a pinhole camera, or ``None``."""
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        return f"the focal lengths fx = {K[0, 0]:g} and fy = {K[1, 1]:g} must be positive"
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        return "the rows below the diagonal must be [0, fy, cy] and [0, 0, 1]"
    return None


def check_camera_matrix(K: object, name: str = "K", *, batched: bool = False) -> np.ndarray:
    """``K`` as float64 pinhole camera matrices, or ``ValueError`` naming ``name`` and what was expected.

    A pinhole camera is ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with finite entries and ``fx, fy > 0``
    (any skew ``s``). This is the one camera check of the library: the BOP reader, the fusion, the
    ``Predictor`` and the command line all call it.

    Args:
        K: ``(3, 3)``, or with ``batched`` ``(B, 3, 3)``; a NumPy array, a torch tensor or nested lists.
        name: what the message calls it (an argument, or a file and image).
        batched: accept ``(B, 3, 3)`` (each matrix checked; the message names its index).

    Returns:
        ``(3, 3)`` or ``(B, 3, 3)`` float64 array.
    """
    if hasattr(K, "detach"):  # a torch tensor
        K = K.detach().cpu().double().numpy()
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (3, 3) camera matrix of numbers, got {type(K).__name__}") from None
    shapes = "(3, 3) or (B, 3, 3)" if batched else "(3, 3)"
    if K.shape[-2:] != (3, 3) or K.ndim not in ((2, 3) if batched else (2,)):
        raise ValueError(f"{name} must be a {shapes} camera matrix, got shape {K.shape}")
    if not np.isfinite(K).all():
        raise ValueError(f"{name} must be finite, got {K.tolist()}")
    for b, matrix in enumerate(K.reshape(-1, 3, 3)):
        problem = _pinhole_problem(matrix)
        if problem is not None:
            which = f"{name}[{b}]" if K.ndim == 3 else name
            raise ValueError(
                f"{which} must be a pinhole camera [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: {problem}, "
                f"got {matrix.tolist()}"
            )
    return K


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

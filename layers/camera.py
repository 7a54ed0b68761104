"""Pinhole camera: rigid transforms of points and their projection to pixels.

Conventions: object-to-camera pose ``x_cam = R @ X + t`` with ``R (..., 3, 3)`` and
``t (..., 3)``; OpenCV camera (x right, y down, z forward) with pixel centres at integer
coordinates.

The functions use only operators that torch tensors and NumPy arrays share (``@``,
``swapaxes``, slicing), so they serve both the batched torch hot paths and NumPy callers;
nothing here imports NumPy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, TypeVar

import torch

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

Array = TypeVar("Array", "np.ndarray", torch.Tensor)

__all__ = ["transform_points", "project", "project_points"]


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

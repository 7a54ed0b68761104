"""Continuous rotational symmetry of an object, and the canonical pose it admits.

An object that looks the same after any rotation about an axis (a can, a bowl: a solid of
revolution with rotationally symmetric colours) has a whole circle of poses that give the same
image. Their projected bounding-box corners differ, so a network regressing corners from the
image cannot know which of them the annotation used, and an L1 regression settles between them.
BB8 (Rad & Lepetit 2017) removes the ambiguity by training on one *canonical* pose per class of
equivalent poses; :func:`canonical_pose` picks, for a continuous symmetry, the pose whose object
frame sees the camera in a fixed half-plane through the axis, so the corners are a function of
the image. The metrics of symmetric objects (ADD-S, symmetric REP) score every pose of the class
alike, so nothing else changes.

Convention: a pose maps object to camera, ``x_cam = R @ X + t``; the axis is a unit direction
``axis`` through the point ``origin`` of the object frame (metres).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from e2e_segpose.layers.so3 import axis_angle_to_rotation_matrix

__all__ = ["SymmetryAxis", "canonical_pose", "canonical_poses"]


@dataclass(frozen=True, eq=False)
class SymmetryAxis:
    """A continuous symmetry: the object is unchanged by any rotation about this line.

    Attributes:
        direction: ``(3,)`` unit vector in the object frame.
        origin: ``(3,)`` a point of the axis in the object frame, metres.
    """

    direction: np.ndarray
    origin: np.ndarray

    def __post_init__(self) -> None:
        direction = np.asarray(self.direction, dtype=np.float64).reshape(-1)
        origin = np.asarray(self.origin, dtype=np.float64).reshape(-1)
        if direction.shape != (3,) or origin.shape != (3,):
            raise ValueError(
                f"SymmetryAxis: direction and origin must have 3 elements, got {direction.shape}, {origin.shape}"
            )
        norm = np.linalg.norm(direction)
        if not np.isfinite(norm) or norm < 1e-9:
            raise ValueError(f"SymmetryAxis: direction must be a finite non-zero vector, got {direction.tolist()}")
        if not np.all(np.isfinite(origin)):
            raise ValueError(f"SymmetryAxis: origin must be finite, got {origin.tolist()}")
        object.__setattr__(self, "direction", direction / norm)
        object.__setattr__(self, "origin", origin)

    @property
    def reference(self) -> np.ndarray:
        """``(3,)`` unit vector perpendicular to the axis: the object-frame x axis projected off the
        axis (the y axis when the axis is within about 25 degrees of x)."""
        a = self.direction
        u = np.array([0.0, 1.0, 0.0]) if abs(a[0]) > 0.9 else np.array([1.0, 0.0, 0.0])
        e = u - (u @ a) * a
        return e / np.linalg.norm(e)


def canonical_pose(R: np.ndarray, t: np.ndarray, axis: SymmetryAxis) -> tuple[np.ndarray, np.ndarray]:
    """The pose equivalent to ``(R, t)`` under ``axis`` whose object frame sees the camera in the
    half-plane spanned by the axis and ``axis.reference``.

    With ``S`` the rotation by ``phi`` about the axis, ``(R S, t + R (o - S o))`` renders exactly
    as ``(R, t)``; the camera centre, in the new object frame, is ``o + S^T (c - o)`` with
    ``c = -R^T t``. ``phi`` is the angle from the reference to the part of ``c - o`` off the axis,
    so that part lands on the reference. A camera on the axis keeps ``phi = 0``.

    Args:
        R: ``(I, 3, 3)`` rotations.
        t: ``(I, 3)`` translations, metres.
        axis: the object's symmetry axis.

    Returns:
        ``R' (I, 3, 3)`` and ``t' (I, 3)``.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (R.shape[0], 3):
        raise ValueError(f"R must be (I, 3, 3) and t (I, 3), got {R.shape} and {t.shape}")
    a, o, e = axis.direction, axis.origin, axis.reference
    offset = -np.einsum("ikj,ik->ij", R, t) - o  # camera centre in the object frame minus o, (I, 3)
    off_axis = offset - (offset @ a)[:, None] * a
    phi = np.arctan2(np.cross(e, off_axis) @ a, off_axis @ e)
    phi = np.where(np.linalg.norm(off_axis, axis=1) > 1e-12, phi, 0.0)
    S = axis_angle_to_rotation_matrix(torch.from_numpy(phi[:, None] * a)).numpy()  # (I, 3, 3)
    return R @ S, t + np.einsum("ijk,ik->ij", R, o - S @ o)


def canonical_poses(
    R: np.ndarray, t: np.ndarray, axes: Sequence[SymmetryAxis | None]
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`canonical_pose` of each instance whose object has a symmetry axis; the others unchanged.

    Args:
        R: ``(I, 3, 3)`` rotations.
        t: ``(I, 3)`` translations, metres.
        axes: per instance, its object's ``symmetry_axis`` (``None``: no continuous symmetry).

    Returns:
        ``R' (I, 3, 3)`` and ``t' (I, 3)`` (new arrays).
    """
    R, t = np.array(R, dtype=np.float64), np.array(t, dtype=np.float64)
    if len(axes) != len(R):
        raise ValueError(f"axes: expected one per instance ({len(R)}), got {len(axes)}")
    for axis in {id(a): a for a in axes if a is not None}.values():  # one batched call per axis
        rows = np.array([a is axis for a in axes])
        R[rows], t[rows] = canonical_pose(R[rows], t[rows], axis)
    return R, t

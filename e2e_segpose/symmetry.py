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

from dataclasses import dataclass

import numpy as np

__all__ = ["SymmetryAxis", "axis_rotation", "canonical_pose"]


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
        if not np.isfinite(norm) or norm < 1e-9 or not np.all(np.isfinite(origin)):
            raise ValueError(f"SymmetryAxis: direction must be a finite non-zero vector, got {direction.tolist()}")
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


def axis_rotation(direction: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations ``(..., 3, 3)`` by ``angle (...)`` radians about the unit ``direction (3,)`` (Rodrigues)."""
    a = np.asarray(direction, dtype=np.float64)
    angle = np.asarray(angle, dtype=np.float64)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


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
    S = axis_rotation(a, phi)  # (I, 3, 3)
    return R @ S, t + np.einsum("ijk,ik->ij", R, o - S @ o)

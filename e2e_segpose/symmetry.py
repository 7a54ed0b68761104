"""Symmetries of an object (continuous axes, full rotational symmetry, discrete transforms) and the
canonical pose each admits.

An object that looks the same after any rotation about an axis (a can, a bowl: a solid of
revolution with rotationally symmetric colours) has a whole circle of poses that give the same
image. Their projected bounding-box corners differ, so a network regressing corners from the
image cannot know which of them the annotation used, and an L1 regression settles between them.
BB8 (Rad & Lepetit 2017) removes the ambiguity by training on one *canonical* pose per class of
equivalent poses; :func:`canonical_pose` picks, for a continuous symmetry, the pose whose object
frame sees the camera in a fixed half-plane through the axis, so the corners are a function of
the image. The metrics of symmetric objects (ADD-S, symmetric REP) score every pose of the class
alike, so nothing else changes.

The same holds for the other symmetries BOP's ``models_info.json`` lists (:class:`Symmetry`):

- discrete ones (``symmetries_discrete``: a box, a clamp), rigid transforms ``(R_s, t_s)`` that map
  the model onto itself: the canonical pose is the equivalent pose ``(R R_s, t + R t_s)`` (identity
  included) whose rotation is closest to the identity, as BB8 does;
- full rotational symmetry (two or more non-parallel continuous axes: a sphere): every rotation
  about the centre renders alike, so the canonical pose has the identity rotation, relative to the
  camera, and keeps the centre where it is;
- a continuous axis with discrete transforms beside it (a can with a flip of its ends): the
  transform that turns the axis most away from the camera is chosen, then :func:`canonical_pose`.

Convention: a pose maps object to camera, ``x_cam = R @ X + t``; the axis is a unit direction
``axis`` through the point ``origin`` of the object frame (metres).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from e2e_segpose.layers.so3 import axis_angle_to_rotation_matrix

__all__ = ["SymmetryAxis", "Symmetry", "canonical_pose", "canonical_symmetric_pose", "canonical_poses"]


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


def _poses(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``R (I, 3, 3)`` and ``t (I, 3)`` as float64, or ``ValueError`` giving their shapes."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (R.shape[0], 3):
        raise ValueError(f"R must be (I, 3, 3) and t (I, 3), got {R.shape} and {t.shape}")
    return R, t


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
    R, t = _poses(R, t)
    a, o, e = axis.direction, axis.origin, axis.reference
    offset = -np.einsum("ikj,ik->ij", R, t) - o  # camera centre in the object frame minus o, (I, 3)
    off_axis = offset - (offset @ a)[:, None] * a
    phi = np.arctan2(np.cross(e, off_axis) @ a, off_axis @ e)
    phi = np.where(np.linalg.norm(off_axis, axis=1) > 1e-12, phi, 0.0)
    S = axis_angle_to_rotation_matrix(torch.from_numpy(phi[:, None] * a)).numpy()  # (I, 3, 3)
    return R @ S, t + np.einsum("ijk,ik->ij", R, o - S @ o)


@dataclass(frozen=True, eq=False)
class Symmetry:
    """Every symmetry of an object that its canonical pose removes.

    Attributes:
        axes: the continuous symmetry axes (``symmetries_continuous``).
        discrete: ``(S, 4, 4)`` rigid transforms ``[[R_s, t_s], [0, 1]]`` (``t_s`` metres) that map the
            model onto itself (``symmetries_discrete``): the whole symmetry group but the identity, as
            BOP lists it (a list that is not closed under composition gives no single canonical pose).
    """

    axes: tuple[SymmetryAxis, ...] = ()
    discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))

    def __post_init__(self) -> None:
        axes = tuple(self.axes)
        if not all(isinstance(a, SymmetryAxis) for a in axes):
            raise ValueError("Symmetry: axes must be SymmetryAxis objects")
        discrete = np.asarray(self.discrete, dtype=np.float64).reshape(-1, 4, 4)
        if not np.isfinite(discrete).all():
            raise ValueError("Symmetry: discrete transforms must be finite")
        rotations = discrete[:, :3, :3]
        error = np.abs(rotations @ rotations.transpose(0, 2, 1) - np.eye(3)).max(initial=0.0)
        if error > 1e-3 or (len(discrete) and np.linalg.det(rotations).min() <= 0):
            raise ValueError(f"Symmetry: discrete transforms must hold rotations (|R R^T - I| = {error:.3g})")
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "discrete", discrete)

    @property
    def full(self) -> bool:
        """Two non-parallel continuous axes: any rotation about :attr:`centre` leaves the object unchanged."""
        directions = [a.direction for a in self.axes]
        return any(abs(u @ v) < 1.0 - 1e-6 for i, u in enumerate(directions) for v in directions[i + 1 :])

    @property
    def centre(self) -> np.ndarray:
        """``(3,)`` the point the rotations of a full symmetry keep fixed (the first axis' origin), metres."""
        return self.axes[0].origin if self.axes else np.zeros(3)


def _closest_discrete(
    R: np.ndarray, t: np.ndarray, discrete: np.ndarray, axis: SymmetryAxis | None
) -> tuple[np.ndarray, np.ndarray]:
    """The equivalent poses ``(R R_s, t + R t_s)``, ``s`` over the identity and ``discrete (S, 4, 4)``,
    that maximise ``trace(R R_s)`` (closest rotation to the identity), or with ``axis`` the depth
    component of the rotated axis direction ``(R R_s a)_z``."""
    transforms = np.concatenate([np.eye(4)[None], discrete])  # (S + 1, 4, 4)
    rotated = np.einsum("iab,sbc->isac", R, transforms[:, :3, :3])  # (I, S + 1, 3, 3)
    if axis is None:
        score = np.trace(rotated, axis1=2, axis2=3)
    else:
        score = rotated[:, :, 2, :] @ axis.direction
    best = score.argmax(axis=1)  # ties: the first, the identity before the listed transforms
    R_s, t_s = transforms[best, :3, :3], transforms[best, :3, 3]
    return R @ R_s, t + np.einsum("iab,ib->ia", R, t_s)


def canonical_symmetric_pose(R: np.ndarray, t: np.ndarray, symmetry: Symmetry) -> tuple[np.ndarray, np.ndarray]:
    """The canonical pose equivalent to ``(R, t)`` under ``symmetry`` (see the module docstring).

    Args:
        R: ``(I, 3, 3)`` rotations.
        t: ``(I, 3)`` translations, metres.
        symmetry: the object's symmetries.

    Returns:
        ``R' (I, 3, 3)`` and ``t' (I, 3)``.
    """
    R, t = _poses(R, t)
    if symmetry.full:
        c = symmetry.centre
        return np.broadcast_to(np.eye(3), R.shape).copy(), R @ c + t - c
    axis = symmetry.axes[0] if symmetry.axes else None
    if len(symmetry.discrete):
        R, t = _closest_discrete(R, t, symmetry.discrete, axis)
    return (R, t) if axis is None else canonical_pose(R, t, axis)


def canonical_poses(
    R: np.ndarray, t: np.ndarray, symmetries: Sequence[Symmetry | SymmetryAxis | None]
) -> tuple[np.ndarray, np.ndarray]:
    """The canonical pose of each instance whose object has a symmetry; the others unchanged.

    Args:
        R: ``(I, 3, 3)`` rotations.
        t: ``(I, 3)`` translations, metres.
        symmetries: per instance, its object's :class:`Symmetry` (an axis alone: :func:`canonical_pose`;
            ``None``: no symmetry).

    Returns:
        ``R' (I, 3, 3)`` and ``t' (I, 3)`` (new arrays).
    """
    R, t = np.array(R, dtype=np.float64), np.array(t, dtype=np.float64)
    if len(symmetries) != len(R):
        raise ValueError(f"symmetries: expected one per instance ({len(R)}), got {len(symmetries)}")
    for symmetry in {id(s): s for s in symmetries if s is not None}.values():  # one batched call per symmetry
        rows = np.array([s is symmetry for s in symmetries])
        if isinstance(symmetry, SymmetryAxis):
            R[rows], t[rows] = canonical_pose(R[rows], t[rows], symmetry)
        else:
            R[rows], t[rows] = canonical_symmetric_pose(R[rows], t[rows], symmetry)
    return R, t

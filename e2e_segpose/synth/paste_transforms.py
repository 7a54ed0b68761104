"""The pose of a pasted object or foreground and the warp of its patch (:mod:`e2e_segpose.synth.paste`).

**The pose of a pasted object.** A pasted object is drawn with a scale ``s``, an in-plane angle
``a`` and the output pixel ``c`` its origin moves to. With the source camera ``K_s``, the output
camera ``K_o``, the source pose ``(R, t)``, its viewing ray ``r = t / |t|`` and the new one
``r' ~ K_o^-1 [c, 1]``, :func:`paste_transform` writes::

    A = Rot(r -> z)                          turn the camera to look at the object along its ray
    B = Rot(z -> r') @ Rot(z, a)             spin about that axis, turn to look along the new ray
    R' = B A R,  t' = B A t / s              the written pose: on ray r', at distance |t| / s
    H = K_o B diag(s, s, 1) A K_s^-1         the warp of the patch, source to output pixels

``Rot(u -> v)`` is the smallest rotation taking ``u`` to ``v``. ``A`` and ``B`` turn the camera
about its centre, so ``K_o B A K_s^-1`` maps the image of every point of the object exactly (a
homography, whatever the depths): the in-plane rotation and the move add no error, and the
object keeps the side it showed the camera (shifting ``t`` at a fixed ``R`` instead would turn
it against its patch by the angle between the two rays, up to half the field of view). The one
approximation is the scale: in the turned camera ``diag(s, s, 1)`` enlarges the image ``s``
times about the object's centre, which moving the object to distance ``|t| / s`` does exactly
only for the points in the plane through its origin across the ray (weak perspective); a
point at distance ``d`` along the ray and ``x`` across it from the origin lands off by about
``f s |1 - s| |x d| / |t|^2`` pixels (``f`` the focal length; 10 cm and 10 cm, ``s = 1.25``,
``f = 572``, ``|t| = 0.8`` m: 2.8 px). Scaling in the turned camera rather than about the
patch in the image keeps that error the same wherever the object is. ``s = 1``, ``a = 0`` and
``c`` the old projection give the identity (same camera); positive ``a`` turns the image
clockwise. ``tests/synth/test_paste.py`` measures the error on the projected keypoints.

**The pose of a pasted foreground.** A foreground is not scaled: it is turned with the camera
alone, so that its centre (the mean of its mask's pixels, source pixel ``p``, ray
``r ~ K_s^-1 [p, 1]``) moves to the output pixel ``c`` (uniform, as above; with ``pan=False``
it stays on its ray, ``c ~ K_o r``) and the image spins by ``a`` about it. With ``A`` and ``B``
as above for that ray, :func:`foreground_transform` gives ``Q = B A``, every instance's pose
becomes ``R' = Q R``, ``t' = Q t`` and the foreground is warped by ``H = K_o Q K_s^-1``: exact
for every point whatever its depth (a camera turning about its centre), so the instances keep
their relative poses and their mutual occlusions. A scale is not offered (``scale`` must stay
``(1, 1)``): the scale above is exact only in the plane across one object's ray, and moving
each object to ``t / s`` keeps it on its ray, at the same image position, where enlarging the
image about the foreground's centre moves it outward; for several objects at different depths
and positions no single warp agrees with the moved poses.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from e2e_segpose.data.checks import check_intrinsics

__all__ = ["paste_transform", "foreground_transform"]


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """``(3, 3)`` rotation by ``angle`` radians about the unit ``axis (3,)``."""
    return cv2.Rodrigues(np.asarray(axis, dtype=np.float64).reshape(3, 1) * float(angle))[0]


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest ``(3, 3)`` rotation taking unit vector ``a`` to unit vector ``b``."""
    axis = np.cross(a, b)
    sin = float(np.linalg.norm(axis))
    if sin < 1e-15:
        return np.eye(3)  # the rays coincide (they are never opposite: both look forward)
    return _rotation(axis / sin, float(np.arctan2(sin, float(a @ b))))


def _camera_turns(
    ray: np.ndarray, K_out: np.ndarray, angle: float, centre: Sequence[float]
) -> tuple[np.ndarray, np.ndarray]:
    """``A = Rot(ray -> z)`` and ``B = Rot(z -> r') @ Rot(z, angle)`` of the module docstring, ``(3, 3)`` each.

    ``ray (3,)`` is a unit vector, ``angle`` in degrees, ``centre (2,)`` the output pixel of ``r'``.
    """
    z = np.array([0.0, 0.0, 1.0])
    target = np.linalg.solve(K_out, [float(centre[0]), float(centre[1]), 1.0])
    to_axis = _rotation_between(ray, z)
    from_axis = _rotation_between(z, target / np.linalg.norm(target)) @ _rotation(z, np.radians(angle))
    return to_axis, from_axis


def paste_transform(
    K_src: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K_out: np.ndarray,
    scale: float,
    angle: float,
    centre: Sequence[float],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pose of a pasted object and the warp of its patch (the model of the module docstring).

    Args:
        K_src, K_out: ``(3, 3)`` source and output cameras.
        R, t: ``(3, 3)``, ``(3,)`` source pose (metres, ``t_z > 0``).
        scale: image scale ``s > 0`` (the object moves to distance ``|t| / s``).
        angle: in-plane rotation in degrees (clockwise in the image).
        centre: ``(2,)`` output pixel the projection of the object's origin moves to.

    Returns:
        ``R' (3, 3)``, ``t' (3,)`` and ``H (3, 3)``, the homography from source to output pixels.
    """
    K_src, K_out = check_intrinsics(K_src, "K_src"), check_intrinsics(K_out, "K_out")
    t = np.asarray(t, dtype=np.float64)
    if t.shape != (3,) or not t[2] > 0 or not scale > 0:
        raise ValueError(f"need t (3,) with t_z > 0 and scale > 0, got t {t.tolist()} and scale {scale}")
    to_axis, from_axis = _camera_turns(t / np.linalg.norm(t), K_out, angle, centre)
    Q = from_axis @ to_axis
    H = K_out @ from_axis @ np.diag([scale, scale, 1.0]) @ to_axis @ np.linalg.inv(K_src)
    return Q @ np.asarray(R, dtype=np.float64), Q @ t / scale, H / H[2, 2]


def foreground_transform(
    K_src: np.ndarray, pixel: Sequence[float], K_out: np.ndarray, angle: float, centre: Sequence[float]
) -> tuple[np.ndarray, np.ndarray]:
    """The camera turn of a pasted foreground (the module docstring): exact for every instance.

    Args:
        K_src, K_out: ``(3, 3)`` source and output cameras.
        pixel: ``(2,)`` source pixel of the foreground's centre.
        angle: in-plane rotation in degrees about it (clockwise in the image).
        centre: ``(2,)`` output pixel it moves to.

    Returns:
        ``Q (3, 3)``, the rotation of every pose (``R' = Q R``, ``t' = Q t``), and ``H (3, 3)``,
        the homography ``K_out Q K_src^-1`` from source to output pixels.
    """
    K_src, K_out = check_intrinsics(K_src, "K_src"), check_intrinsics(K_out, "K_out")
    ray = np.linalg.solve(K_src, [float(pixel[0]), float(pixel[1]), 1.0])
    to_axis, from_axis = _camera_turns(ray / np.linalg.norm(ray), K_out, angle, centre)
    Q = from_axis @ to_axis
    H = K_out @ Q @ np.linalg.inv(K_src)
    return Q, H / H[2, 2]

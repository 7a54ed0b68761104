"""The exponential map of SO(3): axis-angle vectors to rotation matrices.

The operations are those of kornia's ``axis_angle_to_rotation_matrix`` (0.9), in the same order,
so both give the same bits, forward and backward (``tests/layers/test_so3.py`` checks it), with
torch alone.
"""

from __future__ import annotations

import torch

__all__ = ["axis_angle_to_rotation_matrix", "SMALL_ANGLE2"]

SMALL_ANGLE2 = 1e-6
"""At squared angles up to this, the rotation comes from the Taylor series of Rodrigues' coefficients."""


def _rodrigues(axis_angle: torch.Tensor, theta2: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula ``(..., 3, 3)``; ``theta2`` ``(...)`` is the squared angle, positive."""
    theta = torch.sqrt(theta2)
    wx, wy, wz = (axis_angle / theta.unsqueeze(-1)).unbind(dim=-1)
    cos_theta = torch.cos(theta)
    sin_theta = torch.sin(theta)
    one_minus_cos = 1.0 - cos_theta
    wxwy = wx * wy
    wxwz = wx * wz
    wywz = wy * wz
    r00 = cos_theta + wx * wx * one_minus_cos
    r01 = wxwy * one_minus_cos - wz * sin_theta
    r02 = wy * sin_theta + wxwz * one_minus_cos
    r10 = wz * sin_theta + wxwy * one_minus_cos
    r11 = cos_theta + wy * wy * one_minus_cos
    r12 = -wx * sin_theta + wywz * one_minus_cos
    r20 = -wy * sin_theta + wxwz * one_minus_cos
    r21 = wx * sin_theta + wywz * one_minus_cos
    r22 = cos_theta + wz * wz * one_minus_cos
    rows = [torch.stack(row, dim=-1) for row in ((r00, r01, r02), (r10, r11, r12), (r20, r21, r22))]
    return torch.stack(rows, dim=-2)


def _rodrigues_taylor(axis_angle: torch.Tensor, theta2: torch.Tensor) -> torch.Tensor:
    """``I + a [v]x + b [v]x^2`` ``(..., 3, 3)`` with ``a = 1 - theta^2 / 6``, ``b = 1 / 2 - theta^2 / 24``.

    The series of ``sin(theta) / theta`` and ``(1 - cos(theta)) / theta^2`` kept to the
    ``theta^2`` term: the error, ``theta^5 / 120``, is below float64 rounding across the branch.
    """
    rx, ry, rz = axis_angle.unbind(-1)
    one = torch.ones_like(rx)
    a = one - theta2 / 6.0
    b = 0.5 * one - theta2 / 24.0
    rx2, ry2, rz2 = rx * rx, ry * ry, rz * rz
    rxry, rxrz, ryrz = rx * ry, rx * rz, ry * rz
    entries = [
        one - b * (ry2 + rz2),
        -a * rz + b * rxry,
        a * ry + b * rxrz,
        a * rz + b * rxry,
        one - b * (rx2 + rz2),
        -a * rx + b * ryrz,
        -a * ry + b * rxrz,
        a * rx + b * ryrz,
        one - b * (rx2 + ry2),
    ]
    return torch.stack(entries, dim=-1).reshape(list(axis_angle.shape[:-1]) + [3, 3])


def axis_angle_to_rotation_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """``Exp``: rotation vectors (unit axis times the angle in radians) to rotation matrices.

    Differentiable everywhere, the identity included: rows at squared angles up to
    :data:`SMALL_ANGLE2` use the Taylor series, and the Rodrigues branch they discard sees a
    stand-in angle of 1, so its backward never differentiates ``sqrt`` at 0.

    Args:
        axis_angle: rotation vectors ``(..., 3)``.

    Returns:
        Rotations ``(..., 3, 3)`` acting on column vectors (right-hand rule).

    Raises:
        ValueError: when ``axis_angle`` is not a tensor of shape ``(..., 3)``.
    """
    if not isinstance(axis_angle, torch.Tensor) or axis_angle.dim() == 0 or axis_angle.shape[-1] != 3:
        shape = tuple(axis_angle.shape) if isinstance(axis_angle, torch.Tensor) else type(axis_angle).__name__
        raise ValueError(f"axis_angle must be a torch.Tensor of shape (..., 3), got {shape}")
    theta2 = (axis_angle * axis_angle).sum(dim=-1)
    large = theta2 > SMALL_ANGLE2
    rotation = _rodrigues(axis_angle, torch.where(large, theta2, torch.ones_like(theta2)))
    return torch.where(large[..., None, None], rotation, _rodrigues_taylor(axis_angle, theta2))

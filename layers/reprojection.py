"""Weighted reprojection objective of the PnP layer: residuals, derivatives and exact Hessian.

The objective of one problem is

    f(R, t) = sum_m sum_c w_mc^2 * r_mc^2,    r_m = proj(K, R X_m + t) - x_m,

with ``proj(K, p) = (K p)[:2] / (K p)[2]`` (:func:`.camera.project`). Poses are
perturbed on the left, on the camera-frame points: ``p -> Exp(omega) p + v``, i.e.
``R -> Exp(omega) R`` and ``t -> Exp(omega) t + v``, with the tangent ordered
``xi = [omega, v]`` (``(..., 6)``). All derivatives below are taken with respect to ``xi`` at
``xi = 0``; with ``q = K p``, ``b = q_z``, ``u_c = q_c / b`` and ``k_c`` the rows of ``K``:

    d b / d xi   = [p x k_z, k_z]
    d u_c / d xi = [p x n_c, n_c] / b,        n_c = k_c - u_c k_z
    d^2 u_c / d xi^2 = ( S(n_c, p) - (J_c db^T + db J_c^T) ) / b

where ``S(n, p)`` is zero outside the rotation block and ``(n p^T + p n^T) / 2 - (n . p) I`` in
it (the second-order term of ``Exp(omega) p``). The objective's gradient and Hessian used by the
layer are ``g = sum w^2 r J`` and ``H = sum w^2 (J J^T + r d^2u)`` (both halved; the factor 2 of
``f`` cancels in every use). The linearisation stores the weighted residuals ``w r`` and
Jacobians ``w J``; the weighted normals ``w n_c / b`` are the translation block of ``w J``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .camera import transform_points
from .so3 import axis_angle_to_rotation_matrix

__all__ = [
    "Linearisation",
    "linearise",
    "weighted_cost",
    "gauss_newton_system",
    "gradient",
    "exact_hessian",
    "retract",
    "point_distance",
    "step_size",
]


class Linearisation(NamedTuple):
    """Weighted residuals and first derivatives of the reprojection at the current pose.

    Attributes:
        points_cam: camera-frame points ``p`` ``(B, M, 3)``.
        depth: the projective denominator ``b = (K p)_z`` ``(B, M)``.
        depth_gradient: ``d b / d xi = [p x k_z, k_z]`` ``(B, M, 6)``.
        residual: weighted residuals ``w * (proj(K, p) - x2d)`` ``(B, M, 2)``.
        jacobian: weighted Jacobians ``w * d r / d xi`` ``(B, M, 2, 6)`` (tangent ``[omega, v]``).
    """

    points_cam: torch.Tensor
    depth: torch.Tensor
    depth_gradient: torch.Tensor
    residual: torch.Tensor
    jacobian: torch.Tensor


def _skew(k: torch.Tensor) -> torch.Tensor:
    """``[k]_x`` ``(..., 3, 3)`` for ``k`` ``(..., 3)``; for row vectors, ``p @ [k]_x = p x k``."""
    zero = torch.zeros_like(k[..., 0])
    kx, ky, kz = k.unbind(-1)
    return torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], -1).unflatten(-1, (3, 3))


def _lifting(K: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``(B, 4, 24)`` matrix ``L`` with ``[X, 1] @ L = [p, q, dq_0, dq_1, dq_2]`` for every object point.

    ``p = R X + t``, ``q = K p`` and ``dq_j = d q_j / d xi = [p x k_j, k_j]`` (``k_j``: row ``j``
    of ``K``) are all linear in the homogeneous point, so one batched matmul yields the camera
    points, their projections and the projections' tangent derivatives.
    """
    Rt = torch.cat([R.transpose(1, 2), t[:, None]], 1)  # (B, 4, 3): [X, 1] @ Rt = p
    rot = Rt[:, None] @ _skew(K)  # (B, 3, 4, 3): [X, 1] @ rot_j = p x k_j
    trans = torch.zeros_like(rot)
    trans[:, :, 3] = K
    dq = torch.cat([rot, trans], -1).transpose(1, 2).flatten(2)  # (B, 4, 18)
    return torch.cat([Rt, Rt @ K.transpose(1, 2), dq], -1)


def linearise(
    x3d: torch.Tensor, x2d: torch.Tensor, weight: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor
) -> Linearisation:
    """Weighted residuals and Jacobians of all correspondences at pose ``(R, t)``.

    Args:
        x3d: object points ``(B, M, 3)``.
        x2d: observed pixels ``(B, M, 2)``.
        weight: per-coordinate weights ``(B, M, 2)``.
        K: intrinsics ``(B, 3, 3)``.
        R: rotations ``(B, 3, 3)``.
        t: translations ``(B, 3)``.
    """
    L = _lifting(K, R, t)
    lifted = torch.baddbmm(L[:, 3:4], x3d, L[:, :3])  # (B, M, 24)
    p, q = lifted[..., :3], lifted[..., 3:6]
    dq = lifted[..., 6:].unflatten(-1, (3, 6))
    depth = q[..., 2]
    u = q[..., :2] / depth[..., None]
    jacobian = (weight / depth[..., None])[..., None] * (dq[..., :2, :] - u[..., None] * dq[..., 2:, :])
    return Linearisation(p, depth, dq[..., 2, :], weight * (u - x2d), jacobian)


def weighted_cost(
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    weight: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    min_depth: float | None = None,
) -> torch.Tensor:
    """The objective ``sum w^2 ||proj(K, R X + t) - x2d||^2`` per problem, ``(B,)``.

    The projection is ``[X, 1] @ (K [R | t])^T`` followed by the division by depth, one batched
    matmul (the same map as :func:`.camera.project_points`, fused for the solver's
    inner loop).

    Args:
        x3d, x2d, K, R, t: as in :func:`linearise`.
        weight: per-coordinate weights ``(B, M, 2)``.
        min_depth: when given, a problem whose weighted points have a projective depth
            ``(K p)_z <= min_depth`` gets cost ``+inf`` (used to reject steps behind the camera).
    """
    KR = K @ R
    q = torch.baddbmm((K @ t[..., None]).transpose(1, 2), x3d, KR.transpose(1, 2))  # (B, M, 3)
    depth = q[..., 2:]
    sq = (weight * (q[..., :2] / depth - x2d)).square()
    if min_depth is None:
        return sq.sum(dim=(-1, -2))
    bad = depth <= min_depth  # (B, M, 1)
    behind = (bad & (weight != 0)).flatten(1).any(-1)
    cost = torch.where(bad, torch.zeros_like(sq), sq).sum(dim=(-1, -2))
    return torch.where(behind, torch.full_like(cost, float("inf")), cost)


def gauss_newton_system(lin: Linearisation) -> tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Newton matrix ``A = sum w^2 J^T J`` ``(B, 6, 6)`` and gradient ``g`` ``(B, 6)``."""
    wj = lin.jacobian.flatten(1, 2)
    A = wj.transpose(1, 2) @ wj
    return A, gradient(lin)


def gradient(lin: Linearisation) -> torch.Tensor:
    """Half the objective's gradient, ``g = sum_mc w_mc^2 r_mc J_mc`` ``(B, 6)``."""
    return (lin.residual.flatten(1)[:, None] @ lin.jacobian.flatten(1, 2)).squeeze(1)


def exact_hessian(lin: Linearisation, gn_matrix: torch.Tensor) -> torch.Tensor:
    """Half the objective's full Hessian ``sum w^2 (J J^T + r d^2 u)`` ``(B, 6, 6)``.

    Args:
        lin: the linearisation at the pose.
        gn_matrix: the Gauss-Newton part ``sum w^2 J^T J`` ``(B, 6, 6)`` of the same pose.
    """
    wr = lin.residual[..., None]  # (B, M, 2, 1)
    rj = torch.addcmul(wr[:, :, 0] * lin.jacobian[:, :, 0], wr[:, :, 1], lin.jacobian[:, :, 1])  # sum_c w^2 r_c J_c
    n_sum = rj[..., 3:]  # sum_c w^2 r_c n_c / b   (B, M, 3)
    sj = rj / lin.depth[..., None]  # sum_c w^2 r_c J_c / b   (B, M, 6)
    Q = n_sum.transpose(1, 2) @ lin.points_cam  # (B, 3, 3)
    eye = torch.eye(3, dtype=Q.dtype, device=Q.device)
    rot_block = 0.5 * (Q + Q.transpose(1, 2)) - Q.diagonal(dim1=1, dim2=2).sum(-1)[:, None, None] * eye
    Y = sj.transpose(1, 2) @ lin.depth_gradient  # (B, 6, 6)
    H = gn_matrix - Y - Y.transpose(1, 2)
    H[:, :3, :3] += rot_block
    return H


def retract(R: torch.Tensor, t: torch.Tensor, xi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply the left update ``p -> Exp(omega) p + v``: ``R' = Exp(omega) R``, ``t' = Exp(omega) t + v``.

    Args:
        R: rotations ``(B, 3, 3)``.
        t: translations ``(B, 3)``.
        xi: tangent steps ``[omega, v]`` ``(B, 6)``.
    """
    dR = axis_angle_to_rotation_matrix(xi[:, :3])
    return dR @ R, (dR @ t[..., None]).squeeze(-1) + xi[:, 3:]


def point_distance(x3d: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Mean distance of the camera-frame points to the camera centre ``(B,)``: the scene scale."""
    return transform_points(R, t, x3d).norm(dim=-1).mean(-1)


def step_size(xi: torch.Tensor, distance: torch.Tensor) -> torch.Tensor:
    """Scale-free size of tangent steps ``(B, 6)``: ``max(|omega|, |v| / distance)``, ``(B,)``.

    With ``distance`` from :func:`point_distance`, the size is invariant to scaling the scene.
    """
    tiny = torch.finfo(xi.dtype).tiny
    return torch.maximum(xi[:, :3].norm(dim=-1), xi[:, 3:].norm(dim=-1) / distance.clamp_min(tiny))

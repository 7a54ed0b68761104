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
``f`` cancels in every use).

With a robust kernel (:mod:`.robust`, unit threshold: the layer folds the threshold into the
weights) the objective is ``sum_m rho(s_m)``, ``s_m = sum_c w_mc^2 r_mc^2``. With ``g_m =
sum_c w_mc^2 r_mc J_mc`` and ``H_m`` its point's least-squares Hessian, half its gradient and
Hessian are

    g = sum_m rho'(s_m) g_m,      H = sum_m ( rho'(s_m) H_m + 2 rho''(s_m) g_m g_m^T ),

and the Gauss-Newton matrix is ``A = sum_m rho'(s_m) sum_c w_mc^2 J_mc J_mc^T`` (iteratively
reweighted least squares; positive semi-definite, as ``rho' > 0``). ``rho'' <= 0``, so ``H``
may be indefinite away from the optimum: Levenberg-Marquardt then takes ``A``.

*Candidates.* A problem may observe each 3D point ``X_m`` at ``C`` candidate pixels ``x_mk``
with weights ``w_mk`` (``x2d (B, M, C, 2)``; the ``C`` cells that vote for one keypoint). Their
Jacobians are the point's, ``J_m``, so every sum over the candidates collapses onto the point:
with ``W_m = sum_k rho'_mk w_mk^2`` and ``E_m = sum_k rho'_mk w_mk^2 (u_m - x_mk)`` (per image
coordinate), ``g``, ``A`` and the residual part of ``H`` are those of one point of weight
``sqrt(W_m)`` and weighted residual ``E_m / sqrt(W_m)``, and the kernel's curvature adds
``J_m^T S_m J_m`` with the 2 x 2 ``S_m = sum_k 2 rho''_mk (w_mk^2 r_mk)(w_mk^2 r_mk)^T``. The
model therefore costs one pass over the points plus a few element-wise operations over the
candidates (:func:`_reweighted`), exactly; a plain problem is the case ``C = 1``, and least
squares over plain problems needs none of it.

Layout: the solvers take a batch *planar* (:class:`PlanarProblem`, coordinates first,
``(B, k, M)``; :func:`planar` converts once per solve), so every per-point operation runs over
contiguous rows of ``M`` values and every sum over the points is a batched matrix product;
:func:`quadratic_model` evaluates the cost, ``g``, ``A = sum w^2 J J^T`` and ``H`` in one pass.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch

from .robust import KernelTerms, unit_kernel
from .types import PnPProblem, QuadraticModel

__all__ = [
    "PlanarProblem",
    "planar",
    "pose_matrix",
    "quadratic_model",
    "weighted_cost",
    "retract",
    "point_distance",
    "step_size",
]


class PlanarProblem(NamedTuple):
    """A batch of problems laid out for the solvers: coordinates first, points last.

    Attributes:
        points: homogeneous object points ``[X; 1]`` ``(B, 4, M)``.
        pixels: ``(B, 2, M)``, or ``(B, 2, M, C)`` for ``C`` candidates per point.
        weight: per-coordinate weights, the shape of ``pixels``.
        K: intrinsics ``(B, 3, 3)``.
        weighted: ``(B, M)`` bool, a non-zero weight in either coordinate (of any candidate).
    """

    points: torch.Tensor
    pixels: torch.Tensor
    weight: torch.Tensor
    K: torch.Tensor
    weighted: torch.Tensor


def planar(problem: PnPProblem) -> PlanarProblem:
    """``problem`` (``x3d (B, M, 3)``, ``x2d`` and ``weight`` ``(B, M[, C], 2)``, ``K``), planar."""
    x3d, x2d, weight, K = problem
    points = torch.cat([x3d, torch.ones_like(x3d[..., :1])], -1).transpose(1, 2).contiguous()
    order = (0, 2, 1) if x2d.dim() == 3 else (0, 3, 1, 2)
    weight = weight.permute(order).contiguous()
    weighted = (weight != 0).any(1)
    if weighted.dim() == 3:
        weighted = weighted.any(-1)
    return PlanarProblem(points, x2d.permute(order).contiguous(), weight, K, weighted)


def pose_matrix(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``[R | t]`` ``(..., 3, 4)`` from ``R`` ``(..., 3, 3)`` and ``t`` ``(..., 3)``: ``p = [R | t] [X; 1]``."""
    return torch.cat([R, t[..., None]], -1)


@functools.lru_cache(maxsize=16)
def _constants(dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Two constant linear maps, built once per dtype and device.

    ``skew`` ``(3, 9)``: ``k @ skew`` is ``[k]_x`` flattened (``[k]_x a = k x a``). ``rotation``
    ``(9, 36)``: ``vec(Q) @ rotation`` is the 6x6 matrix holding ``(Q + Q^T) / 2 - tr(Q) I`` in
    its rotation block and zeros elsewhere. They are made outside any inference mode, so that
    they serve every later call.
    """
    with torch.inference_mode(False), torch.no_grad():
        skew = torch.zeros(3, 3, 3, dtype=dtype, device=device)
        for k, (i, j) in enumerate([(2, 1), (0, 2), (1, 0)]):  # [e_k]_x has +1 at (i, j), -1 at (j, i)
            skew[k, i, j], skew[k, j, i] = 1.0, -1.0
        rotation = torch.zeros(3, 3, 6, 6, dtype=dtype, device=device)
        for i in range(3):
            for j in range(3):
                rotation[i, j, i, j] += 0.5
                rotation[i, j, j, i] += 0.5
            rotation[i, i, range(3), range(3)] -= 1.0
    return skew.view(3, 9), rotation.view(9, 36)


def _skew(k: torch.Tensor) -> torch.Tensor:
    """``[k]_x`` ``(B, 3, 3)`` for ``k`` ``(B, 3)``: ``[k]_x a = k x a``."""
    return (k @ _constants(k.dtype, k.device)[0]).view(-1, 3, 3)


def _cross(
    x0: torch.Tensor, x1: torch.Tensor, x2: torch.Tensor, y0: torch.Tensor, y1: torch.Tensor, y2: torch.Tensor
) -> list[torch.Tensor]:
    """The components of ``x x y``, given component by component (broadcasting)."""
    return [
        torch.addcmul(x1 * y2, x2, y1, value=-1),
        torch.addcmul(x2 * y0, x0, y2, value=-1),
        torch.addcmul(x0 * y1, x1, y0, value=-1),
    ]


def weighted_cost(problem: PlanarProblem, pose: torch.Tensor, kernel: str = "l2") -> torch.Tensor:
    """The objective ``sum w^2 ||proj(K, R X + t) - x2d||^2`` at one or several poses per problem.

    ``[X; 1]`` is projected by ``K [R | t]`` (one batched matmul, the map of
    :func:`.camera.project_points`). A pose that puts a weighted point on or behind the camera
    plane (``(K p)_z <= 0``) gets cost ``+inf``; unweighted points there contribute nothing.
    Where no input requires gradient, the projections are turned into weighted residuals in
    place: the same arithmetic without temporaries of their size, which at ``B = 1024``
    problems of 3 candidates and 80 points are megabytes each.

    Args:
        problem: ``B`` problems.
        pose: ``[R | t]`` ``(B, 3, 4)``, or ``(B, C, 3, 4)`` for ``C`` candidate poses per problem
            (problems without candidate pixels only).
        kernel: a name in :data:`.robust.KERNELS`; a robust kernel sums ``rho_1`` of each point's
            (each candidate's) squared weighted residual (see the module docstring).

    Returns:
        Costs ``(B,)`` or ``(B, C)``.
    """
    if problem.pixels.dim() == 4:
        lifted = torch.bmm(torch.cat([pose, torch.bmm(problem.K, pose)], 1), problem.points)
        depth = lifted[:, 5:]
        front = depth > 0
        u = lifted[:, 3:5] / torch.where(front, depth, 1.0)
        cost = _point_costs(problem, u, kernel).sum((-1, -2))
        return torch.where((problem.weighted > front[:, 0]).any(-1), float("inf"), cost)
    B, M = pose.shape[0], problem.points.shape[-1]
    candidates = pose.dim() == 4
    KRt = (problem.K[:, None] if candidates else problem.K) @ pose
    rows = 3 * pose.shape[1] if candidates else 3
    q = torch.bmm(KRt.reshape(B, rows, 4), problem.points).view(pose.shape[:-1] + (M,))  # (B, [C,] 3, M)
    pixels, weight, weighted = problem.pixels, problem.weight, problem.weighted
    if candidates:
        pixels, weight, weighted = pixels[:, None], weight[:, None], weighted[:, None]
    depth = q[..., 2:, :]
    behind = ~(depth > 0)  # NaN depths count as behind
    if q.requires_grad:
        u = q[..., :2, :] / torch.where(behind, 1.0, depth)
        squared = (weight * (u - pixels)).square()
    else:  # the same arithmetic in place: no temporaries of the size of q
        squared = q[..., :2, :].div_(depth.masked_fill_(behind, 1.0)).sub_(pixels).mul_(weight).square_()
    if kernel == "l2":
        cost = squared.sum((-1, -2))
    else:
        cost = unit_kernel(kernel, squared.sum(-2)).value.sum(-1)
    return torch.where((weighted & behind[..., 0, :]).any(-1), float("inf"), cost)


def quadratic_model(problem: PlanarProblem, pose: torch.Tensor, kernel: str = "l2") -> QuadraticModel:
    """Cost, gradient, Gauss-Newton matrix and exact Hessian of every problem at ``pose`` ``[R | t]`` ``(B, 3, 4)``.

    One matmul lifts the homogeneous points to ``[p; q]`` (``p = R X + t``, ``q = K p``); the
    weighted Jacobians ``w J_c = [p x a_c, a_c]`` with ``a_c = w_c n_c / b`` form a ``(B, 6, 2M)``
    matrix, so ``A = (wJ)(wJ)^T``. Per point, ``e = sum_c w_c^2 r_c n_c / b`` gives
    ``sum_c w_c^2 r_c J_c = [p x e, e]``, whose sum over the points is ``g``; with
    ``F = [p x e, e] / b`` the residual term of ``H`` is ``S(sum e p^T) - Y - Y^T``,
    ``Y = sum F db^T = [(sum F p^T) [k_z]_x, (sum F) k_z^T]``, the sums over the points read from
    one ``(B, 9, M) @ (B, M, 3)`` product. Points not in front of the camera (``b <= 0``) are
    evaluated at ``b = 1`` (finite values, so no NaN reaches a gradient) and make the cost
    ``+inf`` when they are weighted. A robust ``kernel`` (a name in :data:`.robust.KERNELS`) or
    candidate pixels go through :func:`_reweighted` first: the same pass then runs on the
    equivalent weights and weighted residuals, and the kernel's curvature is added to ``H``
    (the module docstring).
    """
    B, M = pose.shape[0], problem.points.shape[-1]
    K = problem.K
    lifted = torch.bmm(torch.cat([pose, torch.bmm(K, pose)], 1), problem.points)  # (B, 6, M): p, q
    depth = lifted[:, 5:]
    front = depth > 0
    inv_depth = torch.where(front, depth, 1.0).reciprocal()  # (B, 1, M)
    u = lifted[:, 3:5] * inv_depth
    if kernel == "l2" and problem.pixels.dim() == 3:
        weight = problem.weight
        residual = weight * (u - problem.pixels)  # (B, 2, M): w r
        cost, curvature = residual.square().sum((1, 2)), None
    else:
        weight, residual, curvature, cost = _reweighted(problem, u, kernel)
    # a_c = (w_c / b) (k_c - u_c k_z): (B, 3 components, 2 image coordinates, M)
    camera = K.transpose(1, 2)[..., None]  # (B, 3, 3, 1): [:, j, c] = K[c, j]
    normal = torch.addcmul(camera[:, :, :2], camera[:, :, 2:], u[:, None], value=-1)
    a = (weight * inv_depth)[:, None] * normal
    a0, a1, a2 = a.unbind(1)
    p0, p1, p2 = lifted[:, :3, None].unbind(1)
    jacobian = torch.stack([*_cross(p0, p1, p2, a0, a1, a2), a0, a1, a2], 1)  # (B, 6, 2, M): w J
    flat = jacobian.view(B, 6, 2 * M)
    (a_x, a_y), (r_x, r_y) = a.unbind(2), residual[:, None].unbind(2)
    e = torch.addcmul(a_x * r_x, a_y, r_y)  # (B, 3, M)
    rj = torch.cat([*_cross(p0, p1, p2, *e[:, :, None].unbind(1)), e], 1)  # (B, 6, M): sum_c w^2 r_c J_c
    A = torch.bmm(flat, flat.transpose(1, 2))
    g = rj.sum(-1)
    F = rj * inv_depth
    moments = torch.bmm(torch.cat([e, F], 1), lifted[:, :3].transpose(1, 2))  # (B, 9, 3): sum e p^T, sum F p^T
    kz = K[:, 2]
    Y = torch.cat([torch.bmm(moments[:, 3:], _skew(kz)), F.sum(-1)[..., None] * kz[:, None]], -1)
    rotation = (moments[:, :3].reshape(B, 9) @ _constants(K.dtype, K.device)[1]).view(B, 6, 6)
    H = A - Y - Y.transpose(1, 2) + rotation
    if curvature is not None:  # sum_m J_w^T S~ J_w over the points, S~ = (xx, xy, yy) (B, 3, M)
        jx, jy = jacobian.unbind(2)
        cross = torch.bmm(jx * curvature[:, 1:2], jy.transpose(1, 2))
        H = H + torch.bmm(jx * curvature[:, :1], jx.transpose(1, 2)) + cross + cross.transpose(1, 2)
        H = H + torch.bmm(jy * curvature[:, 2:], jy.transpose(1, 2))
    return QuadraticModel(torch.where((problem.weighted > front[:, 0]).any(-1), float("inf"), cost), g, A, H)


def _point_costs(problem: PlanarProblem, u: torch.Tensor, kernel: str) -> torch.Tensor:
    """Each point's (candidate's) cost ``rho(s)`` at the projections ``u`` ``(B, 2, M)``: ``(B, M[, C])``."""
    return _kernel_terms(problem, u, kernel)[0].value


def _kernel_terms(problem: PlanarProblem, u: torch.Tensor, kernel: str):
    """The kernel at each point's (candidate's) squared weighted residual, with ``u - x`` and ``w r``."""
    difference = (u[..., None] if problem.pixels.dim() == 4 else u) - problem.pixels  # (B, 2, M[, C])
    weighted = problem.weight * difference
    squared = weighted.square().sum(1)
    if kernel == "l2":
        one = torch.ones_like(squared)
        return KernelTerms(squared, one, torch.zeros_like(squared)), difference, weighted
    return unit_kernel(kernel, squared), difference, weighted


def _reweighted(
    problem: PlanarProblem, u: torch.Tensor, kernel: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """The per-point weights and weighted residuals that give the kernel's ``g``, ``A`` and ``H`` (module docstring).

    Args:
        problem: plain (``pixels (B, 2, M)``) or with candidates (``(B, 2, M, C)``).
        u: the points' projections ``(B, 2, M)``.
        kernel: a name in :data:`.robust.KERNELS`.

    Returns:
        ``sqrt(W)`` ``(B, 2, M)``; ``E / sqrt(W)`` ``(B, 2, M)`` (0 where ``W = 0``); the
        curvature ``S_m / sqrt(W_i W_j)`` as ``(xx, xy, yy)`` ``(B, 3, M)``, ``None`` for least
        squares; the cost ``(B,)``. Under least squares with candidates the cost is that of the
        merged points, ``sum W |u - xbar|^2``: the full cost less the candidates' weighted scatter
        about their means ``xbar``, a constant of the problem, which would otherwise drown the
        solver's cost comparisons in its rounding (:func:`weighted_cost` gives the full cost).
    """
    terms, difference, weighted = _kernel_terms(problem, u, kernel)
    scaled = problem.weight.square() * terms.first[:, None]  # rho' w^2
    W, E = scaled, scaled * difference
    if problem.pixels.dim() == 4:
        W, E = W.sum(-1), E.sum(-1)
    positive = W > 0
    root = torch.where(positive, torch.where(positive, W, 1.0).sqrt(), 0.0)
    residual = E / torch.where(positive, root, 1.0)
    if kernel == "l2":  # the merged points' cost: the candidates' scatter about their means left out
        return root, residual, None, residual.square().sum((1, 2))
    cost = terms.value.flatten(1).sum(-1)
    gradient = problem.weight * weighted  # w^2 r per coordinate
    gx, gy = gradient.unbind(1)
    second = 2 * terms.second
    S = torch.stack([second * gx * gx, second * gx * gy, second * gy * gy], 1)  # (B, 3, M[, C])
    if problem.pixels.dim() == 4:
        S = S.sum(-1)
    rx, ry = torch.where(positive, root, 1.0).unbind(1)
    return root, residual, S / torch.stack([rx * rx, rx * ry, ry * ry], 1), cost


def retract(pose: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """Apply the left update ``p -> C(omega) p + v`` to ``pose`` ``[R | t]`` ``(B, 3, 4)``: ``[C R | C t + v]``.

    ``C`` is the Cayley map ``(I - W / 2)^-1 (I + W / 2) = I + (W + W^2 / 2) / (1 + |omega|^2 / 4)``,
    ``W = [omega]_x``: a rotation for every ``omega``, without a branch, and equal to
    ``Exp(omega)`` up to second order, so the gradient and Hessian of the module docstring are
    also those of ``f`` under this update.

    Args:
        pose: ``[R | t]`` ``(B, 3, 4)``.
        xi: tangent steps ``[omega, v]`` ``(B, 6)``.
    """
    omega = xi[:, :3]
    W = _skew(omega)
    scale = (1 + 0.25 * (omega * omega).sum(-1)).reciprocal().view(-1, 1, 1)
    dR = torch.addcmul(torch.eye(3, dtype=pose.dtype, device=pose.device), W + 0.5 * torch.bmm(W, W), scale)
    moved = torch.bmm(dR, pose)
    moved[:, :, 3] += xi[:, 3:]
    return moved


def point_distance(problem: PlanarProblem, pose: torch.Tensor) -> torch.Tensor:
    """Mean distance of the camera-frame points to the camera centre ``(B,)``: the scene scale."""
    return torch.bmm(pose, problem.points).square().sum(1).sqrt().mean(-1)


def step_size(xi: torch.Tensor, distance: torch.Tensor) -> torch.Tensor:
    """Scale-free size of tangent steps ``(B, 6)``: ``max(|omega|, |v| / distance)``, ``(B,)``.

    With ``distance`` from :func:`point_distance`, the size is invariant to scaling the scene.
    """
    norms = torch.linalg.vector_norm(xi.reshape(-1, 2, 3), dim=-1)  # |omega|, |v|
    return torch.maximum(norms[:, 0], norms[:, 1] / distance.clamp_min(torch.finfo(xi.dtype).tiny))

"""Batched weighted EPnP (Lepetit, Moreno-Noguer and Fua, IJCV 2009): the layer's initial pose.

Each correspondence gives two linear equations in the camera coordinates of four control
points; the equations are scaled by the correspondence's weights (``(B, M, 2)``, one per image
coordinate), so zero-weight points drop out. The control points are the weighted centroid
and the centroid displaced along the principal axes of the weighted 3D points. Planar point
sets (third principal axis below ``PLANAR_RATIO`` of the first) use three control points: the
fourth one is pinned out of the null space. The pose is the best, by weighted reprojection
cost, of the paper's three linearised null-space estimates, each refined by a few Gauss-Newton
steps on the control-point distances, and aligned to the 3D points by weighted Procrustes.

Everything runs in float64 with no Python loop over the batch; the result is a starting point
for Levenberg-Marquardt, not differentiated.
"""

from __future__ import annotations

import itertools

import torch

from .reprojection import weighted_cost

__all__ = ["weighted_epnp"]

PLANAR_RATIO = 1e-3
"""Point sets whose third principal standard deviation is below this fraction of the first are planar."""

_PAIRS = torch.tensor(list(itertools.combinations(range(4), 2)))  # (6, 2) control-point pairs
_GN_STEPS = 5


def _control_points(x3d: torch.Tensor, pw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Control points ``(B, 4, 3)``, barycentric coordinates ``(B, M, 4)`` and planar flags ``(B,)``.

    Args:
        x3d: object points ``(B, M, 3)``.
        pw: point weights ``(B, M)`` (non-negative, positive sum).
    """
    pw = pw / pw.sum(-1, keepdim=True)
    c0 = (pw[..., None] * x3d).sum(1)
    centred = x3d - c0[:, None]
    cov = (pw[..., None] * centred).transpose(1, 2) @ centred
    evals, evecs = torch.linalg.eigh(cov)  # ascending
    scale = evals.flip(-1).clamp_min(0).sqrt()  # (B, 3), descending
    axes = evecs.flip(-1)  # columns: principal axes, descending
    planar = scale[:, 2] <= PLANAR_RATIO * scale[:, 0]
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    alpha = (centred @ axes) / scale[:, None]  # (B, M, 3)
    alpha[..., 2] = torch.where(planar[:, None], torch.zeros_like(alpha[..., 2]), alpha[..., 2])
    alpha = torch.cat([1 - alpha.sum(-1, keepdim=True), alpha], dim=-1)
    controls = torch.cat([c0[:, None], c0[:, None] + (axes * scale[:, None]).transpose(1, 2)], dim=1)
    return controls, alpha, planar


def _null_space(alpha: torch.Tensor, xn: torch.Tensor, weight: torch.Tensor, planar: torch.Tensor) -> torch.Tensor:
    """The four right singular vectors of the weighted EPnP system, ``(B, 4, 4, 3)``.

    Index ``[b, k, j]`` is control point ``j`` of null vector ``k`` (smallest singular value first).
    Point ``m`` contributes the rows ``w_c alpha_m (x) [e_c - x_c e_z]`` (``c`` = image x, y), so
    the normal matrix is ``sum_m (alpha_m alpha_m^T) (x) C_m`` with the 3x3
    ``C_m = sum_c w_c^2 (e_c - x_c e_z)(e_c - x_c e_z)^T``, formed without the rows.
    """
    B = xn.shape[0]
    eye = torch.eye(3, dtype=xn.dtype, device=xn.device)
    a, b = weight.square().unbind(-1)
    x, y = xn.unbind(-1)
    zero = torch.zeros_like(a)
    ax, by = -a * x, -b * y
    C = torch.stack([a, zero, ax, zero, b, by, ax, by, a * x * x + b * y * y], -1)  # (B, M, 9)
    outer = alpha[..., :, None] * alpha[..., None, :]  # (B, M, 4, 4)
    mtm = (outer.flatten(2).transpose(1, 2) @ C).view(B, 4, 4, 3, 3).transpose(2, 3).reshape(B, 12, 12)
    pin = torch.where(planar, mtm.diagonal(dim1=1, dim2=2).sum(-1), torch.zeros_like(planar, dtype=mtm.dtype))
    mtm[:, 9:, 9:] += pin[:, None, None] * eye
    _, evecs = torch.linalg.eigh(mtm)
    return evecs[..., :4].transpose(1, 2).reshape(B, 4, 4, 3)


def _solve_ridge(L: torch.Tensor, rhs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked least squares ``min ||diag(mask) (L x - rhs)||`` with a tiny ridge, ``(B, k)``."""
    Lm = L * mask[..., None]
    normal = Lm.transpose(1, 2) @ Lm
    ridge = 1e-12 * normal.diagonal(dim1=1, dim2=2).sum(-1).clamp_min(1e-300)
    normal = normal + ridge[:, None, None] * torch.eye(L.shape[-1], dtype=L.dtype, device=L.device)
    x, _ = torch.linalg.solve_ex(normal, (Lm.transpose(1, 2) @ (rhs * mask)[..., None]))
    return x.squeeze(-1)


def _initial_betas(d: torch.Tensor, rho: torch.Tensor, mask: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """The paper's three linearised estimates of the null-space coefficients, ``(B, 3, 4)``.

    The pair constraints ``||sum_k beta_k dv_k||^2 = rho`` are linear in the products
    ``beta_kl``; each estimate keeps a subset of them, solves by least squares and reads the
    coefficients back: ``(b11, b12, b13, b14)``, ``(b11, b12, b22)`` and
    ``(b11, b12, b22, b13, b23)``.

    Args:
        d: dot products ``dv_k . dv_l`` of the null-vector differences over the control-point
            pairs ``(B, 6, 4, 4)``: pair ``p`` has squared length ``beta^T d_p beta``.
        rho: squared world distances of the pairs ``(B, 6)``.
        mask: pairs used ``(B, 6)`` (planar problems skip the fourth control point).
        free: ``(B, 4)`` 1 for the coefficients that may be non-zero (planar problems fix
            ``beta_4 = 0``: with three control points there are only three pair constraints).
    """

    def column(i: int, j: int) -> torch.Tensor:
        return (1 if i == j else 2) * d[..., i, j] * (free[:, None, i] * free[:, None, j])

    def solve(products: list[tuple[int, int]]) -> torch.Tensor:
        return _solve_ridge(torch.stack([column(i, j) for i, j in products], -1), rho, mask)

    x1 = solve([(0, 0), (0, 1), (0, 2), (0, 3)])
    x2 = solve([(0, 0), (0, 1), (1, 1)])
    x3 = solve([(0, 0), (0, 1), (1, 1), (0, 2), (1, 2)])
    zero = torch.zeros_like(rho[:, :1])
    return torch.stack(
        [
            _betas_from_products(x1, square=None, cross=(1, 2, 3)),
            torch.cat([_betas_from_products(x2, square=2, cross=()), zero, zero], -1),
            torch.cat([_betas_from_products(x3, square=2, cross=(3,)), zero], -1),
        ],
        dim=1,
    )


def _betas_from_products(x: torch.Tensor, square: int | None, cross: tuple[int, ...]) -> torch.Tensor:
    """Coefficients from solved products ``x`` (first entry ``b11``), ``(B, k)``.

    ``beta_1 = sqrt(b11)`` (after flipping the sign of ``x`` when ``b11 < 0``); ``beta_2`` is
    ``sign(b12) sqrt(b22)`` when ``square`` indexes ``b22``, and the entries ``cross`` give
    further ``beta_k = b1k / beta_1``.
    """
    x = x * torch.where(x[:, :1] < 0, -1.0, 1.0)
    beta1 = x[:, 0].clamp_min(0).sqrt()
    out = [beta1]
    if square is not None:
        mag = x[:, square].clamp_min(0).sqrt()
        out.append(torch.where(x[:, 1] < 0, -mag, mag))
    safe = torch.where(beta1 > 0, beta1, torch.ones_like(beta1))
    out.extend(x[:, c] / safe for c in cross)
    return torch.stack(out, -1)


def _refine_betas(
    beta: torch.Tensor, d: torch.Tensor, rho: torch.Tensor, mask: torch.Tensor, free: torch.Tensor
) -> torch.Tensor:
    """Gauss-Newton on the pair distances ``beta^T d_p beta = rho_p``, ``(B, C, 4)``; arguments as above."""
    eye = torch.eye(4, dtype=beta.dtype, device=beta.device)
    m = mask[:, None, :, None]  # (B, 1, 6, 1)
    for _ in range(_GN_STEPS):
        d_beta = (d[:, None] * beta[:, :, None, None, :]).sum(-1)  # (B, C, 6, 4)
        err = m[..., 0] * ((d_beta * beta[:, :, None, :]).sum(-1) - rho[:, None])  # (B, C, 6)
        jac = 2 * m * d_beta * free[:, None, None]  # (B, C, 6, 4)
        normal = (jac[..., :, None] * jac[..., None, :]).sum(-3)  # (B, C, 4, 4)
        damp = 1e-9 * normal.diagonal(dim1=-2, dim2=-1).sum(-1).clamp_min(1e-300)
        rhs = -(jac * err[..., None]).sum(-2)
        step, _ = torch.linalg.solve_ex(normal + damp[..., None, None] * eye, rhs)
        beta = beta + step
    return beta


def _procrustes(
    cam_controls: torch.Tensor, alpha: torch.Tensor, x3d: torch.Tensor, pw: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted rigid alignment of the object points to the camera points ``alpha @ cam_controls``.

    The camera points are linear in the control points, so the weighted means and the
    cross-covariance are formed from ``(B, 4, 3)`` moments, without the ``(B, C, M, 3)`` points.
    Control points whose centroid lies behind the camera are first mirrored through the
    camera centre (the sign of the null-space solution is arbitrary).

    Args:
        cam_controls: camera-frame control points per candidate ``(B, C, 4, 3)``.
        alpha: barycentric coordinates ``(B, M, 4)``.
        x3d: object points ``(B, M, 3)``.
        pw: point weights ``(B, M)`` summing to 1.

    Returns:
        ``R (B, C, 3, 3)`` and ``t (B, C, 3)`` with ``camera point ~ R X + t``.
    """
    mu_x = (pw[..., None] * x3d).sum(1)  # (B, 3)
    mean_alpha = (pw[..., None] * alpha).sum(1)  # (B, 4): barycentric coordinates of the centroid
    mu_cam = (mean_alpha[:, None, None, :] @ cam_controls).squeeze(-2)  # (B, C, 3)
    flip = torch.where(mu_cam[..., 2:] < 0, -1.0, 1.0)
    cam_controls, mu_cam = cam_controls * flip[..., None], mu_cam * flip
    moment = (pw[..., None] * alpha).transpose(1, 2) @ (x3d - mu_x[:, None])  # (B, 4, 3)
    cov = cam_controls.transpose(-1, -2) @ moment[:, None]  # (B, C, 3, 3)
    U, _, Vh = torch.linalg.svd(cov)
    det = torch.det(U @ Vh)
    D = torch.ones_like(cov[..., 0])
    D[..., 2] = torch.where(det < 0, -1.0, 1.0)
    R = (U * D[..., None, :]) @ Vh
    return R, mu_cam - (R @ mu_x[:, None, :, None]).squeeze(-1)


def weighted_epnp(
    x3d: torch.Tensor, x2d: torch.Tensor, weight: torch.Tensor, K: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted EPnP pose for every problem of a batch.

    Args:
        x3d: object points ``(B, M, 3)``.
        x2d: pixels ``(B, M, 2)``.
        weight: per-coordinate weights ``(B, M, 2)``; at least 4 points per problem must have a
            positive weight and the weighted 3D points must not be collinear.
        K: intrinsics ``(B, 3, 3)``.

    Returns:
        ``R (B, 3, 3)`` and ``t (B, 3)`` in the dtype of ``x3d``; entries of ill-posed problems
        may be non-finite (the caller checks).
    """
    dtype = x3d.dtype
    x3d, x2d, weight, K = (v.to(torch.float64) for v in (x3d, x2d, weight, K))
    K_inv, _ = torch.linalg.inv_ex(K)
    rays = torch.cat([x2d, torch.ones_like(x2d[..., :1])], -1) @ K_inv.transpose(1, 2)
    xn = rays[..., :2] / rays[..., 2:]
    pw = weight.square().mean(-1)
    pw = pw / pw.sum(-1, keepdim=True).clamp_min(1e-300)

    controls, alpha, planar = _control_points(x3d, pw)
    null = _null_space(alpha, xn, weight / weight.abs().amax((1, 2), keepdim=True).clamp_min(1e-300), planar)
    i, j = _PAIRS.to(x3d.device).unbind(-1)
    dv = null[:, :, i] - null[:, :, j]  # (B, 4, 6, 3)
    d = (dv.transpose(1, 2)[:, :, :, None] * dv.transpose(1, 2)[:, :, None]).sum(-1)  # (B, 6, 4, 4)
    rho = (controls[:, i] - controls[:, j]).square().sum(-1)  # (B, 6)
    mask = torch.where(planar[:, None], (j < 3).to(dtype=x3d.dtype), torch.ones_like(rho))
    free = torch.ones_like(rho[:, :4])
    free[:, 3] = torch.where(planar, 0.0, 1.0)
    betas = _refine_betas(_initial_betas(d, rho, mask, free), d, rho, mask, free)  # (B, 3, 4)

    cam_controls = torch.einsum("bck,bkji->bcji", betas, null)  # (B, 3, 4, 3)
    R, t = _procrustes(cam_controls, alpha, x3d, pw)
    C = R.shape[1]

    def expand(v: torch.Tensor) -> torch.Tensor:
        return v[:, None].expand((-1, C) + v.shape[1:]).flatten(0, 1)

    cost = weighted_cost(
        expand(x3d), expand(x2d), expand(weight), expand(K), R.flatten(0, 1), t.flatten(0, 1), min_depth=0.0
    ).view(-1, C)
    cost = torch.where(torch.isfinite(cost), cost, torch.full_like(cost, float("inf")))
    best = cost.argmin(-1)
    rows = torch.arange(best.shape[0], device=best.device)
    return R[rows, best].to(dtype), t[rows, best].to(dtype)

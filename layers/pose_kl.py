"""Pose-distribution losses: the weighted PnP's cost read as the negative log-density of the pose.

The cost ``c(y)`` of :func:`~.pnp.weighted_pnp` (least squares or a robust kernel, weights as the
inverse standard deviations of the pixels) defines a distribution over poses ``y``,

    p(y) = exp(-f(y)) / Z,     f = c / 2,     Z = integral exp(-f(y)) dy,

whose mode is the solved pose; a ``concentration`` ``s > 0`` per problem sharpens or widens
it, ``p_s(y) = exp(-s f(y)) / Z_s``, without moving its mode (for least squares this is the
weights scaled by ``sqrt(s)``). Trained on ``-log p(y_gt) = f(y_gt) + log Z`` (the KL divergence
from a target concentrated at the true pose ``y_gt`` to ``p``, up to the target's entropy, as in
EPro-PnP, Chen et al., CVPR 2022), the weights learn both where the pose is and how sure it is:
``f(y_gt)`` pulls the cost down at the truth, the log-partition ``log Z`` pushes it up
everywhere else, so the weights can neither collapse nor grow without bound. The density is
taken in the tangent ``xi = [omega, v]`` at the mode (the left update of :mod:`.reprojection`).

Two estimates of ``log Z`` (:func:`pose_kl_loss`):

- ``"mc"``: importance sampling (:func:`importance_log_partition`) from a Gaussian proposal
  around the mode, its covariance the inverse Gauss-Newton matrix widened by ``spread``
  (:func:`gaussian_proposal`); ``log Z = logsumexp_k(-f(y_k) - log q(xi_k)) - log S``. Its
  gradient is the self-normalised estimate of ``-E_p[df/dtheta]``; the samples are constants.
- ``"laplace"``: the Gaussian integral at the mode with the Gauss-Newton matrix ``A`` for the
  Hessian (:func:`laplace_log_partition`), ``log Z = -f(y*) + 3 log 2 pi - log det A / 2``,
  differentiated through the solved pose (its implicit gradient) and through ``A``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from .pnp import _check_inputs, _check_tensor, _robust_threshold
from .reprojection import planar, pose_matrix, quadratic_model, retract, weighted_cost
from .robust import RobustKernel
from .types import PnPProblem

__all__ = [
    "PoseKL",
    "pose_kl_loss",
    "pose_energy",
    "gaussian_proposal",
    "importance_log_partition",
    "laplace_log_partition",
    "KL_METHODS",
]

KL_METHODS = ("mc", "laplace")
"""The estimates of the log-partition :func:`pose_kl_loss` takes."""


class PoseKL(NamedTuple):
    """:func:`pose_kl_loss` per problem.

    Attributes:
        loss: ``f(y_gt) + log Z`` ``(B,)``; 0 where not ``valid``.
        target_energy: ``f(y_gt)`` ``(B,)``.
        log_partition: the estimate of ``log Z`` ``(B,)``.
        valid: ``(B,)`` bool: the Gauss-Newton matrix at the mode is positive definite and the
            energies at the truth, the mode and some sample are finite (no weighted point behind
            the camera); elsewhere the loss, its terms and their gradients are 0.
    """

    loss: torch.Tensor
    target_energy: torch.Tensor
    log_partition: torch.Tensor
    valid: torch.Tensor


def _flat_problem(x3d: torch.Tensor, x2d: torch.Tensor, weight: torch.Tensor, K: torch.Tensor) -> PnPProblem:
    """The problem with candidate pixels ``(B, M, C, 2)`` written as ``M C`` plain points (the same objective)."""
    if x2d.dim() == 3:
        return PnPProblem(x3d, x2d, weight, K)
    B, M, C = x2d.shape[:3]
    points = x3d[:, :, None].expand(B, M, C, 3).reshape(B, M * C, 3)
    return PnPProblem(points, x2d.reshape(B, M * C, 2), weight.reshape(B, M * C, 2), K)


def _scaled(problem: PnPProblem, robust: RobustKernel | None) -> tuple[PnPProblem, torch.Tensor]:
    """``problem`` with its weights divided by the kernel's threshold ``delta`` ``(B,)`` (1 for least squares)."""
    if robust is None:
        return problem, torch.ones_like(problem.weight[:, 0, 0])
    delta = _robust_threshold(problem, robust)
    return problem._replace(weight=problem.weight / delta[:, None, None]), delta


def _finite_or(value: torch.Tensor, fill: float) -> torch.Tensor:
    """``value`` with its non-finite entries replaced by ``fill`` (their gradient 0)."""
    return torch.where(torch.isfinite(value), value, fill)


def pose_energy(
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    weight: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    *,
    robust: RobustKernel | None = None,
) -> torch.Tensor:
    """``f = cost / 2`` of :func:`~.pnp.weighted_pnp`'s objective at given poses, differentiable in everything.

    Args:
        x3d, x2d, weight, K: as :func:`~.pnp.weighted_pnp` takes them (candidate pixels included).
        R: rotations ``(B, 3, 3)``, or ``(B, S, 3, 3)`` for ``S`` poses per problem.
        t: translations ``(B, 3)`` or ``(B, S, 3)``.
        robust: the kernel, as the solve's.

    Returns:
        ``(B,)`` or ``(B, S)``; ``+inf`` where a weighted point is not in front of the camera.
    """
    x3d, x2d, weight, K, _, _ = _check_inputs(x3d, x2d, weight, K, None, None)
    problem, delta = _scaled(_flat_problem(x3d, x2d, weight, K), robust)
    kernel = "l2" if robust is None else robust.kind
    cost = weighted_cost(planar(problem), pose_matrix(R, t), kernel)
    scale = delta.square() / 2
    return cost * (scale[:, None] if cost.dim() == 2 else scale)


def gaussian_proposal(
    precision: torch.Tensor, samples: int, spread: float = 1.0, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Samples of ``N(0, spread^2 precision^-1)`` and their log-densities, without gradient.

    Args:
        precision: ``(B, d, d)`` symmetric positive definite.
        samples: ``S`` per problem.
        spread: the proposal's standard deviations over those of ``precision^-1``.
        generator: for the standard normal draws (drawn on the CPU in float64, then moved).

    Returns:
        ``xi (B, S, d)`` and ``log q(xi) (B, S)``.
    """
    with torch.no_grad():
        B, d = precision.shape[:2]
        L = torch.linalg.cholesky(precision.double())  # precision = L L^T, covariance = L^-T L^-1
        z = torch.randn(B, samples, d, generator=generator, dtype=torch.float64).to(precision.device)
        xi = spread * torch.linalg.solve_triangular(L.transpose(1, 2), z.transpose(1, 2), upper=True).transpose(1, 2)
        log_det = 2 * d * math.log(spread) - 2 * L.diagonal(dim1=1, dim2=2).log().sum(-1)  # log det covariance
        log_q = -0.5 * z.square().sum(-1) - 0.5 * (d * math.log(2 * math.pi) + log_det)[:, None]
    return xi.to(precision.dtype), log_q.to(precision.dtype)


def importance_log_partition(energy: torch.Tensor, log_proposal: torch.Tensor) -> torch.Tensor:
    """``log Z`` of ``exp(-energy)`` by importance sampling: ``logsumexp(-E - log q) - log S`` ``(B,)``.

    Args:
        energy: ``E`` at ``S`` samples per problem ``(B, S)`` (``+inf`` allowed: weight 0).
        log_proposal: the proposal's log-density at the samples ``(B, S)``.
    """
    return torch.logsumexp(-energy - log_proposal, dim=-1) - math.log(energy.shape[-1])


def laplace_log_partition(mode_energy: torch.Tensor, hessian: torch.Tensor) -> torch.Tensor:
    """``log Z`` of ``exp(-E)`` by Laplace's method: ``-E* + d/2 log 2 pi - log det H / 2`` ``(B,)``.

    Exact when ``E`` is quadratic with Hessian ``H`` ``(B, d, d)`` (positive definite) and minimum
    ``E*`` ``(B,)``.
    """
    d = hessian.shape[-1]
    return -mode_energy + 0.5 * d * math.log(2 * math.pi) - 0.5 * torch.logdet(hessian)


def pose_kl_loss(
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    weight: torch.Tensor,
    K: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    *,
    robust: RobustKernel | None = None,
    method: str = "mc",
    samples: int = 64,
    spread: float = 1.5,
    covariance: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    concentration: torch.Tensor | None = None,
) -> PoseKL:
    """``-log p(y_gt) = f(y_gt) + log Z`` of the pose distribution the weighted PnP's cost defines.

    Args:
        x3d, x2d, weight, K: the problems, as :func:`~.pnp.weighted_pnp` takes them.
        R_gt, t_gt: true poses ``(B, 3, 3)``, ``(B, 3)``.
        R, t: the mode, the solved poses ``(B, 3, 3)``, ``(B, 3)`` (for ``"laplace"``, pass the
            layer's output to differentiate through it).
        robust: the kernel the problems were solved with.
        method: ``"mc"`` or ``"laplace"`` (module docstring).
        samples: importance samples per problem (``"mc"``).
        spread: the Gaussian proposal's widening over the Laplace covariance (``"mc"``).
        covariance: ``(B, 6, 6)`` the proposal's covariance in place of ``spread^2 A^-1`` (``"mc"``;
            constant, e.g. to hold the estimator fixed under finite differences).
        generator: seeds the proposal's draws (``"mc"``).
        concentration: ``(B,)`` positive ``s``, the energy ``s f`` in place of ``f`` (module
            docstring; differentiable), ``None`` for 1.

    Returns:
        :class:`PoseKL`, its energies those of ``s f``.

    Raises:
        ValueError: an unknown method, a bad sample count or spread, or wrong shapes.
    """
    if method not in KL_METHODS:
        raise ValueError(f"method must be one of {KL_METHODS}, got {method!r}")
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise ValueError(f"samples must be a positive int, got {samples!r}")
    if not (isinstance(spread, (int, float)) and math.isfinite(spread) and spread > 0):
        raise ValueError(f"spread must be a positive number, got {spread!r}")
    x3d, x2d, weight, K, R, t = _check_inputs(x3d, x2d, weight, K, R, t)
    R_gt = _check_tensor("R_gt", R_gt, tuple(R.shape), x3d)
    t_gt = _check_tensor("t_gt", t_gt, tuple(t.shape), x3d)
    kernel = "l2" if robust is None else robust.kind
    problem, delta = _scaled(_flat_problem(x3d, x2d, weight, K), robust)
    half = delta.square() / 2  # f = half * (the cost of the threshold-scaled problem)
    if concentration is not None:
        concentration = _check_tensor("concentration", concentration, (x3d.shape[0],), x3d)
        if not bool((concentration.detach() > 0).all()) or not bool(torch.isfinite(concentration.detach()).all()):
            raise ValueError("concentration must be finite and positive")
        half = half * concentration
    planar_problem = planar(problem)
    target = weighted_cost(planar_problem, pose_matrix(R_gt, t_gt), kernel)
    model = quadratic_model(planar_problem, pose_matrix(R, t), kernel)
    A = model.gauss_newton * (2 * half)[:, None, None]  # Gauss-Newton matrix of f
    with torch.no_grad():
        eye = torch.eye(6, dtype=A.dtype, device=A.device)
        valid = (torch.linalg.cholesky_ex(A.detach())[1] == 0) & torch.isfinite(target) & torch.isfinite(model.cost)
    A = torch.where(valid[:, None, None], A, eye)
    target = _finite_or(target, 0.0) * half  # infinities kept off every product that carries a gradient
    if method == "laplace":
        log_partition = laplace_log_partition(_finite_or(model.cost, 0.0) * half, A)
    else:
        precision = A.detach() / spread**2 if covariance is None else torch.linalg.inv(covariance.detach())
        xi, log_q = gaussian_proposal(precision, samples, 1.0, generator)
        B = xi.shape[0]
        centre = pose_matrix(R, t).detach()[:, None].expand(B, samples, 3, 4).reshape(-1, 3, 4)
        poses = retract(centre, xi.reshape(-1, 6)).view(B, samples, 3, 4)
        cost = weighted_cost(planar_problem, poses, kernel)
        seen = torch.isfinite(cost.detach())
        valid = valid & seen.any(-1)
        energy = torch.where(seen, _finite_or(cost, 0.0) * half[:, None], float("inf"))
        log_partition = importance_log_partition(torch.where(valid[:, None], energy, 0.0), log_q)
    target = torch.where(valid, target, 0.0)
    loss = torch.where(valid, target + log_partition, 0.0)
    return PoseKL(loss, target, torch.where(valid, log_partition, 0.0), valid)

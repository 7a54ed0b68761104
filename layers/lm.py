"""Batched Levenberg-Marquardt for the weighted reprojection objective.

The quadratic model is the exact Hessian whenever its damped version is positive definite,
and the Gauss-Newton matrix otherwise: far from the optimum the iteration is classic
Levenberg-Marquardt, near it Newton's method, so it converges quadratically also on problems
with large residuals (where Gauss-Newton is only linear).

Every problem of the batch has its own damping (Nielsen's gain-ratio update) and its own
stopping flag; the loop runs until all problems have stopped or ``max_iters`` is reached.
Each iteration gathers the still-active problems, steps them all at once and writes them back
(no Python loop over the batch). A step is accepted when
it lowers the cost and keeps every weighted point in front of the camera. A problem has
converged when its step, scaled back to an undamped one (``size * (1 + damping)``, see
:func:`e2e_segpose.layers.reprojection.step_size`), is at most ``tol``, or when a step is
rejected although its predicted decrease is below the rounding error of the cost (the
optimum is then reached to working precision).

Run under ``torch.no_grad()`` for the implicit backward, with gradients enabled to unroll: the
accept/reject decisions and the damping are then constants and the steps are differentiated.
:func:`solve_native`, the layer's ``"native"`` backend, does either by ``backward``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .reprojection import (
    exact_hessian,
    gauss_newton_system,
    linearise,
    point_distance,
    retract,
    step_size,
    weighted_cost,
)
from .types import PnPProblem, Solution, SolverOptions

__all__ = ["LMResult", "levenberg_marquardt", "spd_solve", "solve_native"]

_DAMPING_INIT = 1e-9
_DAMPING_MIN = 1e-10
_DAMPING_MAX = 1e12
_ROUNDING = 100.0
"""A decrease below ``_ROUNDING * eps * cost`` cannot be told from rounding error."""


class LMResult(NamedTuple):
    """Final iterate of :func:`levenberg_marquardt`.

    Attributes:
        R: rotations ``(B, 3, 3)``.
        t: translations ``(B, 3)``.
        converged: ``(B,)`` bool, the stopping criterion was met.
    """

    R: torch.Tensor
    t: torch.Tensor
    converged: torch.Tensor


def spd_solve(A: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve ``A x = b`` for symmetric positive definite ``A`` ``(B, n, n)``, ``b`` ``(B, n)``.

    Returns ``x`` ``(B, n)`` and ``ok`` ``(B,)``. Where ``A`` is not (numerically) positive
    definite, it is replaced by the identity first, so ``x`` and its gradients stay finite
    (those entries of ``x`` are meaningless; check ``ok``).
    """
    with torch.no_grad():
        _, info = torch.linalg.cholesky_ex(A)
        ok = (info == 0) & torch.isfinite(A).all(dim=(-1, -2))
    eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    L, _ = torch.linalg.cholesky_ex(torch.where(ok[:, None, None], A, eye))
    return torch.cholesky_solve(b[..., None], L).squeeze(-1), ok


def _model_matrix(A: torch.Tensor, H: torch.Tensor, damping: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The quadratic model's matrix and its damped version ``(n, 6, 6)`` each.

    The model uses the exact Hessian ``H`` where ``H + damping * D`` is positive definite
    (Newton steps, quadratic convergence near the optimum), else the Gauss-Newton matrix ``A``;
    ``D`` is Marquardt's scaling ``diag(A)``, floored for safety.
    """
    diag = A.diagonal(dim1=-2, dim2=-1)
    D = torch.diag_embed(damping[:, None] * torch.maximum(diag, 1e-12 * diag.amax(-1, keepdim=True)))
    with torch.no_grad():
        newton = torch.linalg.cholesky_ex(H + D)[1] == 0
    model = torch.where(newton[:, None, None], H, A)
    return model, model + D


def levenberg_marquardt(
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    weight: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    active: torch.Tensor,
    max_iters: int,
    tol: float,
) -> LMResult:
    """Minimise ``sum w^2 ||proj(K, R X + t) - x2d||^2`` per problem from ``(R, t)``.

    Each iteration works on the still-active problems only (gathered with ``index_select``
    and written back with ``index_copy``, both differentiable), so the problems that converge
    early cost nothing afterwards.

    Args:
        x3d: object points ``(B, M, 3)``.
        x2d: pixels ``(B, M, 2)``.
        weight: per-coordinate weights ``(B, M, 2)``.
        K: intrinsics ``(B, 3, 3)``.
        R: initial rotations ``(B, 3, 3)``.
        t: initial translations ``(B, 3)``.
        active: ``(B,)`` bool, problems to solve (the others are returned unchanged).
        max_iters: iteration cap.
        tol: step tolerance (scale-free, see the module docstring).
    """
    with torch.no_grad():
        cost = weighted_cost(x3d, x2d, weight, K, R, t, min_depth=0.0)
        distance = point_distance(x3d, R, t)
        active = active & torch.isfinite(cost)
        converged = torch.zeros_like(active)
        damping = torch.full_like(cost, _DAMPING_INIT)
        grow = torch.full_like(cost, 2.0)
    for _ in range(max_iters):
        idx = active.nonzero().squeeze(1)
        if idx.numel() == 0:
            break
        problem = [v.index_select(0, idx) for v in (x3d, x2d, weight, K)]
        R_a, t_a = R.index_select(0, idx), t.index_select(0, idx)
        state = _iterate(problem, R_a, t_a, *(v.index_select(0, idx) for v in (cost, damping, grow, distance)), tol)
        R = R.index_copy(0, idx, state.R)
        t = t.index_copy(0, idx, state.t)
        with torch.no_grad():
            cost = cost.index_copy(0, idx, state.cost)
            damping = damping.index_copy(0, idx, state.damping)
            grow = grow.index_copy(0, idx, state.grow)
            converged = converged.index_copy(0, idx, state.converged)
            active = active.index_copy(0, idx, state.active)
    return LMResult(R, t, converged)


def solve_native(
    problem: PnPProblem, R: torch.Tensor, t: torch.Tensor, active: torch.Tensor, options: SolverOptions
) -> Solution:
    """The ``"native"`` backend (a :data:`~.types.Solver`): :func:`levenberg_marquardt` from ``(R, t)``.

    With ``options.backward == "unroll"`` (and gradients enabled) the iterations are
    differentiated; with ``"implicit"`` they run without gradient on the detached problem and
    the layer attaches the implicit gradient.
    """
    unroll = options.backward == "unroll"
    problem = problem if unroll else problem.detach()
    with torch.set_grad_enabled(unroll and torch.is_grad_enabled()):
        lm = levenberg_marquardt(*problem, R, t, active, options.max_iters, options.tol)
    return Solution(lm.R, lm.t, lm.converged, differentiable=unroll)


class _Step(NamedTuple):
    """One iteration's outcome for the active problems (all ``(n, ...)``)."""

    R: torch.Tensor
    t: torch.Tensor
    cost: torch.Tensor
    damping: torch.Tensor
    grow: torch.Tensor
    converged: torch.Tensor
    active: torch.Tensor


def _iterate(
    problem: list[torch.Tensor],
    R: torch.Tensor,
    t: torch.Tensor,
    cost: torch.Tensor,
    damping: torch.Tensor,
    grow: torch.Tensor,
    distance: torch.Tensor,
    tol: float,
) -> _Step:
    """One damped Newton (or Gauss-Newton) step with Nielsen's damping update, for active problems."""
    lin = linearise(*problem, R, t)
    A, g = gauss_newton_system(lin)
    model, damped = _model_matrix(A, exact_hessian(lin, A), damping)
    step, ok = spd_solve(damped, -g)
    R_try, t_try = retract(R, t, step)
    with torch.no_grad():
        cost_try = weighted_cost(*problem, R_try, t_try, min_depth=0.0)
        accept = ok & (cost_try < cost)
        predicted = (step[:, None] @ (2 * damped - model) @ step[..., None]).view(-1)
        stalled = ~accept & (predicted <= _ROUNDING * torch.finfo(cost.dtype).eps * cost)
        converged = ok & ((step_size(step, distance) * (1 + damping) <= tol) | stalled)
        gain = (cost - cost_try) / predicted.clamp_min(torch.finfo(cost.dtype).tiny)
        shrink = torch.clamp(1 - (2 * gain - 1) ** 3, min=1 / 3)
        new_damping = torch.where(accept, (damping * shrink).clamp_min(_DAMPING_MIN), damping * grow)
        new_grow = torch.where(accept, torch.full_like(grow, 2.0), grow * 2)
        new_cost = torch.where(accept, cost_try, cost)
    return _Step(
        torch.where(accept[:, None, None], R_try, R),
        torch.where(accept[:, None], t_try, t),
        new_cost,
        new_damping,
        new_grow,
        converged,
        ~converged & (new_damping <= _DAMPING_MAX),
    )

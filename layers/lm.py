"""Batched Levenberg-Marquardt for the weighted reprojection objective.

The quadratic model is the exact Hessian whenever its damped version is positive definite,
and the Gauss-Newton matrix otherwise: far from the optimum the iteration is classic
Levenberg-Marquardt, near it Newton's method, so it converges quadratically also on problems
with large residuals (where Gauss-Newton is only linear).

Every problem of the batch has its own damping (Nielsen's gain-ratio update) and its own
stopping flag. A step is accepted when it lowers the cost and keeps every weighted point in
front of the camera. A problem has converged, and takes no further step, when its step,
scaled back to an undamped one (``size * (1 + damping)``, see
:func:`e2e_segpose.layers.reprojection.step_size`), is at most ``tol``, or when the decrease the
step predicts is below the rounding error of the cost (the optimum is then reached to working
precision: the cost could not tell the step from rounding).

The loop: each iteration evaluates the :class:`~.types.QuadraticModel` once, at the trial pose
(accepted, it is the next iteration's model, so the trial cost and the new derivatives take
one pass over the points), and updates the problems of its working set together, with
``torch.where`` (no Python loop over the batch). Only every ``check_every``
iterations does the host read how many problems are still active (every iteration on the
CPU, where the read is free; every :data:`CHECK_EVERY` on an accelerator, where it waits for
the device); it then stops, or drops the stopped problems from the working set, so that
problems converging early cost nothing afterwards.

Run under ``torch.no_grad()`` for the implicit backward, with gradients enabled to unroll: the
accept/reject decisions and the damping are then constants and the steps are differentiated.
:func:`solve_native`, the layer's ``"native"`` backend, does either by ``backward``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .reprojection import PlanarProblem, planar, point_distance, pose_matrix, quadratic_model, retract, step_size
from .types import PnPProblem, QuadraticModel, Solution, SolverOptions

__all__ = ["LMResult", "levenberg_marquardt", "solve_native", "CHECK_EVERY"]

CHECK_EVERY = 4
"""Iterations between two reads of the active count on an accelerator."""
_DAMPING_INIT = 1e-9
_DAMPING_MIN = 1e-10
_DAMPING_MAX = 1e12
_ROUNDING = 100.0
"""A decrease below ``_ROUNDING * eps * cost`` cannot be told from rounding error."""


class LMResult(NamedTuple):
    """Final iterate of :func:`levenberg_marquardt`.

    Attributes:
        pose: ``[R | t]`` ``(B, 3, 4)``.
        converged: ``(B,)`` bool, the stopping criterion was met.
        model: the :class:`~.types.QuadraticModel` at ``pose``.
    """

    pose: torch.Tensor
    converged: torch.Tensor
    model: QuadraticModel


class _State(NamedTuple):
    """The iterate of every problem of the working set (all batch-first)."""

    pose: torch.Tensor
    cost: torch.Tensor
    gradient: torch.Tensor
    gauss_newton: torch.Tensor
    hessian: torch.Tensor
    damping: torch.Tensor
    grow: torch.Tensor
    active: torch.Tensor
    converged: torch.Tensor

    def select(self, rows: torch.Tensor) -> _State:
        """The problems ``rows`` ``(n,)`` (indices)."""
        return _State(*(v.index_select(0, rows) for v in self))

    def written(self, rows: torch.Tensor | None, part: _State) -> _State:
        """``self`` with the problems ``rows`` replaced by ``part`` (all of them when ``rows`` is None)."""
        return part if rows is None else _State(*(v.index_copy(0, rows, p) for v, p in zip(self, part)))


def levenberg_marquardt(
    problem: PlanarProblem,
    pose: torch.Tensor,
    active: torch.Tensor,
    max_iters: int,
    tol: float,
    check_every: int | None = None,
    kernel: str = "l2",
) -> LMResult:
    """Minimise ``sum w^2 ||proj(K, R X + t) - x2d||^2`` (or its robust ``kernel``) per problem from ``pose``.

    Args:
        problem: the problems, ``B`` of them (:func:`~.reprojection.planar`).
        pose: initial ``[R | t]`` ``(B, 3, 4)``.
        active: ``(B,)`` bool, problems to solve (the others are returned unchanged).
        max_iters: iteration cap.
        tol: step tolerance (scale-free, see the module docstring).
        check_every: iterations between two reads of the active problems by the host; ``None``
            for 1 on the CPU and :data:`CHECK_EVERY` elsewhere. It changes no result.
        kernel: a name in :data:`.robust.KERNELS`, at unit threshold.
    """
    model = quadratic_model(problem, pose, kernel)
    with torch.no_grad():
        distance = point_distance(problem, pose)
        active = active & torch.isfinite(model.cost)
        damping = torch.full_like(model.cost, _DAMPING_INIT)
    state = _State(pose, *model, damping, torch.full_like(damping, 2.0), active, torch.zeros_like(active))
    if check_every is None:
        check_every = 1 if pose.device.type == "cpu" else CHECK_EVERY
    result, rows = state, None  # rows: the batch indices of the working set (None: all)
    for iteration in range(max_iters):
        check = iteration % check_every == 0
        if check:
            left = int(state.active.sum())
            if left == 0:
                break
            if left < len(state.active):
                result = result.written(rows, state)
                keep = state.active.nonzero().squeeze(1)
                rows = keep if rows is None else rows.index_select(0, keep)
                state = state.select(keep)
                problem = PlanarProblem(*(v.index_select(0, keep) for v in problem))
                distance = distance.index_select(0, keep)
        state = _iterate(problem, state, distance, tol, check, kernel)
    result = result.written(rows, state)
    return LMResult(result.pose, result.converged, QuadraticModel(*result[1:5]))


def solve_native(
    problem: PnPProblem, R: torch.Tensor, t: torch.Tensor, active: torch.Tensor, options: SolverOptions
) -> Solution:
    """The ``"native"`` backend (a :data:`~.types.Solver`): :func:`levenberg_marquardt` from ``(R, t)``.

    With ``options.backward == "unroll"`` (and gradients enabled) the iterations are
    differentiated; with ``"implicit"`` they run without gradient on the detached problem and
    the layer attaches the implicit gradient. The solution carries the final quadratic model.
    """
    unroll = options.backward == "unroll"
    problem = problem if unroll else problem.detach()
    with torch.set_grad_enabled(unroll and torch.is_grad_enabled()):
        lm = levenberg_marquardt(
            planar(problem), pose_matrix(R, t), active, options.max_iters, options.tol, kernel=options.kernel
        )
    return Solution(lm.pose[..., :3], lm.pose[..., 3], lm.converged, differentiable=unroll, model=lm.model)


def _damped_factor(
    hessian: torch.Tensor, gauss_newton: torch.Tensor, damping: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cholesky factor of the damped model matrix ``(n, 6, 6)``, the damping diagonal ``(n, 6)``, and ``ok`` ``(n,)``.

    The model is the exact Hessian ``H`` where ``H + D`` is positive definite (Newton steps,
    quadratic convergence near the optimum), else the Gauss-Newton matrix ``A``; ``D`` is
    Marquardt's scaling ``diag(A)``, floored for safety, times the damping. Both are factored in
    one batched call. Where neither is positive definite (``ok`` false) the factor is
    meaningless; when gradients are enabled (unrolled iterations) the chosen matrix, or the
    identity there, is factored again so that the step's gradient stays finite.
    """
    diag = gauss_newton.diagonal(dim1=-2, dim2=-1)
    scale = damping[:, None] * torch.maximum(diag, 1e-12 * diag.amax(-1, keepdim=True))
    damped = torch.stack([hessian, gauss_newton]) + torch.diag_embed(scale)  # (2, n, 6, 6)
    L, info = torch.linalg.cholesky_ex(damped.detach())
    factored = info == 0
    newton = factored[0]
    ok = newton | factored[1]
    if not torch.is_grad_enabled():
        return torch.where(newton.view(-1, 1, 1), L[0], L[1]), scale, ok
    eye = torch.eye(6, dtype=L.dtype, device=L.device)
    chosen = torch.where(newton.view(-1, 1, 1), damped[0], torch.where(ok.view(-1, 1, 1), damped[1], eye))
    return torch.linalg.cholesky_ex(chosen)[0], scale, ok


def _iterate(
    problem: PlanarProblem, s: _State, distance: torch.Tensor, tol: float, check: bool, kernel: str
) -> _State:
    """One damped Newton (or Gauss-Newton) step with Nielsen's damping update, for the active problems of ``s``.

    A problem whose step is below ``tol``, or predicts a decrease below the rounding error of
    the cost, has converged and is not moved. When ``check`` (the host may read the device)
    and that holds for every active problem, the trial pose is not evaluated at all.
    """
    L, scale, ok = _damped_factor(s.hessian, s.gauss_newton, s.damping)
    step = torch.cholesky_solve(s.gradient[..., None], L).squeeze(-1).neg()
    eps, tiny = torch.finfo(s.cost.dtype).eps, torch.finfo(s.cost.dtype).tiny
    with torch.no_grad():
        # decrease of the quadratic model: with (model + D) step = -g, it is step.(D step - g)
        predicted = (step * (scale * step - s.gradient)).sum(-1)
        small = (step_size(step, distance) * (1 + s.damping) <= tol) | (predicted <= _ROUNDING * eps * s.cost)
        stop = s.active & ok & small
        moving = s.active & ~stop
    if check and not bool(moving.any()):
        return s._replace(active=moving, converged=s.converged | stop)
    pose = retract(s.pose, step)
    trial = quadratic_model(problem, pose, kernel)
    with torch.no_grad():
        accept = moving & ok & (trial.cost < s.cost)
        gain = (s.cost - trial.cost) / predicted.clamp_min(tiny)
        shrink = (1 - (2 * gain - 1) ** 3).clamp_min(1 / 3)
        damping = torch.where(accept, (s.damping * shrink).clamp_min(_DAMPING_MIN), s.damping * s.grow)
        grow = torch.where(accept, 2.0, s.grow * 2)
    masks = {1: accept, 2: accept[:, None], 3: accept[:, None, None]}
    moved = [torch.where(masks[v.dim()], v, old) for v, old in zip((pose, *trial), s)]
    return _State(*moved, damping, grow, moving & (damping <= _DAMPING_MAX), s.converged | stop)

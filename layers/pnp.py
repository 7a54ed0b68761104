"""Differentiable weighted PnP: ``weighted_pnp`` and the ``WeightedPnP`` module.

See ``docs/pnp.md`` for the objective, the implicit gradient and the degenerate cases. In short:
the forward pass runs batched Levenberg-Marquardt (:mod:`.lm`) from a weighted EPnP start
(:mod:`.epnp`) or from a given pose; the backward pass differentiates the optimum by the
implicit function theorem with the exact Hessian (:mod:`.reprojection`), or unrolls the
iterations. The solvers are the :data:`BACKENDS` table's entries, all of the
:data:`~.types.Solver` signature: ``"native"`` (:func:`.lm.solve_native`) and ``"theseus"``
(:func:`.theseus_backend.solve_theseus`, an independent reference). A robust kernel
(:class:`.robust.RobustKernel`, native backend) replaces the squared residuals; its threshold
is folded into the weights (:mod:`.robust`), so the solvers see a unit threshold.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import torch
from torch import nn

from .epnp import weighted_epnp
from .lm import solve_native
from .reprojection import planar, point_distance, pose_matrix, quadratic_model, retract, step_size, weighted_cost
from .robust import RobustKernel, adaptive_threshold
from .theseus_backend import solve_theseus
from .types import PnPProblem, PnPResult, Solution, Solver, SolverOptions

__all__ = ["weighted_pnp", "WeightedPnP", "BACKENDS", "BACKWARD_MODES", "default_tol"]

BACKENDS: dict[str, Solver] = {"native": solve_native, "theseus": solve_theseus}
"""The solvers by the name that ``backend`` takes."""
BACKWARD_MODES = ("implicit", "unroll")
WEIGHT_EPS = 1e-6
"""A correspondence counts as usable when its weight exceeds this fraction of the problem's largest weight."""
SPREAD_EPS = 1e-10
"""3D points are collinear when their second principal variance is below this fraction of the first."""
MIN_POINTS = 4


class _Prepared(NamedTuple):
    """Problems ready for a solver.

    Attributes:
        problem: sanitised inputs (degenerate problems replaced by a well-posed dummy, unused
            correspondences moved to the centroid with weight 0), differentiable.
        valid: ``(B,)`` bool, not degenerate.
        R_init, t_init: starting poses ``(B, 3, 3)``, ``(B, 3)``, detached.
        pose_fallback: ``[R | t]`` ``(B, 3, 4)`` returned for degenerate problems.
        residual_count: number of weighted residuals per problem ``(B,)``.
        threshold: the robust kernel's ``delta`` ``(B,)`` (differentiable when adaptive), by
            which ``problem``'s weights are divided; ``None`` for least squares.
    """

    problem: PnPProblem
    valid: torch.Tensor
    R_init: torch.Tensor
    t_init: torch.Tensor
    pose_fallback: torch.Tensor
    residual_count: torch.Tensor
    threshold: Optional[torch.Tensor]


def default_tol(dtype: torch.dtype) -> float:
    """Default step tolerance: ``1e-10`` in float64, ``1e-5`` in float32."""
    return 1e-10 if dtype == torch.float64 else 1e-5


# ----------------------------------------------------------------------------- input checks


def _check_tensor(name: str, value: object, shape: tuple[int | None, ...], like: torch.Tensor | None) -> torch.Tensor:
    """Check a tensor's type, shape (``None`` = any size), dtype and device against ``like``."""
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if value.dim() != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(value.shape)}")
    if value.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"{name} must be float32 or float64, got {value.dtype}")
    if like is not None and value.dtype != like.dtype:
        raise ValueError(f"{name} has dtype {value.dtype} but x3d has {like.dtype}")
    if like is not None and value.device != like.device:
        raise ValueError(f"{name} is on {value.device} but x3d is on {like.device}")
    return value


_Inputs = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, Optional[torch.Tensor], Optional[torch.Tensor]]


def _check_inputs(x3d: object, x2d: object, weight: object, K: object, R0: object, t0: object) -> _Inputs:
    """Validate shapes/dtypes; returns ``x3d, x2d, weight (B, M[, C], 2), K (B, 3, 3), R0, t0``."""
    x3d = _check_tensor("x3d", x3d, (None, None, 3), None)
    B, M = x3d.shape[:2]
    if M == 0:
        raise ValueError(f"x3d must hold at least one correspondence per problem, got shape {tuple(x3d.shape)}")
    if isinstance(x2d, torch.Tensor) and x2d.dim() == 4:  # C candidate pixels per point
        x2d = _check_tensor("x2d", x2d, (B, M, None, 2), x3d)
        if x2d.shape[2] == 0:
            raise ValueError(f"x2d must hold at least one candidate per point, got shape {tuple(x2d.shape)}")
        per_point: tuple[int, ...] = (B, M, x2d.shape[2])
    else:
        x2d = _check_tensor("x2d", x2d, (B, M, 2), x3d)
        per_point = (B, M)
    if isinstance(weight, torch.Tensor) and weight.dim() == len(per_point):
        weight = _check_tensor("weight", weight, per_point, x3d)[..., None].expand(*per_point, 2)
    else:
        weight = _check_tensor("weight", weight, (*per_point, 2), x3d)
    if isinstance(K, torch.Tensor) and K.dim() == 2:
        K = _check_tensor("K", K, (3, 3), x3d).expand(B, 3, 3)
    else:
        K = _check_tensor("K", K, (B, 3, 3), x3d)
    if (R0 is None) != (t0 is None):
        raise ValueError("R0 and t0 must be given together")
    if R0 is not None:
        R0 = _check_tensor("R0", R0, (B, 3, 3), x3d)
        t0 = _check_tensor("t0", t0, (B, 3), x3d)
    return x3d, x2d, weight, K, R0, t0


# ----------------------------------------------------------------------------- degeneracy


def _identity_pose(B: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``R = I`` ``(B, 3, 3)`` and ``t = (0, 0, 1)`` ``(B, 3)``: the pose of degenerate problems."""
    eye = torch.eye(3, dtype=like.dtype, device=like.device).expand(B, 3, 3)
    return eye, torch.tensor([0.0, 0.0, 1.0], dtype=like.dtype, device=like.device).expand(B, 3)


def _dummy_problem(shape: torch.Size, like: torch.Tensor) -> PnPProblem:
    """A well-posed, noise-free problem solved by :func:`_identity_pose`, stand-in for degenerate ones.

    ``shape`` is that of ``x2d``, ``(B, M, 2)`` or ``(B, M, C, 2)`` (every candidate at the projection).
    """
    B, M = shape[:2]
    a = torch.arange(M, dtype=like.dtype, device=like.device) * (2 * math.pi / max(M, 1))
    X = 0.1 * torch.stack([a.cos(), a.sin(), (2 * a).cos()], -1)
    x = X[:, :2] / (X[:, 2:] + 1)
    x = x.view((M,) + (1,) * (len(shape) - 3) + (2,)).expand(shape)
    eye = torch.eye(3, dtype=like.dtype, device=like.device).expand(B, 3, 3)
    return PnPProblem(X.expand(B, M, 3), x, torch.ones_like(x), eye)


def _replace_degenerate(problem: PnPProblem, valid: torch.Tensor) -> PnPProblem:
    """``problem`` with the problems that are not ``valid`` ``(B,)`` replaced by the dummy problem."""
    if bool(valid.all()):
        return problem
    return problem.where(valid, _dummy_problem(problem.x2d.shape, problem.x3d))


def _per_point(mask: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``mask`` ``(B, M)`` viewed to broadcast against ``like`` ``(B, M, 2)`` or ``(B, M, C, 2)``."""
    return mask.view(mask.shape + (1,) * (like.dim() - 2))


def _merged(problem: PnPProblem) -> PnPProblem:
    """Each point's candidates merged into their weighted mean, per image coordinate (weights ``sqrt(sum w^2)``).

    Least squares over the merged points has the optimum of least squares over the candidates
    (:mod:`.reprojection`): the starting pose of a problem with candidates comes from it.
    """
    if problem.x2d.dim() == 3:
        return problem
    w2 = problem.weight.square()
    total = w2.sum(2)
    mean = (w2 * problem.x2d).sum(2) / torch.where(total > 0, total, 1.0)
    return PnPProblem(problem.x3d, mean, total.sqrt(), problem.K)


def _finite(*tensors: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: every entry of every tensor (batch first) is finite."""
    return torch.cat([v.flatten(1) for v in tensors], 1).isfinite().all(1)


def _pinhole(K: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: ``K`` is a pinhole camera ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with ``fx, fy > 0``.

    The focal lengths must exceed ``sqrt(eps)`` of the largest entry, so that ``K`` is
    numerically invertible (a focal length of ``1e-300`` is not a camera).
    """
    focal = K.diagonal(dim1=1, dim2=2)[:, :2].amin(-1)
    camera = (K.tril(-1) == 0).all(-1).all(-1) & (K[:, 2, 2] == 1)
    return camera & (focal > math.sqrt(torch.finfo(K.dtype).eps) * K.abs().amax((1, 2)))


def _well_spread(x3d: torch.Tensor, used: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: the used 3D points (``used`` ``(B, M)``) are neither coincident nor collinear.

    The points are scaled to unit size first (the test is scale-free), so no magnitude of
    finite input overflows the eigenvalue solver.
    """
    x = torch.where(used[..., None], x3d, 0.0).to(torch.float64)
    x = x / x.abs().amax((1, 2), keepdim=True).clamp_min(torch.finfo(torch.float64).tiny)
    u = used[..., None].to(torch.float64)
    centred = u * (x - x.sum(1, keepdim=True) / u.sum(1, keepdim=True).clamp_min(1))
    evals = torch.linalg.eigvalsh(torch.bmm(centred.transpose(1, 2), centred))  # ascending
    return evals[:, 1] > SPREAD_EPS * evals[:, 2].clamp_min(torch.finfo(torch.float64).tiny)


def _usable_points(weight: torch.Tensor) -> torch.Tensor:
    """``(B, M)`` bool: weight (of a coordinate, of a candidate) above ``WEIGHT_EPS`` of the problem's largest."""
    w = weight.abs().flatten(2).amax(-1)
    return (w > WEIGHT_EPS * w.amax(-1, keepdim=True)) & (w > 0)


def _in_front(problem: PnPProblem, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``(B, M)`` bool: positive projective depth ``(K (R X + t))_z``."""
    kz = problem.K[:, 2:]  # (B, 1, 3)
    return (torch.bmm(problem.x3d, torch.bmm(kz, R).transpose(1, 2)) + torch.bmm(kz, t[..., None]))[..., 0] > 0


def _drop_points(problem: PnPProblem, keep: torch.Tensor) -> PnPProblem:
    """Zero the weight of points not in ``keep`` ``(B, M)`` and move them to the kept centroid.

    A zero-weight point does not change the optimum; moving it keeps its (unused) residual and
    Jacobian finite, so it contributes exact zeros to the gradients.
    """
    if bool(keep.all()):
        return problem
    k = keep.to(problem.x3d.dtype)
    centre = (k[..., None] * problem.x3d).sum(1) / k.sum(1).clamp_min(1)[:, None]
    kk = _per_point(keep, problem.x2d)
    return PnPProblem(
        torch.where(keep[..., None], problem.x3d, centre[:, None].detach()),
        torch.where(kk, problem.x2d, torch.zeros_like(problem.x2d)),
        torch.where(kk, problem.weight, torch.zeros_like(problem.weight)),
        problem.K,
    )


def _epnp_start(
    problem: PnPProblem, usable: torch.Tensor, valid: torch.Tensor, R_other: torch.Tensor, t_other: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted EPnP on the valid problems (gathered when some are not), ``R_other, t_other`` for the others."""
    rows = valid.nonzero().squeeze(1)
    problem = _merged(problem)
    if rows.numel() == len(valid):
        return weighted_epnp(*_drop_points(problem, usable))
    if rows.numel() == 0:
        return R_other, t_other
    subset = PnPProblem(*(v.index_select(0, rows) for v in problem))
    R, t = weighted_epnp(*_drop_points(subset, usable.index_select(0, rows)))
    return R_other.index_copy(0, rows, R), t_other.index_copy(0, rows, t)


def _robust_threshold(problem: PnPProblem, robust: RobustKernel) -> torch.Tensor:
    """The kernel's ``delta`` ``(B,)`` for each problem: fixed, or :func:`.robust.adaptive_threshold`."""
    if robust.adaptive:
        B = problem.x2d.shape[0]
        return adaptive_threshold(problem.x2d.reshape(B, -1, 2), problem.weight.reshape(B, -1, 2), robust.threshold)
    return problem.weight.new_full(problem.weight.shape[:1], robust.threshold)


def _prepare(
    raw: PnPProblem, R0: torch.Tensor | None, t0: torch.Tensor | None, robust: RobustKernel | None
) -> _Prepared:
    """Detect degenerate problems, sanitise the inputs and compute the starting poses.

    With a ``robust`` kernel, a problem whose threshold is not positive and finite (an adaptive
    one without spread) is degenerate, and the weights are divided by the threshold.
    """
    R_dummy, t_dummy = _identity_pose(raw.x3d.shape[0], raw.x3d)
    with torch.no_grad():
        finite = _finite(*raw)
        if R0 is not None:
            finite_start = _finite(R0, t0)
            finite = finite & finite_start
        usable = _usable_points(torch.where(finite.view((-1,) + (1,) * (raw.weight.dim() - 1)), raw.weight, 0.0))
        valid = finite & _pinhole(raw.K) & (usable.sum(-1) >= MIN_POINTS) & _well_spread(raw.x3d, usable)
    problem = _replace_degenerate(raw, valid)
    with torch.no_grad():
        if R0 is not None:
            R_init, t_init = R0, t0
        else:
            R_init, t_init = _epnp_start(problem.detach(), usable, valid, R_dummy, t_dummy)
            valid = valid & _finite(R_init, t_init)
        front = _in_front(problem.detach(), R_init, t_init) & (problem.weight != 0).flatten(2).any(-1)
        valid = valid & ((front & usable).sum(-1) >= MIN_POINTS)
        R_init = torch.where(valid[:, None, None], R_init, R_dummy)
        t_init = torch.where(valid[:, None], t_init, t_dummy)
    problem = _drop_points(_replace_degenerate(problem, valid), front | ~valid[:, None])
    threshold = None
    if robust is not None:
        threshold = _robust_threshold(problem, robust)
        with torch.no_grad():
            spread = valid & torch.isfinite(threshold) & (threshold > math.sqrt(torch.finfo(threshold.dtype).tiny))
        if not bool((spread == valid).all()):
            valid = spread
            problem = _replace_degenerate(problem, valid)
            R_init = torch.where(valid[:, None, None], R_init, R_dummy)
            t_init = torch.where(valid[:, None], t_init, t_dummy)
            threshold = _robust_threshold(problem, robust)
        threshold = torch.where(valid, threshold, 1.0)
        problem = problem._replace(weight=problem.weight / threshold.view((-1,) + (1,) * (problem.weight.dim() - 1)))
    fallback = pose_matrix(R_dummy, t_dummy)
    if R0 is not None:
        fallback = torch.where(finite_start[:, None, None], pose_matrix(R0, t0).detach(), fallback)
    weight = problem.weight.detach()
    residual_count = (_per_point(_usable_points(weight), weight) & (weight != 0)).flatten(1).sum(-1)
    return _Prepared(problem, valid, R_init, t_init, fallback, residual_count, threshold)


# ----------------------------------------------------------------------------- solve and differentiate


def _stationary_tol(tol: float, dtype: torch.dtype) -> float:
    """Largest exact-Newton step accepted at a converged optimum: ``max(100 tol, 10 sqrt(eps))``."""
    return max(100 * tol, 10 * math.sqrt(torch.finfo(dtype).eps))


class _Newton(NamedTuple):
    """Newton steps ``-H^-1 g`` of a batch of exact Hessians ``H`` ``(B, 6, 6)``, Jacobi-scaled.

    Attributes:
        scale: ``S = diag(A)^-1/2`` ``(B, 6)`` (``A`` the Gauss-Newton matrix).
        factor: Cholesky factor of ``S H S`` ``(B, 6, 6)``; the identity where not ``definite``.
        definite: ``(B,)`` bool, ``S H S`` is positive definite beyond round-off (``S H S - 10 eps I``
            has a Cholesky factor) and finite.
    """

    scale: torch.Tensor
    factor: torch.Tensor
    definite: torch.Tensor

    @staticmethod
    def of(H: torch.Tensor, A: torch.Tensor) -> _Newton:
        """The Newton solver of ``H``, scaled by the diagonal of ``A``."""
        d = A.diagonal(dim1=-2, dim2=-1).clamp_min(torch.finfo(A.dtype).tiny).rsqrt()
        scaled = d[:, :, None] * H * d[:, None, :]
        eye = torch.eye(6, dtype=H.dtype, device=H.device)
        shifted = torch.linalg.cholesky_ex(scaled - 10 * torch.finfo(H.dtype).eps * eye)[1] == 0
        L, info = torch.linalg.cholesky_ex(scaled)
        definite = shifted & (info == 0) & torch.isfinite(H).all(dim=(-1, -2))
        return _Newton(d, torch.where(definite[:, None, None], L, eye), definite)

    def step(self, g: torch.Tensor) -> torch.Tensor:
        """``-H^-1 g`` ``(B, 6)`` for ``g`` ``(B, 6)``, differentiable in ``g`` (meaningless where not definite)."""
        return -self.scale * torch.cholesky_solve((self.scale * g)[..., None], self.factor).squeeze(-1)


def _covariance(A: torch.Tensor, cost: torch.Tensor, residual_count: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """``cost / (n - 6) * A^-1`` ``(B, 6, 6)``; zeros where ``ok`` is false or ``n <= 6``."""
    eye = torch.eye(6, dtype=A.dtype, device=A.device)
    ok = ok & (residual_count > 6)
    inv = torch.cholesky_inverse(torch.linalg.cholesky_ex(torch.where(ok[:, None, None], A, eye))[0])
    variance = cost / (residual_count - 6).clamp_min(1).to(cost.dtype)
    return torch.where(ok[:, None, None], variance[:, None, None] * inv, torch.zeros_like(A))


def _finalise(prep: _Prepared, solution: Solution, tol: float, kernel: str) -> PnPResult:
    """Check the optimum, attach the gradients and assemble the result.

    Unless the ``solution`` carries its own gradient, the returned pose is
    ``retract((R, t), -H^-1 g(inputs))`` where ``H`` is the exact Hessian at ``(R, t)`` held
    constant and ``g`` the objective's gradient as a function of the inputs: its value is one
    Newton step from the optimum and its derivative is exactly the implicit-function-theorem
    derivative ``-H^-1 dg/dinputs``. The model at ``(R, t)`` is the solver's when it has one.
    With a robust ``kernel`` the cost is scaled back by ``delta^2``; the covariance needs no
    scaling (``cost / delta^2`` times ``(A / delta^2)^-1`` is ``cost A^-1``).
    """
    problem, pose = prep.problem, pose_matrix(solution.R, solution.t)
    needs_grad = torch.is_grad_enabled() and any(v.requires_grad for v in problem)
    with torch.no_grad():
        fixed = planar(problem.detach())
        model_cost, g, A, H = (v.detach() for v in solution.model or quadratic_model(fixed, pose, kernel))
        valid = prep.valid & torch.isfinite(model_cost)  # an overflowing cost is degenerate too
        newton = _Newton.of(H, A)
        step = newton.step(g)
        stationary = step_size(step, point_distance(fixed, pose.detach())) <= _stationary_tol(tol, A.dtype)
        converged = valid & solution.converged & newton.definite & stationary
    graded = planar(problem.where(converged, problem.detach())) if needs_grad else fixed
    if not solution.differentiable:
        if needs_grad:
            step = newton.step(quadratic_model(graded, pose.detach(), kernel).gradient)
        pose = retract(pose.detach(), torch.where(converged[:, None], step, 0.0))
    else:
        pose = torch.where(converged[:, None, None], pose, pose.detach())
    pose = torch.where(valid[:, None, None], pose, prep.pose_fallback)
    cost = torch.where(valid, weighted_cost(graded, pose, kernel), 0.0)
    covariance = _covariance(A, cost.detach(), prep.residual_count, converged)
    if prep.threshold is not None:
        cost = cost * torch.where(converged, prep.threshold, prep.threshold.detach()).square()
    return PnPResult(pose[..., :3].contiguous(), pose[..., 3].contiguous(), cost, converged, covariance)


def weighted_pnp(
    x3d: torch.Tensor,
    x2d: torch.Tensor,
    weight: torch.Tensor,
    K: torch.Tensor,
    R0: torch.Tensor | None = None,
    t0: torch.Tensor | None = None,
    *,
    backend: str = "native",
    backward: str = "implicit",
    max_iters: int = 50,
    tol: float | None = None,
    robust: RobustKernel | None = None,
) -> PnPResult:
    """Solve a batch of weighted PnP problems, differentiably.

    Minimises ``sum_m w_m^2 ||proj(K, R x3d_m + t) - x2d_m||^2`` over ``(R, t)`` per problem, or
    with a ``robust`` kernel ``sum_m rho_delta(w_m^2 ||proj(K, R x3d_m + t) - x2d_m||^2)``.

    Args:
        x3d: object points ``(B, M, 3)`` (float32 or float64; every input shares dtype and device).
        x2d: pixels ``(B, M, 2)``.
        weight: weights ``(B, M)``, or ``(B, M, 2)`` for one weight per image coordinate; they
            enter squared, and zero-weight correspondences are ignored.
        K: intrinsics ``(B, 3, 3)`` or one ``(3, 3)`` for the whole batch: pinhole cameras
            ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with ``fx, fy > 0``; a problem whose ``K``
            is not one (singular, a negative or vanishing focal length, another last row) is
            degenerate.
        R0: optional starting rotations ``(B, 3, 3)``; with ``t0``, replaces the weighted EPnP start.
        t0: optional starting translations ``(B, 3)``.
        backend: a name in :data:`BACKENDS`: ``"native"`` or ``"theseus"`` (needs the optional
            ``theseus-ai`` package).
        backward: ``"implicit"`` (implicit function theorem: the exact Hessian for ``"native"``,
            theseus' own for ``"theseus"``) or ``"unroll"`` (differentiate the iterations).
        max_iters: Levenberg-Marquardt iteration cap.
        tol: scale-free step tolerance; ``None`` for :func:`default_tol` of the dtype.
        robust: a :class:`~.robust.RobustKernel` (Huber or Cauchy, a fixed threshold in
            weighted pixels or one relative to each problem's scale), or ``None`` for least
            squares; ``"native"`` backend only. An adaptive threshold that comes out 0 (all
            weighted pixels in one place) makes the problem degenerate.

    Returns:
        :class:`PnPResult`. Degenerate problems (fewer than 4 usable correspondences, coincident
        or collinear 3D points, all-zero weights, fewer than 4 points in front of the camera
        at the start, an invalid ``K``, non-finite inputs, a cost that overflows) and problems
        that do not converge get ``converged=False`` and zero gradients; degenerate ones
        return ``(R0, t0)`` when given and finite, else ``R = I, t = (0, 0, 1)``, and cost 0.
        One problem's input never affects another's result.

    Raises:
        ValueError: on a wrong shape, dtype, device or option, or no correspondence (``M = 0``),
            naming the argument.
    """
    _check_options(backend, backward, max_iters, tol, robust)
    x3d, x2d, weight, K, R0, t0 = _check_inputs(x3d, x2d, weight, K, R0, t0)
    if x2d.dim() == 4 and backend != "native":
        raise ValueError(
            f"candidate pixels (x2d of shape (B, M, C, 2)) are solved by the 'native' backend only, got {backend!r}"
        )
    tol = default_tol(x3d.dtype) if tol is None else float(tol)
    prep = _prepare(PnPProblem(x3d, x2d, weight, K), R0, t0, robust)
    kernel = "l2" if robust is None else robust.kind
    options = SolverOptions(backward, max_iters, tol, kernel)
    solution = BACKENDS[backend](prep.problem, prep.R_init, prep.t_init, prep.valid, options)
    return _finalise(prep, solution, tol, kernel)


def _check_options(
    backend: str, backward: str, max_iters: int, tol: float | None, robust: RobustKernel | None = None
) -> None:
    """Raise ``ValueError`` naming the option that is out of range."""
    if robust is not None and not isinstance(robust, RobustKernel):
        raise ValueError(f"robust must be a RobustKernel or None, got {type(robust).__name__}")
    if robust is not None and backend != "native":
        raise ValueError(f"robust kernels are solved by the 'native' backend only, got backend {backend!r}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {tuple(BACKENDS)}, got {backend!r}")
    if backward not in BACKWARD_MODES:
        raise ValueError(f"backward must be one of {BACKWARD_MODES}, got {backward!r}")
    if isinstance(max_iters, bool) or not isinstance(max_iters, int) or max_iters < 1:
        raise ValueError(f"max_iters must be a positive int, got {max_iters!r}")
    if tol is not None and not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a positive finite number or None, got {tol!r}")


class WeightedPnP(nn.Module):
    """``nn.Module`` around :func:`weighted_pnp` with fixed solver options.

    Args:
        backend: a name in :data:`BACKENDS`.
        backward: ``"implicit"`` or ``"unroll"``.
        max_iters: Levenberg-Marquardt iteration cap.
        tol: scale-free step tolerance (``None``: per-dtype default).
        robust: a :class:`~.robust.RobustKernel`, or ``None`` for least squares.
    """

    def __init__(
        self,
        backend: str = "native",
        max_iters: int = 50,
        tol: float | None = None,
        backward: str = "implicit",
        robust: RobustKernel | None = None,
    ):
        super().__init__()
        _check_options(backend, backward, max_iters, tol, robust)
        self.backend, self.backward, self.max_iters, self.tol = backend, backward, max_iters, tol
        self.robust = robust

    def forward(
        self,
        x3d: torch.Tensor,
        x2d: torch.Tensor,
        weight: torch.Tensor,
        K: torch.Tensor,
        R0: torch.Tensor | None = None,
        t0: torch.Tensor | None = None,
    ) -> PnPResult:
        """See :func:`weighted_pnp`."""
        options = {"backend": self.backend, "backward": self.backward, "max_iters": self.max_iters, "tol": self.tol}
        return weighted_pnp(x3d, x2d, weight, K, R0, t0, **options, robust=self.robust)

    def extra_repr(self) -> str:
        options = f"backend={self.backend!r}, backward={self.backward!r}, max_iters={self.max_iters}, tol={self.tol}"
        return options if self.robust is None else f"{options}, robust={self.robust}"

"""The types every module of the PnP layer shares: problems, backend options and solutions, results.

A backend of :func:`e2e_segpose.layers.weighted_pnp` is a :data:`Solver`: it takes a batch of
sanitised problems (:class:`PnPProblem`), the starting poses, the problems to solve and the
:class:`SolverOptions`, and returns a :class:`Solution`. The layer checks the solution and
assembles the :class:`PnPResult`.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import torch

__all__ = ["PnPProblem", "QuadraticModel", "SolverOptions", "Solution", "Solver", "PnPResult"]


class PnPProblem(NamedTuple):
    """A batch of weighted PnP problems in the form the solvers take.

    Attributes:
        x3d: object points ``(B, M, 3)``.
        x2d: pixels ``(B, M, 2)``.
        weight: per-coordinate weights ``(B, M, 2)``.
        K: intrinsics ``(B, 3, 3)``.
    """

    x3d: torch.Tensor
    x2d: torch.Tensor
    weight: torch.Tensor
    K: torch.Tensor

    def where(self, mask: torch.Tensor, other: PnPProblem) -> PnPProblem:
        """Per problem, ``self`` where ``mask`` ``(B,)`` else ``other``."""
        return PnPProblem(*(torch.where(mask.view((-1,) + (1,) * (a.dim() - 1)), a, b) for a, b in zip(self, other)))

    def detach(self) -> PnPProblem:
        """The same problems, cut from the autograd graph."""
        return PnPProblem(*(a.detach() for a in self))


class QuadraticModel(NamedTuple):
    """The objective and its derivatives at a pose, in the tangent ``[omega, v]`` (see :mod:`.reprojection`).

    Attributes:
        cost: ``sum w^2 ||proj(K, R X + t) - x2d||^2`` ``(B,)`` (with a robust kernel, the sum of
            its values, :mod:`.reprojection`); ``+inf`` where a weighted point is not in front of
            the camera.
        gradient: half the objective's gradient ``g`` ``(B, 6)``.
        gauss_newton: the Gauss-Newton matrix ``A = sum w^2 J^T J`` ``(B, 6, 6)``.
        hessian: half the objective's exact Hessian ``H`` ``(B, 6, 6)``.
    """

    cost: torch.Tensor
    gradient: torch.Tensor
    gauss_newton: torch.Tensor
    hessian: torch.Tensor


class SolverOptions(NamedTuple):
    """Options every backend takes.

    Attributes:
        backward: ``"implicit"`` or ``"unroll"`` (see :class:`Solution`).
        max_iters: iteration cap.
        tol: the backend's stopping tolerance.
        kernel: the cost of each point's squared weighted residual, a name in
            :data:`.robust.KERNELS` (robust kernels at unit threshold: the layer folds the
            threshold into the weights).
    """

    backward: str
    max_iters: int
    tol: float
    kernel: str = "l2"


class Solution(NamedTuple):
    """A backend's poses for a batch of problems.

    Attributes:
        R: rotations ``(B, 3, 3)``.
        t: translations ``(B, 3)``.
        converged: ``(B,)`` bool, the backend's stopping criterion was met on an active problem.
        differentiable: ``R`` and ``t`` carry their own gradient (unrolled iterations, or a
            backend that differentiates its solution itself); when ``False`` they are detached
            and the layer attaches the implicit-function-theorem gradient.
        model: the :class:`QuadraticModel` at ``(R, t)`` when the backend has it (the layer
            then does not evaluate it again), else ``None``.
    """

    R: torch.Tensor
    t: torch.Tensor
    converged: torch.Tensor
    differentiable: bool
    model: Optional[QuadraticModel] = None


Solver = Callable[[PnPProblem, torch.Tensor, torch.Tensor, torch.Tensor, SolverOptions], Solution]
"""``solve(problem, R, t, active, options) -> Solution``: solve ``problem`` from ``R (B, 3, 3)``,
``t (B, 3)``; problems where ``active`` ``(B,)`` is false are returned unconverged."""


class PnPResult(NamedTuple):
    """Output of :func:`e2e_segpose.layers.weighted_pnp`.

    Attributes:
        R: rotations ``(B, 3, 3)``, object to camera (``x_cam = R @ X + t``).
        t: translations ``(B, 3)``.
        cost: the objective at the returned pose ``(B,)``: ``sum w^2 ||proj(K, R x3d + t) - x2d||^2``,
            or with a robust kernel ``sum rho_delta(w^2 ||...||^2)``; 0 for degenerate problems.
        converged: ``(B,)`` bool. Gradients flow only through converged problems.
        covariance: ``(B, 6, 6)`` pose covariance in the tangent ``[omega, v]`` (left update of
            the camera-frame points ``p -> Exp(omega) p + v``): ``cost / (n - 6) * A^-1`` with
            ``A`` the Gauss-Newton matrix (with a robust kernel, its reweighted form and ``cost``
            the robust one) and ``n`` the number of weighted residuals; zeros where not
            converged. Returned without gradient.
    """

    R: torch.Tensor
    t: torch.Tensor
    cost: torch.Tensor
    converged: torch.Tensor
    covariance: torch.Tensor

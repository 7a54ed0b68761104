"""``backend="theseus"``: the same weighted PnP solved by theseus, as an independent reference.

The pose is a ``th.SE3`` optimisation variable, the residuals ``w * (proj(K, R X + t) - x2d)``
(``(B, 2M)``) are an ``AutoDiffCostFunction`` whose Jacobians theseus obtains by automatic
differentiation, and theseus' own Levenberg-Marquardt (adaptive damping) solves from the
same starting pose as the native backend. Gradients come from theseus: ``backward="implicit"``
is its implicit mode (which uses the Gauss-Newton approximation of the Hessian, so it is not
exact on problems with residuals), ``"unroll"`` differentiates its iterations.

theseus is an optional dependency (``pip install --no-build-isolation theseus-ai==0.2.3
torchlie torchkin semantic-version``); it is imported on first use.
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import torch

from .camera import project_points
from .types import PnPProblem, Solution, SolverOptions

__all__ = ["solve_theseus", "import_theseus"]


def import_theseus() -> Any:
    """Import theseus, or raise ``ImportError`` saying how to install it."""
    try:
        import theseus
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(
            "backend='theseus' needs the optional theseus-ai package: "
            "pip install --no-build-isolation theseus-ai==0.2.3 torchlie torchkin semantic-version"
        ) from err
    return theseus


def _reprojection_error(optim_vars: Sequence[Any], aux_vars: Sequence[Any]) -> torch.Tensor:
    """Weighted residuals ``(B, 2M)`` of the pose ``optim_vars[0]`` (``th.SE3``, ``(B, 3, 4)``)."""
    pose = optim_vars[0].tensor
    x3d, x2d, weight, K = (v.tensor for v in aux_vars)
    return (weight * (project_points(x3d, K, pose[..., :3], pose[..., 3]) - x2d)).flatten(1)


@functools.lru_cache(maxsize=8)
def _layer(points: int, dtype: torch.dtype, max_iters: int, tol: float) -> Any:
    """A ``TheseusLayer`` for problems of ``points`` correspondences (cached: building one is slow)."""
    th = import_theseus()
    pose = th.SE3(tensor=torch.eye(3, 4, dtype=dtype)[None], name="pose")
    aux = [
        th.Variable(torch.zeros(1, points, 3, dtype=dtype), name="x3d"),
        th.Variable(torch.zeros(1, points, 2, dtype=dtype), name="x2d"),
        th.Variable(torch.zeros(1, points, 2, dtype=dtype), name="weights"),
        th.Variable(torch.zeros(1, 3, 3, dtype=dtype), name="K"),
    ]
    unit = th.ScaleCostWeight(torch.ones(1, 1, dtype=dtype))
    cost = th.AutoDiffCostFunction(
        [pose], _reprojection_error, 2 * points, aux_vars=aux, cost_weight=unit, name="reprojection"
    )
    objective = th.Objective(dtype=dtype)
    objective.add(cost)
    optimizer = th.LevenbergMarquardt(
        objective, max_iterations=max_iters, step_size=1.0, abs_err_tolerance=0.0, rel_err_tolerance=tol
    )
    return th.TheseusLayer(optimizer)


def solve_theseus(
    problem: PnPProblem, R: torch.Tensor, t: torch.Tensor, active: torch.Tensor, options: SolverOptions
) -> Solution:
    """The ``"theseus"`` backend (a :data:`~.types.Solver`): solve the batch from ``(R (B, 3, 3), t (B, 3))``.

    ``options.tol`` is theseus' relative cost-change tolerance and ``options.backward`` its
    backward mode. The solution is differentiable (by theseus); it is converged where theseus
    reported convergence and the problem was ``active``.
    """
    th = import_theseus()
    layer = _layer(problem.x3d.shape[1], problem.x3d.dtype, options.max_iters, options.tol).to(problem.x3d.device)
    inputs = {
        "pose": torch.cat([R, t[..., None]], -1).detach(),
        "x3d": problem.x3d,
        "x2d": problem.x2d,
        "weights": problem.weight,
        "K": problem.K,
    }
    solution, info = layer.forward(
        inputs, optimizer_kwargs={"backward_mode": options.backward, "damping": 1e-3, "adaptive_damping": True}
    )
    converged = torch.as_tensor(info.status == th.NonlinearOptimizerStatus.CONVERGED, device=active.device)
    pose = solution["pose"]
    return Solution(pose[..., :3], pose[..., 3], converged & active, differentiable=True)

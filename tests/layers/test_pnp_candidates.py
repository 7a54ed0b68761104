"""Candidate pixels per 3D point (``x2d (B, M, C, 2)``): the collapsed model, the solve, its gradients, the checks."""

from __future__ import annotations

import pytest
import torch

from e2e_segpose.layers import RobustKernel, weighted_pnp
from e2e_segpose.layers.camera import project_points
from e2e_segpose.layers.reprojection import planar, pose_matrix, quadratic_model, weighted_cost
from e2e_segpose.layers.robust import unit_kernel
from e2e_segpose.layers.so3 import axis_angle_to_rotation_matrix
from e2e_segpose.layers.synthetic import random_pnp_problems
from e2e_segpose.layers.types import PnPProblem

F64 = torch.float64
TIGHT = {"tol": 1e-14, "max_iters": 100}
KERNELS = [None, RobustKernel("huber", 2.0), RobustKernel("cauchy", 2.0), RobustKernel("cauchy", 0.05, adaptive=True)]
IDS = ["l2", "huber", "cauchy", "cauchy-adaptive"]
POINTS, CANDIDATES = 8, 5


def _problems(batch: int = 3, seed: int = 0, outliers: bool = True):
    """``random_pnp_problems`` with 5 noisy candidates per point, flat ``(B, M C)`` and stacked ``(B, M, C)``."""
    P = random_pnp_problems(batch, keypoints=POINTS, candidates=CANDIDATES, noise_px=2.0, seed=seed)
    x2d = P.x2d.clone()
    if outliers:
        x2d[:, ::7] += 30.0  # one candidate in seven 42 px off
    stacked = (
        P.x3d[:, ::CANDIDATES],
        x2d.view(batch, POINTS, CANDIDATES, 2),
        P.weight.view(batch, POINTS, CANDIDATES),
    )
    return (P.x3d, x2d, P.weight), stacked, P


def _half_cost(xi, b, kind, x3d, x2d, w, K, R, t):
    """Half the objective over every candidate of problem ``b`` at the left-perturbed pose, by projection."""
    dR = axis_angle_to_rotation_matrix(xi[:3])
    u = project_points(x3d[b], K[b], dR @ R[b], dR @ t[b] + xi[3:])  # (M, 2)
    squared = (w[b] * (u[:, None] - x2d[b])).square().sum(-1)  # (M, C)
    return 0.5 * (squared.sum() if kind == "l2" else unit_kernel(kind, squared).value.sum())


@pytest.mark.parametrize("kind", ["l2", "huber", "cauchy"])
def test_collapsed_model_matches_autodiff_over_every_candidate(kind):
    """g, A-free H and the cost of the stacked model against torch.func of the sum over the candidates."""
    _, (x3d, x2d, w), P = _problems(seed=1)
    w = (0.5 * w[..., None]).expand(-1, -1, -1, 2) * torch.tensor([1.0, 0.8], dtype=F64)  # per coordinate
    problem = planar(PnPProblem(x3d, x2d, w, P.K))
    model = quadratic_model(problem, pose_matrix(P.R, P.t), kind)
    zero = torch.zeros(6, dtype=F64)
    w2 = w.square()
    mean = (w2 * x2d).sum(2, keepdim=True) / w2.sum(2, keepdim=True)
    scatter = (w2 * (x2d - mean).square()).sum((1, 2, 3))  # least squares leaves it out of the model's cost
    full = model.cost + scatter if kind == "l2" else model.cost
    for b in range(3):
        args = (b, kind, x3d, x2d, w, P.K, P.R, P.t)
        torch.testing.assert_close(full[b], 2 * _half_cost(zero, *args), rtol=1e-13, atol=0)
        torch.testing.assert_close(model.gradient[b], torch.func.grad(_half_cost)(zero, *args), rtol=1e-10, atol=1e-8)
        torch.testing.assert_close(model.hessian[b], torch.func.hessian(_half_cost)(zero, *args), rtol=1e-9, atol=1e-5)
    torch.testing.assert_close(weighted_cost(problem, pose_matrix(P.R, P.t), kind), full, rtol=1e-13, atol=0)
    assert (torch.linalg.eigvalsh(model.gauss_newton) > 0).all()


@pytest.mark.parametrize("robust", KERNELS, ids=IDS)
def test_stacked_candidates_solve_the_flat_problem(robust):
    flat, stacked, P = _problems(seed=2)
    a = weighted_pnp(*flat, P.K, robust=robust, **TIGHT)
    b = weighted_pnp(*stacked, P.K, robust=robust, **TIGHT)
    assert a.converged.all() and b.converged.all()
    for x, y in zip(a, b):
        torch.testing.assert_close(x.double(), y.double(), rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("robust", KERNELS, ids=IDS)
def test_stacked_gradients_equal_the_flat_ones_and_pass_gradcheck(robust):
    flat, stacked, P = _problems(batch=2, seed=3)
    g = torch.Generator().manual_seed(0)
    gR, gt = torch.randn(2, 3, 3, generator=g, dtype=F64), torch.randn(2, 3, generator=g, dtype=F64)

    def probe(result) -> torch.Tensor:
        return (result.R * gR).sum() + (result.t * gt).sum() + 1e-3 * result.cost.sum()

    grads = []
    for x3d, x2d, w in (flat, stacked):
        inputs = [v.clone().requires_grad_() for v in (x3d, x2d, w, P.K)]
        grads.append(torch.autograd.grad(probe(weighted_pnp(*inputs, robust=robust, **TIGHT)), inputs))
    for name, a, b in zip(("x3d", "x2d", "weight", "K"), *grads):
        if name == "x3d":  # the flat problem's copies of a point sum to the stacked point
            a = a.view(2, POINTS, CANDIDATES, 3).sum(2)
        # both optima are exact to where the cost's decrease drowns in its rounding (about 1e-8 here)
        torch.testing.assert_close(a.reshape(b.shape), b, rtol=1e-5, atol=1e-6 * b.abs().max().item())
    x3d, x2d, w = (v[:1, :6, :3] for v in stacked)
    inputs = [v.clone().requires_grad_() for v in (x3d, x2d, w)]

    def layer(x3d: torch.Tensor, x2d: torch.Tensor, w: torch.Tensor):
        result = weighted_pnp(x3d, x2d, w, P.K[:1], robust=robust, **TIGHT)
        assert result.converged.all()
        return result.R, result.t, result.cost

    assert torch.autograd.gradcheck(layer, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=False)


def test_candidate_shapes_are_checked_and_degenerate_candidates_flagged():
    _, (x3d, x2d, w), P = _problems(batch=4, seed=4, outliers=False)
    with pytest.raises(ValueError, match=r"weight must have shape \(4, 8, 5, 2\)"):
        weighted_pnp(x3d, x2d, w[..., None].expand(-1, -1, -1, 3), P.K)
    with pytest.raises(ValueError, match=r"weight must have shape \(4, 8, 5\)"):
        weighted_pnp(x3d, x2d, w[..., :4], P.K)
    with pytest.raises(ValueError, match="at least one candidate"):
        weighted_pnp(x3d, x2d[:, :, :0], w[:, :, :0], P.K)
    with pytest.raises(ValueError, match="native"):
        weighted_pnp(x3d, x2d, w, P.K, backend="theseus")
    w = w.clone()
    x2d = x2d.clone()
    w[0, :5] = 0.0  # 3 points left with weight: too few
    w[1, 2, :] = 0.0  # one point unused: still well posed
    x2d[2, 3, 1] = float("nan")  # one non-finite candidate
    w[3, :, 1:] = 0.0  # a single weighted candidate per point: the plain problem
    inputs = [v.clone().requires_grad_() for v in (x3d, x2d, w)]
    result = weighted_pnp(*inputs, P.K)
    assert result.converged.tolist() == [False, True, False, True]
    grads = torch.autograd.grad(result.R.sum() + result.t.sum() + result.cost.sum(), inputs)
    for grad in grads:
        assert torch.isfinite(grad).all() and (grad[[0, 2]] == 0).all()
    plain = weighted_pnp(x3d[3:], x2d[3:, :, 0], w[3:, :, 0], P.K[3:])
    torch.testing.assert_close(result.t[3:].detach(), plain.t, rtol=0, atol=1e-12)
    kept = weighted_pnp(
        x3d[1:2, [0, 1, 3, 4, 5, 6, 7]], x2d[1:2, [0, 1, 3, 4, 5, 6, 7]], w[1:2, [0, 1, 3, 4, 5, 6, 7]], P.K[1:2]
    )
    torch.testing.assert_close(result.t[1:2].detach(), kept.t, rtol=0, atol=1e-12)

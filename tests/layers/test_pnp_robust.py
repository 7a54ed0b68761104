"""Robust kernels of the weighted PnP: the kernels, their closed-form derivatives, the solved pose, its gradients."""

from __future__ import annotations

import math

import pytest
import torch

from e2e_segpose.layers import RobustKernel, WeightedPnP, weighted_pnp
from e2e_segpose.layers.camera import project_points
from e2e_segpose.layers.reprojection import planar, pose_matrix, quadratic_model, weighted_cost
from e2e_segpose.layers.robust import adaptive_threshold, unit_kernel
from e2e_segpose.layers.so3 import axis_angle_to_rotation_matrix
from e2e_segpose.layers.synthetic import random_pnp_problems
from e2e_segpose.layers.types import PnPProblem

F64 = torch.float64
TIGHT = {"tol": 1e-14, "max_iters": 100}
KERNELS = [
    RobustKernel("huber", 2.0),
    RobustKernel("cauchy", 2.0),
    RobustKernel("huber", 0.05, adaptive=True),
    RobustKernel("cauchy", 0.05, adaptive=True),
]
IDS = ["huber", "cauchy", "huber-adaptive", "cauchy-adaptive"]
PINHOLE = torch.tensor([[1.0, 1.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 0.0]], dtype=F64)


def _with_outliers(batch: int = 3, keypoints: int = 10, outliers: int = 3, seed: int = 0):
    """Problems with 1 px noise whose first ``outliers`` points are moved 40-80 px away."""
    P = random_pnp_problems(batch, keypoints=keypoints, noise_px=1.0, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    angle = 2 * math.pi * torch.rand(batch, outliers, generator=g, dtype=F64)
    radius = 40 + 40 * torch.rand(batch, outliers, generator=g, dtype=F64)
    shift = torch.zeros_like(P.x2d)
    shift[:, :outliers] = radius[..., None] * torch.stack([angle.cos(), angle.sin()], -1)
    return P._replace(x2d=P.x2d + shift)


@pytest.mark.parametrize("kind", ["huber", "cauchy"])
def test_unit_kernel_values_and_derivatives(kind):
    s = torch.tensor([0.0, 0.25, 0.999, 1.0, 1.001, 4.0, 100.0], dtype=F64, requires_grad=True)
    terms = unit_kernel(kind, s)
    if kind == "huber":
        expected = torch.where(s <= 1, s, 2 * s.sqrt() - 1)
    else:
        expected = torch.log(1 + s)
    torch.testing.assert_close(terms.value, expected, rtol=1e-15, atol=0)
    (first,) = torch.autograd.grad(terms.value.sum(), s, create_graph=True)
    torch.testing.assert_close(terms.first, first, rtol=1e-14, atol=0)
    (second,) = torch.autograd.grad(terms.first.sum(), s)
    torch.testing.assert_close(terms.second, second, rtol=1e-14, atol=0)
    assert terms.value[0] == 0 and terms.first[0] == 1  # least squares at small residuals
    assert (terms.first > 0).all() and (terms.first <= 1).all() and (terms.second <= 0).all()


def test_robust_kernel_rejects_bad_settings():
    with pytest.raises(ValueError, match="kind"):
        RobustKernel("tukey")
    for bad in (0.0, -1.0, float("inf"), float("nan"), True, "3"):
        with pytest.raises(ValueError, match="threshold"):
            RobustKernel("huber", bad)
    with pytest.raises(ValueError, match="adaptive"):
        RobustKernel("huber", 1.0, adaptive=1)
    P = random_pnp_problems(1)
    with pytest.raises(ValueError, match="robust must be a RobustKernel"):
        weighted_pnp(P.x3d, P.x2d, P.weight, P.K, robust="huber")
    with pytest.raises(ValueError, match="native"):
        weighted_pnp(P.x3d, P.x2d, P.weight, P.K, backend="theseus", robust=RobustKernel())


def _half_robust_cost(xi, b, kind, x3d, x2d, w, K, R, t):
    """Half the unit-threshold robust objective of problem ``b`` at ``Exp(omega) R, Exp(omega) t + v``."""
    dR = axis_angle_to_rotation_matrix(xi[:3])
    residual = w[b] * (project_points(x3d[b], K[b], dR @ R[b], dR @ t[b] + xi[3:]) - x2d[b])
    return 0.5 * unit_kernel(kind, residual.square().sum(-1)).value.sum()


@pytest.mark.parametrize("kind", ["huber", "cauchy"])
def test_robust_gradient_and_exact_hessian_match_autodiff(kind):
    """The closed-form robust g, H (and the cost) against torch.func on residuals on both sides of the threshold."""
    P = random_pnp_problems(3, keypoints=9, noise_px=3.0, seed=2)
    w = (0.5 * P.weight[..., None]).expand(-1, -1, 2).contiguous()  # residuals of 0.3-5 weighted px
    model = quadratic_model(planar(PnPProblem(P.x3d, P.x2d, w, P.K)), pose_matrix(P.R, P.t), kind)
    zero = torch.zeros(6, dtype=F64)
    squared = (w * (project_points(P.x3d, P.K, P.R, P.t) - P.x2d)).square().sum(-1)
    assert ((squared < 1).any(-1) & (squared > 1).any(-1)).all()  # both branches of Huber
    for b in range(3):
        args = (b, kind, P.x3d, P.x2d, w, P.K, P.R, P.t)
        torch.testing.assert_close(model.cost[b], 2 * _half_robust_cost(zero, *args), rtol=1e-13, atol=0)
        torch.testing.assert_close(
            model.gradient[b], torch.func.grad(_half_robust_cost)(zero, *args), rtol=1e-10, atol=1e-9
        )
        torch.testing.assert_close(
            model.hessian[b], torch.func.hessian(_half_robust_cost)(zero, *args), rtol=1e-9, atol=1e-6
        )
    cost = weighted_cost(planar(PnPProblem(P.x3d, P.x2d, w, P.K)), pose_matrix(P.R, P.t), kind)
    torch.testing.assert_close(cost, model.cost, rtol=1e-14, atol=0)


@pytest.mark.parametrize("robust", KERNELS, ids=IDS)
def test_robust_kernel_recovers_the_pose_that_least_squares_loses_to_outliers(robust):
    P = _with_outliers(batch=8, keypoints=16, outliers=3)
    start = {"R0": P.R, "t0": P.t}  # the true pose: both solvers start where the answer is
    plain = weighted_pnp(P.x3d, P.x2d, P.weight, P.K, **start)
    result = weighted_pnp(P.x3d, P.x2d, P.weight, P.K, **start, robust=robust)
    assert result.converged.all()
    ratio = (result.t - P.t).norm(dim=-1) / (plain.t - P.t).norm(dim=-1)
    assert ratio.max() < 0.3 and ratio.mean() < 0.15, ratio
    # without outliers and with a threshold beyond every residual, Huber is least squares
    clean = random_pnp_problems(3, keypoints=10, noise_px=1.0)
    wide = weighted_pnp(clean.x3d, clean.x2d, clean.weight, clean.K, robust=RobustKernel("huber", 1e3), **TIGHT)
    least = weighted_pnp(clean.x3d, clean.x2d, clean.weight, clean.K, **TIGHT)
    torch.testing.assert_close(wide.t, least.t, rtol=0, atol=1e-12)
    torch.testing.assert_close(wide.cost, least.cost, rtol=1e-12, atol=0)


@pytest.mark.parametrize("robust", KERNELS, ids=IDS)
def test_robust_optimum_is_stationary_and_its_cost_is_the_robust_objective(robust):
    P = _with_outliers(seed=4)
    result = weighted_pnp(P.x3d, P.x2d, P.weight, P.K, P.R, P.t, robust=robust, **TIGHT)
    assert result.converged.all()
    w = P.weight[..., None].expand(-1, -1, 2)
    delta = (
        adaptive_threshold(P.x2d, w, robust.threshold)
        if robust.adaptive
        else torch.full((3,), robust.threshold, dtype=F64)
    )
    squared = (w * (project_points(P.x3d, P.K, result.R, result.t) - P.x2d)).square().sum(-1)
    expected = (delta[:, None] ** 2 * unit_kernel(robust.kind, squared / delta[:, None] ** 2).value).sum(-1)
    torch.testing.assert_close(result.cost, expected, rtol=1e-12, atol=0)
    # no small rotation or translation lowers it
    g = torch.Generator().manual_seed(0)
    for _ in range(4):
        dR = axis_angle_to_rotation_matrix(1e-4 * torch.randn(3, 3, generator=g, dtype=F64))
        dt = 1e-5 * torch.randn(3, 3, generator=g, dtype=F64)
        moved = weighted_pnp(P.x3d, P.x2d, P.weight, P.K, dR @ result.R, result.t + dt, robust=robust, max_iters=1)
        squared = (w * (project_points(P.x3d, P.K, dR @ result.R, result.t + dt) - P.x2d)).square().sum(-1)
        moved_cost = (delta[:, None] ** 2 * unit_kernel(robust.kind, squared / delta[:, None] ** 2).value).sum(-1)
        assert (moved_cost > result.cost).all(), moved
    # the covariance is the Gauss-Newton one, finite and symmetric positive definite
    assert torch.linalg.eigvalsh(result.covariance).min() > 0


def _layer(robust: RobustKernel, structure: torch.Tensor):
    def solve(x3d: torch.Tensor, x2d: torch.Tensor, weight: torch.Tensor, K: torch.Tensor):
        result = weighted_pnp(x3d, x2d, weight, structure + K * PINHOLE, robust=robust, **TIGHT)
        assert result.converged.all()
        return result.R, result.t, result.cost

    return solve


@pytest.mark.parametrize("robust", KERNELS, ids=IDS)
def test_gradcheck_of_the_robust_layer(robust):
    """float64 gradcheck of R, t and cost w.r.t. x3d, x2d, weight and K, outliers included."""
    P = _with_outliers(batch=2, keypoints=7, outliers=2, seed=6)
    inputs = [v.clone().requires_grad_() for v in (P.x3d, P.x2d, P.weight, P.K)]
    structure = (P.K * (1 - PINHOLE)).detach()
    assert torch.autograd.gradcheck(_layer(robust, structure), inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=False)


@pytest.mark.parametrize("robust", KERNELS, ids=IDS)
def test_robust_gradients_match_central_differences_and_unrolled_ones(robust):
    P = _with_outliers(seed=8)
    g = torch.Generator().manual_seed(9)
    gR, gt = torch.randn(3, 3, 3, generator=g, dtype=F64), torch.randn(3, 3, generator=g, dtype=F64)
    weight = P.weight[..., None] * torch.tensor([1.0, 0.7], dtype=F64)  # per-coordinate weights
    inputs = [v.clone().requires_grad_() for v in (P.x3d, P.x2d, weight, P.K)]

    def probe(result) -> torch.Tensor:
        return (result.R * gR).sum() + (result.t * gt).sum() + 1e-3 * result.cost.sum()

    grads = {}
    for mode in ("implicit", "unroll"):
        result = weighted_pnp(*inputs, P.R, P.t, robust=robust, backward=mode, **TIGHT)
        assert result.converged.all()
        grads[mode] = torch.autograd.grad(probe(result), inputs)
    for k in range(4):
        # the unrolled derivative converges with the iterations (from this start, least squares too
        # agrees only to about 1e-7); the implicit one is exact at the optimum
        gap = (grads["unroll"][k] - grads["implicit"][k]).abs().max() / grads["implicit"][k].abs().max()
        assert gap < 1e-3, (k, gap)
        direction = torch.randn(inputs[k].shape, generator=g, dtype=F64) * (PINHOLE if k == 3 else 1)
        h = 1e-6 * inputs[k].detach().abs().max().item()
        values = []
        for sign in (1.0, -1.0):
            args = [v.detach().clone() for v in inputs]
            args[k] = args[k] + sign * h * direction
            resolved = weighted_pnp(*args, P.R, P.t, robust=robust, **TIGHT)
            assert resolved.converged.all()
            values.append(probe(resolved).item())
        numeric = (values[0] - values[1]) / (2 * h)
        analytic = (grads["implicit"][k] * direction).sum().item()
        assert abs(numeric - analytic) <= 1e-6 * abs(analytic) + 1e-9, (k, numeric, analytic)


def test_adaptive_threshold_is_invariant_to_weight_scale_and_image_zoom():
    P = _with_outliers(seed=10)
    robust = RobustKernel("cauchy", 0.05, adaptive=True)
    base = weighted_pnp(P.x3d, P.x2d, P.weight, P.K, P.R, P.t, robust=robust, **TIGHT)
    heavier = weighted_pnp(P.x3d, P.x2d, 7.0 * P.weight, P.K, P.R, P.t, robust=robust, **TIGHT)
    torch.testing.assert_close(heavier.t, base.t, rtol=0, atol=1e-12)
    torch.testing.assert_close(heavier.cost, 49.0 * base.cost, rtol=1e-10, atol=0)
    zoom = torch.diag(torch.tensor([2.5, 2.5, 1.0], dtype=F64))
    zoomed = weighted_pnp(P.x3d, 2.5 * P.x2d, P.weight, zoom @ P.K, P.R, P.t, robust=robust, **TIGHT)
    torch.testing.assert_close(zoomed.t, base.t, rtol=0, atol=1e-12)
    torch.testing.assert_close(zoomed.R, base.R, rtol=0, atol=1e-12)
    # a fixed threshold is not scale-free: the heavier weights make more points outliers
    fixed = RobustKernel("cauchy", 2.0)
    moved = weighted_pnp(P.x3d, P.x2d, 7.0 * P.weight, P.K, P.R, P.t, robust=fixed, **TIGHT)
    kept = weighted_pnp(P.x3d, P.x2d, P.weight, P.K, P.R, P.t, robust=fixed, **TIGHT)
    assert (moved.t - kept.t).norm(dim=-1).min() > 1e-9


def test_adaptive_threshold_closed_form():
    x2d = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [5.0, 5.0]]], dtype=F64)
    weight = torch.tensor([[[1.0, 1.0], [1.0, 1.0], [2.0, 2.0], [0.0, 0.0]]], dtype=F64)
    # v = 1, 1, 4 on three points: centroid (2, 8) / 6, spread^2 = (1*|c|^2 + 1*|(2,0)-c|^2 + 4*|(0,2)-c|^2) / 6
    c = torch.tensor([2.0, 8.0], dtype=F64) / 6
    spread2 = (
        c.square().sum()
        + (torch.tensor([2.0, 0.0], dtype=F64) - c).square().sum()
        + 4 * (torch.tensor([0.0, 2.0], dtype=F64) - c).square().sum()
    ) / 6
    expected = 0.5 * torch.sqrt(spread2 * 6 / 3)
    torch.testing.assert_close(adaptive_threshold(x2d, weight, 0.5), expected[None], rtol=1e-15, atol=0)


def test_degenerate_robust_problems_are_flagged_without_nan():
    P = _with_outliers(batch=4, seed=12)
    x2d = P.x2d.clone()
    x2d[1] = x2d[1, :1]  # every pixel in one place: no spread, adaptive threshold 0
    weight = P.weight.clone()
    weight[2] = 0.0  # no weight at all
    inputs = [v.clone().requires_grad_() for v in (P.x3d, x2d, weight, P.K)]
    robust = RobustKernel("huber", 0.05, adaptive=True)
    result = weighted_pnp(*inputs, robust=robust)
    assert result.converged.tolist() == [True, False, False, True]
    assert (result.cost[1:3] == 0).all()
    loss = result.R.sum() + result.t.sum() + result.cost.sum()
    grads = torch.autograd.grad(loss, inputs)
    for grad in grads:
        assert torch.isfinite(grad).all()
        assert (grad[1:3] == 0).all()
    alone = weighted_pnp(P.x3d[[0, 3]], P.x2d[[0, 3]], P.weight[[0, 3]], P.K[[0, 3]], robust=robust)
    torch.testing.assert_close(result.t[[0, 3]].detach(), alone.t, rtol=0, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_robust_module_runs_batched_in_both_dtypes(dtype):
    P = _with_outliers(batch=64, seed=14)
    layer = WeightedPnP(robust=RobustKernel("cauchy", 2.0))
    assert "cauchy" in repr(layer)
    args = [v.to(dtype) for v in (P.x3d, P.x2d, P.weight, P.K, P.R, P.t)]
    result = layer(*args)
    assert result.R.dtype == dtype and result.converged.float().mean() > 0.95
    reference = weighted_pnp(*[v.double() for v in args], robust=RobustKernel("cauchy", 2.0))
    both = result.converged & reference.converged
    assert (result.t.double() - reference.t)[both].abs().max() < 1e-4

"""Closed-form reprojection derivatives, the fused cost, the retraction and weighted EPnP."""

from __future__ import annotations

import pytest
import torch

from e2e_segpose.layers.camera import project_points
from e2e_segpose.layers.epnp import weighted_epnp
from e2e_segpose.layers.reprojection import planar, pose_matrix, quadratic_model, retract, weighted_cost
from e2e_segpose.layers.so3 import axis_angle_to_rotation_matrix
from e2e_segpose.layers.synthetic import random_pnp_problems
from e2e_segpose.layers.types import PnPProblem

F64 = torch.float64


def _general_problem(B: int = 3, M: int = 7):
    """A problem with a general camera (skew, non-standard last row) and non-zero residuals."""
    g = torch.Generator().manual_seed(0)
    x3d = 0.1 * torch.randn(B, M, 3, generator=g, dtype=F64)
    K = torch.tensor([[500.0, 2.0, 320.0], [0.0, 510.0, 240.0], [1e-3, 2e-3, 1.0]], dtype=F64).expand(B, 3, 3)
    R = axis_angle_to_rotation_matrix(torch.randn(B, 3, generator=g, dtype=F64))
    t = torch.tensor([0.1, -0.05, 1.0], dtype=F64).expand(B, 3)
    x2d = 250 + 100 * torch.rand(B, M, 2, generator=g, dtype=F64)
    w = torch.rand(B, M, 2, generator=g, dtype=F64)
    return x3d, x2d, w, K, R, t


def _cayley(omega: torch.Tensor) -> torch.Tensor:
    """``(I - W / 2)^-1 (I + W / 2)`` by a linear solve, ``W = [omega]_x``."""
    W = torch.linalg.cross(omega.expand(3, 3), torch.eye(3, dtype=omega.dtype), dim=-1).T
    eye = torch.eye(3, dtype=omega.dtype)
    return torch.linalg.solve(eye - W / 2, eye + W / 2)


def _residuals_at(xi: torch.Tensor, b: int, update, x3d, x2d, w, K, R, t) -> torch.Tensor:
    """Weighted residuals ``(2M,)`` of problem ``b`` at the left-perturbed pose (by the camera's projection)."""
    dR = update(xi[:3])
    return (w[b] * (project_points(x3d[b], K[b], dR @ R[b], dR @ t[b] + xi[3:]) - x2d[b])).flatten()


def _half_cost_at(xi: torch.Tensor, b: int, update, x3d, x2d, w, K, R, t) -> torch.Tensor:
    """``f / 2`` of problem ``b`` at the left-perturbed pose ``U(omega) R, U(omega) t + v``."""
    dR = update(xi[:3])
    pose = (dR @ R[b])[None], (dR @ t[b] + xi[3:])[None]
    problem = planar(PnPProblem(x3d[b : b + 1], x2d[b : b + 1], w[b : b + 1], K[b : b + 1]))
    return 0.5 * weighted_cost(problem, pose_matrix(*pose))[0]


@pytest.mark.parametrize("update", [axis_angle_to_rotation_matrix, _cayley], ids=["exp", "cayley"])
def test_gradient_and_exact_hessian_match_autodiff(update):
    """The same derivatives under the exponential map and under the Cayley map of ``retract``."""
    x3d, x2d, w, K, R, t = _general_problem()
    cost, g, A, H = quadratic_model(planar(PnPProblem(x3d, x2d, w, K)), pose_matrix(R, t))
    zero = torch.zeros(6, dtype=F64)
    for b in range(x3d.shape[0]):
        args = (b, update, x3d, x2d, w, K, R, t)
        g_ref = torch.func.grad(_half_cost_at)(zero, *args)
        H_ref = torch.func.hessian(_half_cost_at)(zero, *args)
        torch.testing.assert_close(g[b], g_ref, rtol=1e-12, atol=1e-12 * g_ref.abs().max().item())
        torch.testing.assert_close(H[b], H_ref, rtol=1e-12, atol=1e-12 * H_ref.abs().max().item())
        torch.testing.assert_close(cost[b], _residuals_at(zero, *args).square().sum(), rtol=1e-13, atol=0)
        # the residual term matters here: Gauss-Newton alone is far from the Hessian
        assert (A[b] - H_ref).abs().max() > 1e-2 * H_ref.abs().max()
        J = torch.func.jacrev(_residuals_at)(zero, *args)
        torch.testing.assert_close(A[b], J.T @ J, rtol=1e-12, atol=1e-12 * A[b].abs().max().item())


def test_weighted_cost_matches_the_camera_projection_at_several_poses_per_problem():
    x3d, x2d, w, K, R, t = _general_problem()
    problem = planar(PnPProblem(x3d, x2d, w, K))
    expected = (w * (project_points(x3d, K, R, t) - x2d)).square().sum((1, 2))
    torch.testing.assert_close(weighted_cost(problem, pose_matrix(R, t)), expected, rtol=1e-13, atol=0)
    shifted = t + torch.tensor([0.01, 0.0, 0.1], dtype=F64)
    candidates = weighted_cost(problem, pose_matrix(torch.stack([R, R], 1), torch.stack([t, shifted], 1)))  # (B, 2)
    torch.testing.assert_close(candidates[:, 0], expected, rtol=1e-13, atol=0)
    torch.testing.assert_close(candidates[:, 1], weighted_cost(problem, pose_matrix(R, shifted)), rtol=1e-13, atol=0)


def test_weighted_cost_without_gradient_computes_in_place_the_same_values_and_leaves_the_inputs_alone():
    x3d, x2d, w, K, R, t = _general_problem()
    problem = planar(PnPProblem(x3d, x2d, w, K))
    poses = pose_matrix(torch.stack([R, R], 1), torch.stack([t, t + torch.tensor([0.0, 0.0, -5.0], dtype=F64)], 1))
    inputs = [v.clone() for v in (*problem, poses)]
    graded = poses.clone().requires_grad_()
    with_grad = weighted_cost(problem, graded)
    torch.testing.assert_close(weighted_cost(problem, poses), with_grad.detach(), rtol=1e-14, atol=0)
    assert torch.isinf(with_grad[:, 1]).all()  # every point behind the camera in the second pose
    for before, after in zip(inputs, (*problem, poses)):
        assert torch.equal(before, after)
    with_grad[:, 0].sum().backward()  # the differentiable path's gradient is the camera projection's
    reference = graded.detach()[:, 0].requires_grad_()
    (w * (project_points(x3d, K, reference[..., :3], reference[..., 3]) - x2d)).square().sum().backward()
    torch.testing.assert_close(graded.grad[:, 0], reference.grad, rtol=1e-10, atol=0)


def test_weighted_cost_is_infinite_when_a_weighted_point_is_behind_the_camera():
    x3d = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, -2.0], [0.0, 0.0, -1.0]]], dtype=F64)
    K, R = torch.eye(3, dtype=F64)[None], torch.eye(3, dtype=F64)[None]
    t = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)  # depths 1, -1 and exactly 0
    x2d = torch.zeros(1, 3, 2, dtype=F64)
    w = torch.ones(1, 3, 2, dtype=F64)
    for weights in (w, w * torch.tensor([1.0, 0.0, 1.0], dtype=F64)[:, None]):
        problem = planar(PnPProblem(x3d, x2d, weights, K))
        assert torch.isinf(weighted_cost(problem, pose_matrix(R, t))).all()
        assert torch.isinf(weighted_cost(problem, pose_matrix(R, t).requires_grad_())).all()
        assert torch.isinf(weighted_cost(problem, pose_matrix(R, torch.full_like(t, float("nan"))))).all()
        assert torch.isinf(quadratic_model(problem, pose_matrix(R, t)).cost).all()
    w[:, 1:] = 0  # the points behind no longer count, and nothing is NaN
    model = quadratic_model(planar(PnPProblem(x3d, x2d, w, K)), pose_matrix(R, t))
    assert model.cost.item() == 0.0 and all(torch.isfinite(v).all() for v in model)
    assert weighted_cost(planar(PnPProblem(x3d, x2d, w, K)), pose_matrix(R, t)).item() == 0.0


def test_retract_is_the_cayley_left_update_of_the_camera_points():
    x3d, _, _, _, R, t = _general_problem()
    xi = torch.tensor([[0.1, -0.2, 0.3, 0.01, 0.02, -0.03]], dtype=F64).expand(3, 6)
    moved = retract(pose_matrix(R, t), xi)
    R2, t2 = moved[..., :3], moved[..., 3]
    dR = _cayley(xi[0, :3])
    p = x3d @ R.transpose(1, 2) + t[:, None]
    torch.testing.assert_close(x3d @ R2.transpose(1, 2) + t2[:, None], p @ dR.T + xi[:, None, 3:])
    torch.testing.assert_close(R2 @ R2.transpose(1, 2), torch.eye(3, dtype=F64).expand(3, 3, 3))
    # equal to the exponential map up to second order: the difference shrinks 8x per halving
    omega = torch.tensor([0.3, -0.2, 0.4], dtype=F64)
    identity = torch.eye(3, 4, dtype=F64)[None]
    gaps = []
    for scale in (1e-2, 5e-3):
        rotation = retract(identity, torch.cat([scale * omega, torch.zeros(3, dtype=F64)])[None])[0, :, :3]
        gaps.append((rotation - axis_angle_to_rotation_matrix(scale * omega)).abs().max().item())
    assert 7.5 < gaps[0] / gaps[1] < 8.5, gaps


@pytest.mark.parametrize("points", [5, 8, 80])
@pytest.mark.parametrize("planar", [False, True])
def test_epnp_recovers_the_pose_from_noise_free_points(points, planar):
    P = random_pnp_problems(64, keypoints=points, noise_px=0.0)
    x3d = P.x3d.clone()
    if planar:
        x3d[..., 2] = 0
    x2d = project_points(x3d, P.K, P.R, P.t)
    w = P.weight[..., None].expand(-1, -1, 2)
    R, t = weighted_epnp(x3d, x2d, w, P.K)
    tol = 1e-6 if planar else 1e-9
    torch.testing.assert_close(R, P.R, rtol=0, atol=tol)
    torch.testing.assert_close(t, P.t, rtol=0, atol=tol)


def test_epnp_ignores_zero_weight_outliers():
    P = random_pnp_problems(16, keypoints=10, noise_px=0.0)
    x2d = P.x2d.clone()
    x2d[:, :3] += 200.0  # gross outliers ...
    w = P.weight[..., None].expand(-1, -1, 2).clone()
    w[:, :3] = 0  # ... that carry no weight
    R, t = weighted_epnp(P.x3d, x2d, w, P.K)
    torch.testing.assert_close(R, P.R, rtol=0, atol=1e-9)
    torch.testing.assert_close(t, P.t, rtol=0, atol=1e-9)

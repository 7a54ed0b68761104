"""Forward behaviour of the weighted PnP layer: known answers, invariances, OpenCV agreement."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from e2e_segpose.layers import BACKENDS, PnPResult, WeightedPnP, weighted_pnp
from e2e_segpose.layers.camera import project_points
from e2e_segpose.layers.lm import levenberg_marquardt, solve_native
from e2e_segpose.layers.reprojection import planar, pose_matrix, quadratic_model, weighted_cost
from e2e_segpose.layers.so3 import axis_angle_to_rotation_matrix
from e2e_segpose.layers.synthetic import random_pnp_problems
from e2e_segpose.layers.types import PnPProblem

F64 = torch.float64


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("keypoints,candidates", [(5, 1), (8, 1), (8, 10), (50, 1)])
def test_known_pose_is_recovered_from_noise_free_points(dtype, keypoints, candidates):
    P = random_pnp_problems(32, keypoints=keypoints, candidates=candidates, noise_px=0.0, dtype=dtype)
    res = weighted_pnp(P.x3d, P.x2d, P.weight, P.K)
    assert isinstance(res, PnPResult) and res.converged.all()
    atol = 1e-10 if dtype == torch.float64 else 2e-4
    torch.testing.assert_close(res.R, P.R, rtol=0, atol=atol)
    torch.testing.assert_close(res.t, P.t, rtol=0, atol=atol)
    assert res.cost.max() < (1e-16 if dtype == torch.float64 else 1e-4) * P.x3d.shape[1]


def test_noisy_solution_is_a_stationary_minimum_near_the_truth():
    P = random_pnp_problems(64, keypoints=8, candidates=10, noise_px=1.0)
    res = weighted_pnp(P.x3d, P.x2d, P.weight, P.K)
    assert res.converged.all()
    assert (res.R - P.R).abs().amax() < 0.1 and (res.t - P.t).abs().amax() < 0.05
    # any small perturbation of the solution raises the cost
    w = P.weight[..., None].expand(-1, -1, 2)
    g = torch.Generator().manual_seed(1)
    for _ in range(5):
        xi = 1e-4 * torch.randn(64, 6, generator=g, dtype=F64)
        dR = axis_angle_to_rotation_matrix(xi[:, :3])
        t2 = (dR @ res.t[..., None]).squeeze(-1) + 0.1 * xi[:, 3:]
        assert (weighted_cost(planar(PnPProblem(P.x3d, P.x2d, w, P.K)), pose_matrix(dR @ res.R, t2)) > res.cost).all()


def test_global_weight_scale_leaves_the_pose_unchanged():
    P = random_pnp_problems(16, keypoints=8, candidates=10, noise_px=2.0)
    base = weighted_pnp(P.x3d, P.x2d, P.weight, P.K)
    scale = torch.tensor([1e-3, 0.5, 7.0, 1e3], dtype=F64).repeat(4)
    scaled = weighted_pnp(P.x3d, P.x2d, P.weight * scale[:, None], P.K)
    assert base.converged.all() and scaled.converged.all()
    torch.testing.assert_close(scaled.R, base.R, rtol=0, atol=1e-9)
    torch.testing.assert_close(scaled.t, base.t, rtol=0, atol=1e-9)
    torch.testing.assert_close(scaled.cost, base.cost * scale**2, rtol=1e-8, atol=0)
    torch.testing.assert_close(scaled.covariance, base.covariance, rtol=1e-6, atol=1e-18)


def test_per_coordinate_weights_and_shared_camera_match_the_expanded_forms():
    P = random_pnp_problems(8, keypoints=10, noise_px=1.0)
    a = weighted_pnp(P.x3d, P.x2d, P.weight, P.K)
    b = weighted_pnp(P.x3d, P.x2d, P.weight[..., None].expand(-1, -1, 2), P.K[0])
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y)


def test_weights_select_the_inliers():
    """Gross outliers with zero weight do not change the solution of the inliers."""
    P = random_pnp_problems(8, keypoints=12, noise_px=0.5)
    clean = weighted_pnp(P.x3d[:, 4:], P.x2d[:, 4:], P.weight[:, 4:], P.K)
    x2d = P.x2d.clone()
    x2d[:, :4] += 300.0
    w = P.weight.clone()
    w[:, :4] = 0
    dirty = weighted_pnp(P.x3d, x2d, w, P.K)
    torch.testing.assert_close(dirty.R, clean.R, rtol=0, atol=1e-9)
    torch.testing.assert_close(dirty.cost, clean.cost, rtol=1e-9, atol=0)


def test_given_initial_pose_is_used_and_refined():
    P = random_pnp_problems(8, keypoints=8, noise_px=0.0)
    xi = torch.full((8, 3), 0.05, dtype=F64)
    R0 = axis_angle_to_rotation_matrix(xi) @ P.R
    res = weighted_pnp(P.x3d, P.x2d, P.weight, P.K, R0, P.t + 0.02)
    assert res.converged.all()
    torch.testing.assert_close(res.R, P.R, rtol=0, atol=1e-10)


def test_general_camera_with_skew():
    P = random_pnp_problems(8, keypoints=10, noise_px=0.0)
    K = P.K.clone()
    K[:, 0, 1] = 3.0
    x2d = project_points(P.x3d, K, P.R, P.t)
    res = weighted_pnp(P.x3d, x2d, P.weight, K)
    assert res.converged.all()
    torch.testing.assert_close(res.R, P.R, rtol=0, atol=1e-10)


def test_covariance_is_the_scaled_inverse_gauss_newton_hessian():
    P = random_pnp_problems(3, keypoints=8, noise_px=1.5)
    res = weighted_pnp(P.x3d, P.x2d, P.weight, P.K)
    for b in range(3):

        def residuals(xi: torch.Tensor, b: int = b) -> torch.Tensor:
            dR = axis_angle_to_rotation_matrix(xi[:3])
            uv = project_points(P.x3d[b], P.K[b], dR @ res.R[b], dR @ res.t[b] + xi[3:])
            return (P.weight[b, :, None] * (uv - P.x2d[b])).flatten()

        J = torch.func.jacrev(residuals)(torch.zeros(6, dtype=F64))
        sigma2 = residuals(torch.zeros(6, dtype=F64)).square().sum() / (2 * 8 - 6)
        expected = sigma2 * torch.linalg.inv(J.T @ J)
        # the layer takes A at the solver's pose, one Newton step from the returned one (a step
        # of up to ~sqrt(eps)): compare in units of the standard deviations
        std = expected.diagonal().sqrt()
        unit = std[:, None] * std
        torch.testing.assert_close(res.covariance[b] / unit, expected / unit, rtol=0, atol=1e-7)
        assert torch.linalg.eigvalsh(res.covariance[b]).min() > 0


def _opencv_pose(x3d: np.ndarray, x2d: np.ndarray, K: np.ndarray, guess=None) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.solvePnP(SOLVEPNP_ITERATIVE)`` in float64, from its own start or from ``guess = (R, t)``."""
    if guess is None:
        ok, rvec, tvec = cv2.solvePnP(x3d, x2d, K, None, flags=cv2.SOLVEPNP_ITERATIVE)
    else:
        rvec0, tvec0 = cv2.Rodrigues(guess[0])[0], guess[1].reshape(3, 1).copy()
        ok, rvec, tvec = cv2.solvePnP(x3d, x2d, K, None, rvec0, tvec0, True, flags=cv2.SOLVEPNP_ITERATIVE)
    assert ok
    return cv2.Rodrigues(rvec)[0], tvec.ravel()


def _opencv_costs(P, guess_R=None, guess_t=None) -> torch.Tensor:
    poses = []
    for b in range(P.x3d.shape[0]):
        guess = None if guess_R is None else (guess_R[b].numpy(), guess_t[b].numpy())
        poses.append(_opencv_pose(P.x3d[b].numpy(), P.x2d[b].numpy(), P.K[b].numpy(), guess))
    R = torch.from_numpy(np.stack([p[0] for p in poses]))
    t = torch.from_numpy(np.stack([p[1] for p in poses]))
    ones = torch.ones_like(P.x2d)
    return weighted_cost(planar(PnPProblem(P.x3d, P.x2d, ones, P.K)), pose_matrix(R, t))


@pytest.mark.parametrize("keypoints,candidates,noise", [(8, 10, 1.0), (8, 10, 3.0), (20, 1, 1.0), (40, 1, 2.0)])
def test_forward_matches_opencv_iterative_from_its_own_start(keypoints, candidates, noise):
    P = random_pnp_problems(100, keypoints=keypoints, candidates=candidates, noise_px=noise)
    res = weighted_pnp(P.x3d, P.x2d, torch.ones_like(P.weight), P.K)
    assert res.converged.all()
    reference = _opencv_costs(P)
    assert (res.cost <= reference * (1 + 1e-6)).all(), (res.cost / reference - 1).max()


def test_forward_matches_opencv_iterative_from_the_same_start(rng):
    """Few noisy points (several local minima): both refine the same start; ours ends no higher."""
    P = random_pnp_problems(100, keypoints=6, noise_px=2.0)
    ones = torch.ones_like(P.weight)
    xi = 0.05 * torch.from_numpy(rng.standard_normal((100, 3)))
    R0, t0 = axis_angle_to_rotation_matrix(xi) @ P.R, P.t + 0.01
    res = weighted_pnp(P.x3d, P.x2d, ones, P.K, R0, t0)
    assert res.converged.all()
    reference = _opencv_costs(P, R0, t0)
    assert (res.cost <= reference * (1 + 1e-6)).all(), (res.cost / reference - 1).max()


def test_module_and_function_agree_and_options_are_checked():
    P = random_pnp_problems(4, keypoints=8, noise_px=1.0)
    layer = WeightedPnP(max_iters=30, tol=1e-9)
    assert "max_iters=30" in repr(layer)
    a = layer(P.x3d, P.x2d, P.weight, P.K)
    b = weighted_pnp(P.x3d, P.x2d, P.weight, P.K, max_iters=30, tol=1e-9)
    torch.testing.assert_close(a.R, b.R)
    bad_options = [
        ({"backend": "ceres"}, "backend"),
        ({"backward": "adjoint"}, "backward"),
        ({"max_iters": 0}, "max_iters"),
        ({"tol": -1.0}, "tol"),
    ]
    for kwargs, name in bad_options:
        with pytest.raises(ValueError, match=name):
            WeightedPnP(**kwargs)
        with pytest.raises(ValueError, match=name):
            weighted_pnp(P.x3d, P.x2d, P.weight, P.K, **kwargs)


def test_the_backend_is_looked_up_in_the_table(monkeypatch):
    P = random_pnp_problems(4, keypoints=8, noise_px=1.0)
    calls = []

    def recording(problem, R, t, active, options):
        calls.append((problem.weight.shape, options))
        return solve_native(problem, R, t, active, options)

    monkeypatch.setitem(BACKENDS, "native", recording)
    assert weighted_pnp(P.x3d, P.x2d, P.weight, P.K, max_iters=20).converged.all()
    assert calls == [((4, 8, 2), ("implicit", 20, 1e-10, "l2"))]


def test_a_backend_without_the_final_model_gets_the_same_checks_and_gradients(monkeypatch):
    """The layer evaluates the quadratic model itself when a backend (theseus) does not return it."""
    P = random_pnp_problems(4, keypoints=8, noise_px=2.0)
    inputs = [v.clone().requires_grad_() for v in (P.x3d, P.x2d, P.weight, P.K)]
    results, grads = [], []
    for keep in (True, False):
        solver = solve_native if keep else lambda *args: solve_native(*args)._replace(model=None)
        monkeypatch.setitem(BACKENDS, "native", solver)
        results.append(weighted_pnp(*inputs))
        grads.append(torch.autograd.grad(results[-1].R.sum() + results[-1].cost.sum(), inputs))
    assert results[0].converged.all()
    torch.testing.assert_close(tuple(results[0]), tuple(results[1]), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-9, atol=1e-12)


def test_float32_agrees_with_float64():
    P = random_pnp_problems(32, keypoints=8, candidates=10, noise_px=1.0)
    a = weighted_pnp(P.x3d, P.x2d, P.weight, P.K)
    b = weighted_pnp(*(v.float() for v in (P.x3d, P.x2d, P.weight, P.K)))
    assert b.R.dtype == torch.float32 and b.converged.all()
    torch.testing.assert_close(b.R.double(), a.R, rtol=0, atol=1e-3)
    torch.testing.assert_close(b.cost.double(), a.cost, rtol=1e-3, atol=0)


def test_reading_the_active_problems_less_often_changes_no_result():
    """The accelerator cadence (a host read every few iterations) gives the CPU's results, problem by problem."""
    P = random_pnp_problems(64, keypoints=8, candidates=10, noise_px=2.0)
    problem = planar(PnPProblem(P.x3d, P.x2d, P.weight[..., None].expand(-1, -1, 2), P.K))
    xi = 0.1 * torch.randn(64, 3, generator=torch.Generator().manual_seed(2), dtype=F64)
    start = pose_matrix(axis_angle_to_rotation_matrix(xi) @ P.R, P.t + 0.03)
    active = torch.ones(64, dtype=torch.bool)
    active[5] = False  # returned as it started
    with torch.no_grad():
        runs = [levenberg_marquardt(problem, start, active, 50, 1e-10, check_every=k) for k in (1, 4)]
    torch.testing.assert_close(tuple(runs[0]), tuple(runs[1]), rtol=0, atol=1e-12)
    torch.testing.assert_close(runs[0].model, quadratic_model(problem, runs[0].pose), rtol=1e-12, atol=1e-9)
    assert runs[0].converged.sum() == 63 and not runs[0].converged[5]
    assert torch.equal(runs[0].pose[5], start[5])


def test_a_first_call_under_inference_mode_leaves_the_layer_differentiable():
    """The layer's cached constants are plain tensors even when first made under ``torch.inference_mode``."""
    from e2e_segpose.layers import reprojection

    P = random_pnp_problems(2, keypoints=8, noise_px=1.0)
    reprojection._constants.cache_clear()
    with torch.inference_mode():
        assert weighted_pnp(P.x3d, P.x2d, P.weight, P.K).converged.all()
    x2d = P.x2d.clone().requires_grad_()
    (grad,) = torch.autograd.grad(weighted_pnp(P.x3d, x2d, P.weight, P.K).t.sum(), x2d)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0

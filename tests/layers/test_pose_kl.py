"""The pose-distribution loss: log-partition estimates against quadrature, gradients, invariances, degenerate input."""

from __future__ import annotations

import math

import pytest
import torch

from e2e_segpose.layers import RobustKernel, pose_energy, pose_kl_loss, weighted_pnp
from e2e_segpose.layers.pose_kl import gaussian_proposal, importance_log_partition, laplace_log_partition
from e2e_segpose.layers.so3 import axis_angle_to_rotation_matrix
from e2e_segpose.layers.synthetic import random_pnp_problems

F64 = torch.float64
TIGHT = {"tol": 1e-14, "max_iters": 100}


def _grid_log_partition(energy, half_width: float, points: int = 1201) -> float:
    """``log`` of the 2D integral of ``exp(-energy)`` over ``[-w, w]^2`` by the trapezoid rule."""
    axis = torch.linspace(-half_width, half_width, points, dtype=F64)
    x, y = torch.meshgrid(axis, axis, indexing="ij")
    values = torch.exp(-energy(torch.stack([x, y], -1)))
    step = axis[1] - axis[0]
    return math.log(torch.trapezoid(torch.trapezoid(values, dx=step), dx=step).item())


PRECISION = torch.tensor([[4.0, 1.0], [1.0, 2.0]], dtype=F64)


def _quadratic(x: torch.Tensor) -> torch.Tensor:
    return 0.7 + 0.5 * torch.einsum("...i,ij,...j->...", x, PRECISION, x)


def _skewed(x: torch.Tensor) -> torch.Tensor:
    """A quadratic bowl with a Cauchy bump and a cubic term: not Gaussian, still integrable."""
    return (
        _quadratic(x)
        + 0.8 * torch.log1p((x - torch.tensor([0.4, -0.3], dtype=F64)).square().sum(-1) / 0.2)
        + 0.1 * x[..., 0] ** 3 * torch.exp(-x.square().sum(-1))
    )


def test_laplace_is_exact_for_a_gaussian_and_importance_sampling_matches_quadrature():
    reference = _grid_log_partition(_quadratic, 6.0)
    laplace = laplace_log_partition(torch.tensor([0.7], dtype=F64), PRECISION[None])
    assert laplace.item() == pytest.approx(reference, abs=1e-9)
    generator = torch.Generator().manual_seed(0)
    for energy in (_quadratic, _skewed):
        xi, log_q = gaussian_proposal(PRECISION[None], 40000, spread=1.5, generator=generator)
        estimate = importance_log_partition(energy(xi), log_q).item()
        assert estimate == pytest.approx(_grid_log_partition(energy, 6.0), abs=0.02), energy.__name__
    # the skewed energy's Laplace estimate is off: the test can tell the two apart
    assert (
        abs(_grid_log_partition(_skewed, 6.0) - laplace_log_partition(torch.tensor([0.7]), PRECISION[None]).item())
        > 0.3
    )


def test_gaussian_proposal_has_the_asked_covariance_and_density():
    generator = torch.Generator().manual_seed(1)
    xi, log_q = gaussian_proposal(PRECISION[None], 100000, spread=2.0, generator=generator)
    covariance = (xi[0].T @ xi[0]) / xi.shape[1]
    torch.testing.assert_close(covariance, 4.0 * torch.linalg.inv(PRECISION), rtol=0.03, atol=0.01)
    density = torch.distributions.MultivariateNormal(torch.zeros(2, dtype=F64), 4.0 * torch.linalg.inv(PRECISION))
    torch.testing.assert_close(log_q[0, :100], density.log_prob(xi[0, :100]), rtol=1e-12, atol=1e-12)


def _solved(seed: int = 0, noise: float = 1.0, batch: int = 3):
    P = random_pnp_problems(batch, keypoints=10, noise_px=noise, seed=seed)
    result = weighted_pnp(P.x3d, P.x2d, P.weight, P.K, P.R, P.t, **TIGHT)
    assert result.converged.all()
    return P, result


def test_monte_carlo_and_laplace_agree_where_the_pose_posterior_is_gaussian():
    """Ten points at 1 px, weights ~1: the posterior is nearly Gaussian at the mode."""
    P, result = _solved()
    args = (P.x3d, P.x2d, P.weight, P.K, P.R, P.t, result.R, result.t)
    laplace = pose_kl_loss(*args, method="laplace")
    mc = pose_kl_loss(*args, method="mc", samples=4000, generator=torch.Generator().manual_seed(0))
    assert laplace.valid.all() and mc.valid.all()
    torch.testing.assert_close(mc.log_partition, laplace.log_partition, rtol=0, atol=0.05)
    torch.testing.assert_close(
        mc.target_energy, pose_energy(P.x3d, P.x2d, P.weight, P.K, P.R, P.t), rtol=1e-12, atol=0
    )
    torch.testing.assert_close(laplace.loss, laplace.target_energy + laplace.log_partition)
    # the true pose is a likely one: its loss is near the Gaussian's expected -log p (3 + log Z at the mode)
    assert (laplace.target_energy - result.cost / 2 < 20).all()


def test_laplace_loss_under_a_common_weight_scale_follows_the_closed_form():
    P, result = _solved(seed=2)
    base = pose_kl_loss(P.x3d, P.x2d, P.weight, P.K, P.R, P.t, result.R, result.t, method="laplace")
    alpha = 3.0
    scaled = pose_kl_loss(P.x3d, P.x2d, alpha * P.weight, P.K, P.R, P.t, result.R, result.t, method="laplace")
    # f scales by alpha^2, log det A by 12 log alpha; the mode f* = cost / 2 does not move
    mode = result.cost / 2
    expected = alpha**2 * (base.target_energy - mode) + base.log_partition + mode - 6 * math.log(alpha)
    torch.testing.assert_close(scaled.loss, expected, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("method", ["mc", "laplace"])
def test_a_concentration_under_least_squares_is_the_weights_scaled_by_its_square_root(method):
    P, result = _solved(seed=3)
    s = torch.tensor([0.5, 2.0, 7.0], dtype=F64)
    draws = {"method": method, "samples": 64}
    args = (P.x3d, P.x2d)
    rest = (P.K, P.R, P.t, result.R, result.t)
    concentrated = pose_kl_loss(
        *args, P.weight, *rest, concentration=s, generator=torch.Generator().manual_seed(4), **draws
    )
    scaled = pose_kl_loss(
        *args,
        P.weight * s.sqrt().view(-1, *(1,) * (P.weight.dim() - 1)),
        *rest,
        generator=torch.Generator().manual_seed(4),
        **draws,
    )
    assert concentrated.valid.all()
    torch.testing.assert_close(concentrated.loss, scaled.loss, rtol=1e-10, atol=1e-10)


def test_a_concentration_under_a_robust_kernel_follows_the_laplace_closed_form_and_its_derivative():
    """``s f``: the target energy scales by s, ``log Z_s = log Z_1 + (1 - s) f* - 3 log s``; d loss / ds from it."""
    robust = RobustKernel("cauchy", 1.5)
    P, _ = _solved(seed=5, noise=2.0)
    result = weighted_pnp(P.x3d, P.x2d, P.weight, P.K, P.R, P.t, robust=robust, **TIGHT)
    assert result.converged.all()
    args = (P.x3d, P.x2d, P.weight, P.K, P.R, P.t, result.R, result.t)
    base = pose_kl_loss(*args, method="laplace", robust=robust)
    s = torch.tensor([0.5, 2.0, 7.0], dtype=F64, requires_grad=True)
    concentrated = pose_kl_loss(*args, method="laplace", robust=robust, concentration=s)
    mode = pose_energy(P.x3d, P.x2d, P.weight, P.K, result.R, result.t, robust=robust)
    s0 = s.detach()
    torch.testing.assert_close(concentrated.target_energy, s0 * base.target_energy)
    torch.testing.assert_close(concentrated.log_partition, base.log_partition + (1 - s0) * mode - 3 * torch.log(s0))
    (grad,) = torch.autograd.grad(concentrated.loss.sum(), s)
    torch.testing.assert_close(grad, base.target_energy - mode - 3 / s0)
    with pytest.raises(ValueError, match="concentration must be finite and positive"):
        pose_kl_loss(*args, method="laplace", concentration=torch.tensor([1.0, 0.0, 1.0], dtype=F64))
    with pytest.raises(ValueError, match="concentration must have shape"):
        pose_kl_loss(*args, method="laplace", concentration=torch.ones(2, dtype=F64))


@pytest.mark.parametrize("method", ["mc", "laplace"])
def test_the_loss_does_not_depend_on_the_object_frame_or_the_order_of_the_points(method):
    P, result = _solved(seed=3)
    args = (P.x3d, P.x2d, P.weight, P.K, P.R, P.t, result.R, result.t)
    kw = {"method": method, "samples": 256, "robust": RobustKernel("cauchy", 2.0)}
    base = pose_kl_loss(*args, **kw, generator=torch.Generator().manual_seed(0))
    Q = axis_angle_to_rotation_matrix(torch.tensor([0.3, -0.2, 0.5], dtype=F64))
    s = torch.tensor([0.02, -0.01, 0.03], dtype=F64)
    moved = (P.x3d @ Q.T + s, P.x2d, P.weight, P.K)
    poses = (P.R @ Q.T, P.t - (P.R @ Q.T) @ s, result.R @ Q.T, result.t - (result.R @ Q.T) @ s)
    framed = pose_kl_loss(*moved, *poses, **kw, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(framed.loss, base.loss, rtol=1e-9, atol=1e-9)
    order = torch.randperm(10, generator=torch.Generator().manual_seed(1))
    shuffled = (P.x3d[:, order], P.x2d[:, order], P.weight[:, order], P.K, P.R, P.t, result.R, result.t)
    permuted = pose_kl_loss(*shuffled, **kw, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(permuted.loss, base.loss, rtol=1e-9, atol=1e-9)


def _central_difference(loss_of, inputs, k, direction, h):
    values = []
    for sign in (1.0, -1.0):
        args = [v.detach().clone() for v in inputs]
        args[k] = args[k] + sign * h * direction
        values.append(loss_of(*args).item())
    return (values[0] - values[1]) / (2 * h)


@pytest.mark.parametrize(
    "robust",
    [None, RobustKernel("cauchy", 2.0), RobustKernel("huber", 0.05, adaptive=True)],
    ids=["l2", "cauchy", "huber-adaptive"],
)
def test_monte_carlo_gradients_match_finite_differences_with_the_proposal_held(robust):
    P, result = _solved(seed=4, noise=2.0, batch=2)
    covariance = 4.0 * result.covariance  # any fixed proposal

    def loss_of(x2d, weight):
        kl = pose_kl_loss(
            P.x3d,
            x2d,
            weight,
            P.K,
            P.R,
            P.t,
            result.R,
            result.t,
            robust=robust,
            samples=128,
            covariance=covariance,
            generator=torch.Generator().manual_seed(5),
        )
        assert kl.valid.all()
        return kl.loss.sum()

    inputs = [P.x2d.clone().requires_grad_(), P.weight.clone().requires_grad_()]
    assert torch.autograd.gradcheck(loss_of, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_laplace_gradients_through_the_solved_pose_match_finite_differences_of_resolved_problems():
    P, _ = _solved(seed=6, noise=2.0, batch=2)
    robust = RobustKernel("cauchy", 2.0)

    def loss_of(x2d, weight):
        solved = weighted_pnp(P.x3d, x2d, weight, P.K, P.R, P.t, robust=robust, **TIGHT)
        assert solved.converged.all()
        return pose_kl_loss(
            P.x3d, x2d, weight, P.K, P.R, P.t, solved.R, solved.t, robust=robust, method="laplace"
        ).loss.sum()

    inputs = [P.x2d.clone().requires_grad_(), P.weight.clone().requires_grad_()]
    grads = torch.autograd.grad(loss_of(*inputs), inputs)
    g = torch.Generator().manual_seed(7)
    for k in range(2):
        direction = torch.randn(inputs[k].shape, generator=g, dtype=F64)
        numeric = _central_difference(loss_of, inputs, k, direction, 1e-6)
        analytic = (grads[k] * direction).sum().item()
        assert abs(numeric - analytic) <= 1e-5 * abs(analytic) + 1e-7, (k, numeric, analytic)


@pytest.mark.parametrize("method", ["mc", "laplace"])
def test_degenerate_problems_give_zero_loss_and_zero_finite_gradients(method):
    P, result = _solved(seed=8, batch=3)
    weight = P.weight.clone()
    weight[1, 2:] = 0.0  # two weighted points, four residuals: the Gauss-Newton matrix is singular
    t_gt = P.t.clone()
    t_gt[2, 2] = -1.0  # the true pose behind the camera
    inputs = [P.x2d.clone().requires_grad_(), weight.requires_grad_()]
    kl = pose_kl_loss(
        P.x3d,
        *inputs,
        P.K,
        P.R,
        t_gt,
        result.R,
        result.t,
        method=method,
        samples=64,
        robust=RobustKernel("huber", 0.05, adaptive=True),
        generator=torch.Generator().manual_seed(0),
    )
    assert kl.valid.tolist() == [True, False, False]
    assert (kl.loss[1:] == 0).all() and torch.isfinite(kl.loss).all()
    grads = torch.autograd.grad(kl.loss.sum(), inputs)
    for grad in grads:
        assert torch.isfinite(grad).all() and (grad[1:] == 0).all() and grad[0].abs().sum() > 0
    with pytest.raises(ValueError, match="method"):
        pose_kl_loss(P.x3d, P.x2d, P.weight, P.K, P.R, P.t, result.R, result.t, method="exact")
    with pytest.raises(ValueError, match="samples"):
        pose_kl_loss(P.x3d, P.x2d, P.weight, P.K, P.R, P.t, result.R, result.t, samples=0)
    with pytest.raises(ValueError, match="R_gt"):
        pose_kl_loss(P.x3d, P.x2d, P.weight, P.K, P.R[:2], P.t, result.R, result.t)

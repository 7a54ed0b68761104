"""``backend="theseus"``: an independent solver of the same problem (skipped without theseus)."""

from __future__ import annotations

import pytest
import torch

from e2e_segpose.layers import weighted_pnp
from e2e_segpose.layers.synthetic import random_pnp_problems

th = pytest.importorskip("theseus", reason="theseus-ai is an optional extra (see docs/pnp.md)")

NAMES = ("x3d", "x2d", "weight", "K")


def _probe(result, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    gR = torch.randn(result.R.shape, generator=g, dtype=result.R.dtype)
    gt = torch.randn(result.t.shape, generator=g, dtype=result.t.dtype)
    return (result.R * gR).sum() + (result.t * gt).sum()


def _gradients(P, **options) -> tuple[torch.Tensor, ...]:
    inputs = [v.clone().requires_grad_() for v in (P.x3d, P.x2d, P.weight, P.K)]
    result = weighted_pnp(*inputs, max_iters=100, **options)
    assert result.converged.all()
    return torch.autograd.grad(_probe(result), inputs)


def test_theseus_forward_agrees_with_native():
    P = random_pnp_problems(16, keypoints=8, candidates=10, noise_px=2.0)
    native = weighted_pnp(P.x3d, P.x2d, P.weight, P.K)
    reference = weighted_pnp(P.x3d, P.x2d, P.weight, P.K, backend="theseus", tol=1e-12, max_iters=100)
    assert native.converged.all() and reference.converged.all()
    torch.testing.assert_close(native.cost, reference.cost, rtol=1e-9, atol=0)
    torch.testing.assert_close(native.R, reference.R, rtol=0, atol=1e-7)
    torch.testing.assert_close(native.t, reference.t, rtol=0, atol=1e-8)


def test_theseus_unrolled_gradients_agree_with_native_implicit():
    P = random_pnp_problems(4, keypoints=8, noise_px=3.0)
    native = _gradients(P, tol=1e-14)
    reference = _gradients(P, backend="theseus", backward="unroll", tol=1e-12)
    for name, a, b in zip(NAMES, native, reference):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5 * a.abs().max().item(), msg=name)


def test_native_gradients_are_exact_where_theseus_implicit_is_gauss_newton():
    """On noisy 8-point problems, theseus' implicit mode (Gauss-Newton Hessian) is visibly off."""
    P = random_pnp_problems(4, keypoints=8, noise_px=3.0)
    exact = _gradients(P, tol=1e-14)
    approximate = _gradients(P, backend="theseus", tol=1e-12)
    relative = (approximate[1] - exact[1]).norm() / exact[1].norm()
    assert 1e-4 < relative < 0.5


def test_theseus_backend_flags_degenerate_problems_without_nan():
    P = random_pnp_problems(4, keypoints=8, noise_px=1.0)
    w = P.weight.clone()
    w[1] = 0
    inputs = [v.clone().requires_grad_() for v in (P.x3d, P.x2d, w, P.K)]
    result = weighted_pnp(*inputs, backend="theseus")
    assert result.converged.tolist() == [True, False, True, True]
    grads = torch.autograd.grad(result.R.sum() + result.t.sum(), inputs)
    for g in grads:
        assert torch.isfinite(g).all() and (g[1] == 0).all()

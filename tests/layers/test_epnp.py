"""Weighted EPnP (``layers/epnp.py``): its closed-form pieces, bad input, and the quality of the start."""

from __future__ import annotations

import pytest
import torch

from e2e_segpose.layers import weighted_pnp
from e2e_segpose.layers.camera import project_points
from e2e_segpose.layers.epnp import _eigh3, _eigvalsh3, _rotation, _solve_augmented, weighted_epnp
from e2e_segpose.layers.synthetic import random_pnp_problems

F64 = torch.float64


def _svd_rotation(F: torch.Tensor) -> torch.Tensor:
    """``U diag(1, 1, det(U V^T)) V^T`` ``(n, 3, 3)``: the rotation maximising ``tr(R^T F)``."""
    U, _, Vh = torch.linalg.svd(F)
    D = torch.ones(F.shape[0], 3, dtype=F.dtype)
    D[:, 2] = torch.det(U @ Vh)
    return U @ torch.diag_embed(D) @ Vh


def test_rotation_is_the_svd_procrustes_solution_for_any_sign_and_rank_two():
    g = torch.Generator().manual_seed(0)
    F = torch.randn(500, 3, 3, generator=g, dtype=F64)  # about half with det < 0
    F[:100, :, 2] = 0  # rank 2, as the cross-covariance of a planar problem
    Q = _rotation(F.permute(1, 2, 0)).permute(2, 0, 1)
    torch.testing.assert_close(Q, _svd_rotation(F), rtol=0, atol=1e-9)
    torch.testing.assert_close(Q @ Q.transpose(1, 2), torch.eye(3, dtype=F64).expand(500, 3, 3), rtol=0, atol=1e-12)


def test_closed_form_eigenvalues_and_solve_match_lapack():
    g = torch.Generator().manual_seed(1)
    A = torch.randn(50, 3, 3, generator=g, dtype=F64)
    A = A @ A.transpose(1, 2)
    torch.testing.assert_close(_eigvalsh3(A.permute(1, 2, 0)).T, torch.linalg.eigvalsh(A).flip(-1))
    S = torch.randn(50, 4, 4, generator=g, dtype=F64)
    S = S @ S.transpose(1, 2) + 0.1 * torch.eye(4, dtype=F64)
    b = torch.randn(50, 4, 2, generator=g, dtype=F64)
    x = _solve_augmented(torch.cat([S, b], -1).permute(1, 2, 0)).permute(2, 0, 1)
    torch.testing.assert_close(x, torch.linalg.solve(S, b))


def test_closed_form_eigenvectors_are_orthonormal_eigenpairs_even_for_repeated_eigenvalues():
    """``_eigh3`` against LAPACK on random covariances, and on the cases a cross product alone would fail."""
    g = torch.Generator().manual_seed(2)
    A = torch.randn(400, 3, 3, generator=g, dtype=F64)
    A = A @ A.transpose(1, 2)
    Q = torch.linalg.qr(torch.randn(100, 3, 3, generator=g, dtype=F64))[0]
    spectra = torch.tensor([[1.0, 1.0 + 1e-9, 1e-3], [2.0, 1e-8, 1e-8], [1.0, 0.5, 0.0], [3.0, 3.0, 3.0]], dtype=F64)
    rotated = Q[:, None] @ torch.diag_embed(spectra) @ Q[:, None].transpose(-1, -2)  # (100, 4, 3, 3)
    exact = torch.stack([2 * torch.eye(3, dtype=F64), torch.zeros(3, 3, dtype=F64), torch.diag(spectra[2])])
    A = torch.cat([A, rotated.flatten(0, 1), exact, 1e150 * A[:50], 1e-150 * A[:50]])
    values, vectors = (v.movedim(-1, 0) for v in _eigh3(A.permute(1, 2, 0)))  # (n, 3), (n, 3, 3)
    scale = torch.linalg.matrix_norm(A).clamp_min(1e-300)[:, None]
    torch.testing.assert_close(values / scale, torch.linalg.eigvalsh(A).flip(-1) / scale, rtol=0, atol=1e-14)
    eye = torch.eye(3, dtype=F64).expand_as(A)
    torch.testing.assert_close(vectors.transpose(1, 2) @ vectors, eye, rtol=0, atol=1e-14)
    residual = torch.linalg.vector_norm(A @ vectors - vectors * values[:, None], dim=1) / scale
    assert residual.max() < 1e-14


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_non_finite_problems_get_nan_poses_and_leave_the_others_unchanged(dtype):
    P = random_pnp_problems(6, keypoints=8, noise_px=1.0)
    x3d, x2d, w, K = (v.to(dtype) for v in (P.x3d, P.x2d, P.weight[..., None].expand(-1, -1, 2).clone(), P.K))
    R_clean, t_clean = weighted_epnp(x3d, x2d, w, K)
    x3d, x2d, w, K = (v.clone() for v in (x3d, x2d, w, K))
    x3d[1, 2, 0] = float("inf")
    x2d[2, 0, 1] = float("nan")
    w[3, 5, 0] = float("nan")
    K[4, 0, 0] = float("nan")
    R, t = weighted_epnp(x3d, x2d, w, K)
    bad = torch.tensor([False, True, True, True, True, False])
    assert torch.isnan(R[bad]).all() and torch.isnan(t[bad]).all()
    torch.testing.assert_close(R[~bad], R_clean[~bad], rtol=0, atol=0)
    torch.testing.assert_close(t[~bad], t_clean[~bad], rtol=0, atol=0)


@pytest.mark.parametrize("planar", [False, True])
def test_the_start_is_near_the_optimum_of_noisy_problems(planar):
    """B-10-like problems, 1 px noise: the start costs within 2 % of the optimum, its rotation within 1 degree."""
    P = random_pnp_problems(256, keypoints=8, candidates=10, noise_px=1.0, seed=5)
    x3d = P.x3d.clone()
    if planar:
        x3d[..., 2] = 0
    g = torch.Generator().manual_seed(6)
    x2d = project_points(x3d, P.K, P.R, P.t) + torch.randn(P.x2d.shape, generator=g, dtype=F64)
    R0, t0 = weighted_epnp(x3d, x2d, P.weight[..., None].expand(-1, -1, 2), P.K)
    optimum = weighted_pnp(x3d, x2d, P.weight, P.K, R0, t0)
    assert optimum.converged.all()

    def cost(R, t):
        return (P.weight[..., None] * (project_points(x3d, P.K, R, t) - x2d)).square().sum((1, 2))

    assert (cost(R0, t0) / optimum.cost).median() < 1.02
    cosine = ((R0.transpose(1, 2) @ optimum.R).diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2
    assert torch.rad2deg(torch.arccos(cosine.clamp(-1, 1))).quantile(0.9) < 1.0


def test_float32_inputs_give_the_float64_start_to_float32_accuracy():
    """The per-point sums run in the inputs' dtype; the small matrices after them in float64."""
    P = random_pnp_problems(256, keypoints=8, candidates=10, noise_px=1.0, seed=5)
    w = P.weight[..., None].expand(-1, -1, 2)
    R64, t64 = weighted_epnp(P.x3d, P.x2d, w, P.K)
    R32, t32 = weighted_epnp(*(v.float() for v in (P.x3d, P.x2d, w, P.K)))
    assert R32.dtype == t32.dtype == torch.float32
    gap_R = (R32.double() - R64).abs().amax((1, 2))
    gap_t = (t32.double() - t64).norm(dim=-1) / t64.norm(dim=-1)
    assert gap_R.median() < 1e-6 and gap_t.median() < 1e-6
    assert gap_R.max() < 1e-4 and gap_t.max() < 1e-4

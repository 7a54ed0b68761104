"""Random problems with known poses: reproducible from their seed, well formed."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from e2e_segpose.layers.camera import project_points
from e2e_segpose.layers.synthetic import LINEMOD_K, random_pnp_problems


def test_problems_are_reproducible_and_noise_free_ones_are_exact():
    P = random_pnp_problems(16, keypoints=5, candidates=4, noise_px=0.0, seed=3)
    again = random_pnp_problems(16, keypoints=5, candidates=4, noise_px=0.0, seed=3)
    other = random_pnp_problems(16, keypoints=5, candidates=4, noise_px=0.0, seed=4)
    assert all(torch.equal(a, b) for a, b in zip(P, again)) and not torch.equal(P.x3d, other.x3d)
    assert P.x3d.shape == (16, 20, 3) and P.weight.shape == (16, 20) and P.K.shape == (16, 3, 3)
    assert torch.equal(P.x3d[:, 0], P.x3d[:, 3]) and torch.equal(P.K[5], LINEMOD_K)
    torch.testing.assert_close(P.R @ P.R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(16, 3, 3))
    assert (torch.linalg.det(P.R) > 0).all() and (P.t[:, 2] >= 0.6).all() and (P.t[:, 2] <= 1.2).all()
    torch.testing.assert_close(P.x2d, project_points(P.x3d, P.K, P.R, P.t), rtol=0, atol=0)


def test_a_seed_that_is_not_an_int_raises_value_error():
    with pytest.raises(ValueError, match="^seed"):
        random_pnp_problems(2, seed=np.random.default_rng(0))

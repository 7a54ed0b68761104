"""Random PnP problems with known poses, for tests, benchmarks and examples."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from e2e_segpose.geometry import intrinsics_matrix, project_points, random_rotation

__all__ = ["PnPProblems", "random_pnp_problems", "LINEMOD_K"]

LINEMOD_K = intrinsics_matrix(572.4114, 573.57043, 325.2611, 242.04899)
"""The Occluded-LINEMOD camera ``(3, 3)``."""


class PnPProblems(NamedTuple):
    """A batch of problems and the poses that generated them.

    Attributes:
        x3d: ``(B, M, 3)``; x2d: ``(B, M, 2)`` (noisy projections); weight: ``(B, M)``;
        K: ``(B, 3, 3)``; R: ``(B, 3, 3)`` and t: ``(B, 3)``, the generating poses.
    """

    x3d: torch.Tensor
    x2d: torch.Tensor
    weight: torch.Tensor
    K: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor


def random_pnp_problems(
    rng: np.random.Generator,
    batch: int,
    keypoints: int = 8,
    candidates: int = 1,
    noise_px: float = 1.0,
    half_size: float = 0.08,
    dtype: torch.dtype = torch.float64,
) -> PnPProblems:
    """Random objects in front of the LINEMOD camera, observed with Gaussian pixel noise.

    Each problem has ``keypoints`` object points drawn in a cube of half side ``half_size``
    metres, each observed ``candidates`` times with independent noise (as the paper's B-n
    fusion keeps n predictions per keypoint), so ``M = keypoints * candidates``. Rotations are
    uniform, translations put the object 0.6 to 1.2 m away within the field of view, and
    weights are uniform in [0.5, 1.5].
    """
    R = np.array([random_rotation(rng) for _ in range(batch)]).reshape(batch, 3, 3)
    t = np.stack([rng.uniform(-0.1, 0.1, batch), rng.uniform(-0.08, 0.08, batch), rng.uniform(0.6, 1.2, batch)], -1)
    X = np.repeat(rng.uniform(-half_size, half_size, (batch, keypoints, 3)), candidates, axis=1)
    K = np.broadcast_to(LINEMOD_K, (batch, 3, 3))
    x = project_points(X, K, R, t) + noise_px * rng.standard_normal((batch, keypoints * candidates, 2))
    w = rng.uniform(0.5, 1.5, (batch, keypoints * candidates))
    return PnPProblems(*(torch.tensor(np.array(a), dtype=dtype) for a in (X, x, w, K, R, t)))

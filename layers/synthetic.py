"""Random PnP problems with known poses, for tests, benchmarks and examples."""

from __future__ import annotations

from typing import NamedTuple

import torch

from .camera import project_points
from .so3 import axis_angle_to_rotation_matrix

__all__ = ["SyntheticProblems", "random_pnp_problems", "LINEMOD_K"]

LINEMOD_K = torch.tensor(
    [[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]], dtype=torch.float64
)
"""The Occluded-LINEMOD camera ``(3, 3)``."""


class SyntheticProblems(NamedTuple):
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


def _random_rotations(generator: torch.Generator, batch: int) -> torch.Tensor:
    """Rotations ``(batch, 3, 3)`` float64 drawn uniformly from SO(3) (unit quaternions from a 4D Gaussian)."""
    q = torch.randn(batch, 4, generator=generator, dtype=torch.float64)
    v = q[:, 1:]
    s = v.norm(dim=-1, keepdim=True)
    return axis_angle_to_rotation_matrix(2 * torch.atan2(s, q[:, :1]) * v / s)


def random_pnp_problems(
    batch: int,
    keypoints: int = 8,
    candidates: int = 1,
    noise_px: float = 1.0,
    half_size: float = 0.08,
    dtype: torch.dtype = torch.float64,
    seed: int = 0,
) -> SyntheticProblems:
    """Random objects in front of the LINEMOD camera, observed with Gaussian pixel noise.

    Each problem has ``keypoints`` object points drawn in a cube of half side ``half_size``
    metres, each observed ``candidates`` times with independent noise (as the paper's B-n
    fusion keeps n predictions per keypoint), so ``M = keypoints * candidates``. Rotations are
    uniform, translations put the object 0.6 to 1.2 m away within the field of view, and
    weights are uniform in [0.5, 1.5]. Everything is drawn in float64 from a CPU
    ``torch.Generator`` seeded with ``seed`` (the same arguments give the same problems), then
    cast to ``dtype``.

    Raises:
        ValueError: when ``seed`` is not an int.
    """
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an int, got {type(seed).__name__}")
    generator = torch.Generator().manual_seed(seed)

    def uniform(low: float, high: float, *shape: int) -> torch.Tensor:
        return low + (high - low) * torch.rand(shape, generator=generator, dtype=torch.float64)

    M = keypoints * candidates
    R = _random_rotations(generator, batch)
    t = torch.stack([uniform(-0.1, 0.1, batch), uniform(-0.08, 0.08, batch), uniform(0.6, 1.2, batch)], -1)
    X = uniform(-half_size, half_size, batch, keypoints, 3).repeat_interleave(candidates, dim=1)
    K = LINEMOD_K.expand(batch, 3, 3).clone()
    x = project_points(X, K, R, t) + noise_px * torch.randn(batch, M, 2, generator=generator, dtype=torch.float64)
    w = uniform(0.5, 1.5, batch, M)
    return SyntheticProblems(*(a.to(dtype) for a in (X, x, w, K, R, t)))

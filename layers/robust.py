"""Robust kernels of the weighted PnP: Huber and Cauchy costs of each point's weighted residual.

With a kernel the layer minimises ``sum_m rho_delta(s_m)`` instead of ``sum_m s_m``, where
``s_m = sum_c w_mc^2 r_mc^2`` is the squared weighted residual of correspondence ``m``:

    huber   rho_delta(s) = s                          for s <= delta^2
                         = 2 delta sqrt(s) - delta^2   beyond (linear in the residual's norm)
    cauchy  rho_delta(s) = delta^2 log(1 + s / delta^2)

Both equal least squares for small residuals (``rho(0) = 0``, ``rho'(0) = 1``), and both are
homogeneous, ``rho_delta(s) = delta^2 rho_1(s / delta^2)``: the problem with weights ``w`` and
threshold ``delta`` has the optimum of the problem with weights ``w / delta`` and threshold 1,
and ``delta^2`` times its cost. The layer solves the second (:func:`unit_kernel` holds ``rho_1``
and its first two derivatives), so the solvers know only the kernel's name.

The threshold ``delta`` is in units of the weighted residual, that is pixels for a weight of 1.
:class:`RobustKernel` gives it fixed, or relative (``adaptive``) to the problem's own scale
(:func:`adaptive_threshold`): the RMS weight times the weighted RMS distance of the 2D points
from their weighted centroid. The relative threshold scales like the weights and like the image,
so the optimum does not move when every weight of a problem is multiplied by a constant, or when
the image is scaled (``K`` and ``x2d`` together), and it follows the inputs differentiably.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

__all__ = ["KERNELS", "RobustKernel", "KernelTerms", "unit_kernel", "adaptive_threshold"]

KERNELS = ("l2", "huber", "cauchy")
"""The costs of a point's squared weighted residual: least squares and the two robust kernels."""


@dataclass(frozen=True)
class RobustKernel:
    """A robust cost for :func:`e2e_segpose.layers.weighted_pnp`.

    Attributes:
        kind: ``"huber"`` or ``"cauchy"``.
        threshold: ``delta`` in weighted-residual units (pixels at weight 1); with ``adaptive``,
            the fraction of the problem's scale (:func:`adaptive_threshold`) that ``delta`` is.
        adaptive: ``delta`` relative to each problem's scale instead of fixed.

    Raises:
        ValueError: an unknown kind or a threshold that is not a positive finite number.
    """

    kind: str = "huber"
    threshold: float = 3.0
    adaptive: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KERNELS[1:]:
            raise ValueError(f"RobustKernel kind must be one of {KERNELS[1:]}, got {self.kind!r}")
        number = isinstance(self.threshold, (int, float)) and not isinstance(self.threshold, bool)
        if not (number and math.isfinite(self.threshold) and self.threshold > 0):
            raise ValueError(f"RobustKernel threshold must be a positive finite number, got {self.threshold!r}")
        if not isinstance(self.adaptive, bool):
            raise ValueError(f"RobustKernel adaptive must be a bool, got {self.adaptive!r}")


class KernelTerms(NamedTuple):
    """``rho_1`` and its derivatives at the squared residuals ``s``, each of the shape of ``s``.

    Attributes:
        value: ``rho_1(s)``.
        first: ``rho_1'(s)``, in ``(0, 1]``.
        second: ``rho_1''(s)``, at most 0.
    """

    value: torch.Tensor
    first: torch.Tensor
    second: torch.Tensor


def unit_kernel(kind: str, s: torch.Tensor) -> KernelTerms:
    """The unit-threshold kernel ``rho_1`` of ``kind`` (``"huber"`` or ``"cauchy"``) at ``s >= 0`` (any shape).

    Differentiable in ``s`` (Huber's second derivative jumps at ``s = 1``; its values are exact
    on both sides).
    """
    if kind == "huber":
        inside = s <= 1
        root = torch.where(inside, 1.0, s).sqrt()  # never sqrt(0): finite gradients everywhere
        first = torch.where(inside, 1.0, root.reciprocal())
        value = torch.where(inside, s, 2 * root - 1)
        return KernelTerms(value, first, torch.where(inside, 0.0, -0.5 * first.pow(3)))
    if kind == "cauchy":
        first = (1 + s).reciprocal()
        return KernelTerms(torch.log1p(s), first, -first.square())
    raise ValueError(f"kernel must be one of {KERNELS[1:]}, got {kind!r}")


def adaptive_threshold(x2d: torch.Tensor, weight: torch.Tensor, relative: float) -> torch.Tensor:
    """``delta = relative * sigma_w * spread`` per problem ``(B,)``, differentiable in ``x2d`` and ``weight``.

    With ``v_m = (w_mx^2 + w_my^2) / 2`` over the ``n`` points of non-zero weight, ``sigma_w =
    sqrt(sum v / n)`` is the RMS weight and ``spread = sqrt(sum v ||x - xbar||^2 / sum v)`` the
    weighted RMS distance of the pixels from their weighted centroid ``xbar = sum v x / sum v``.
    A problem without spread (every weighted pixel in one place to rounding, ``spread^2`` at most
    ``100 eps`` of the pixels' weighted mean square, or no weight) gets 0.

    Args:
        x2d: pixels ``(B, M, 2)``.
        weight: per-coordinate weights ``(B, M, 2)``.
        relative: the factor, > 0.
    """
    v = weight.square().mean(-1)  # (B, M)
    total = v.sum(-1)
    count = (v > 0).sum(-1).clamp_min(1).to(v.dtype)
    safe_total = torch.where(total > 0, total, 1.0)
    centre = (v[..., None] * x2d).sum(1) / safe_total[:, None]
    spread2 = (v * (x2d - centre[:, None]).square().sum(-1)).sum(-1) / safe_total
    mean_square = (v * x2d.square().sum(-1)).sum(-1) / safe_total
    scale2 = spread2 * total / count  # sigma_w^2 spread^2
    positive = (spread2 > 100 * torch.finfo(x2d.dtype).eps * mean_square) & (total > 0)
    return torch.where(positive, relative * torch.where(positive, scale2, 1.0).sqrt(), 0.0)

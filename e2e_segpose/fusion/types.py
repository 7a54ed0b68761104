"""The fusion's types: settings and what each stage returns (strategies: :mod:`~e2e_segpose.fusion.strategies`).

Nothing here computes; :mod:`e2e_segpose.fusion.instances` (stage 1),
:mod:`e2e_segpose.fusion.selection` (stage 2) and :mod:`e2e_segpose.fusion.ransac` (stage 3)
produce :class:`InstanceCells`, :class:`Correspondences` and :class:`PnPSolution` /
:class:`PoseEstimate`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from e2e_segpose.fusion.strategies import STRATEGY_FORMS, Strategy, parse_strategy  # re-exported for the stages
from e2e_segpose.layers import RobustKernel
from e2e_segpose.layers.robust import KERNELS
from e2e_segpose.recipe import check_count

__all__ = [
    "STRATEGY_FORMS",
    "Strategy",
    "parse_strategy",
    "FusionConfig",
    "InstanceCells",
    "Correspondences",
    "PnPSolution",
    "PoseEstimate",
]


@dataclass(frozen=True)
class FusionConfig:
    """Thresholds of the fusion; the defaults are the authors' (``docs/fusion.md``).

    Attributes:
        class_threshold: an instance is kept only if the mean class probability of its cells is
            at least this (authors: 0.3).
        conf_threshold: ``B-n``/``HC`` keep a candidate only if its keypoint confidence exceeds
            this (authors: 0.5).
        radius: cluster radius between mean predicted keypoints, in normalised image units
            (x / W, y / H; authors: 0.2).
        min_cell_prob: a cell is a candidate of class k only if k is its argmax class and its
            probability exceeds this (authors: no such threshold, i.e. 0).
        min_cells: clusters with fewer cells are dropped (authors: 1).
        min_correspondences: fewer correspondences give no pose (authors: 6; at least 4).
        reprojection_error: RANSAC inlier threshold in pixels (OpenCV default 8).
        ransac_iterations: RANSAC iterations (OpenCV default 100).
        ransac_confidence: RANSAC confidence (OpenCV default 0.99).
        wpnp_kernel: the cost of the ``wpnp`` refinement (:mod:`e2e_segpose.wpnp`): ``"l2"``
            (least squares), ``"huber"`` or ``"cauchy"`` (:class:`e2e_segpose.layers.RobustKernel`).
        wpnp_threshold: its robust threshold, pixels at the mean weight (the weights are the
            confidences normalised to mean 1 per instance); a fraction of the instance's
            spread with ``wpnp_adaptive``.
        wpnp_adaptive: the threshold relative to each instance's scale
            (:func:`e2e_segpose.layers.robust.adaptive_threshold`).
        wpnp_min_confidence: ``wpnp`` candidates with a lower confidence get weight 0.
        wpnp_top: per keypoint, only its ``wpnp_top`` most confident candidates (0: all).
        wpnp_weight_power: the weights are the confidences to this power (then normalised).
        wpnp_max_iters: Levenberg-Marquardt iterations of the refinement; an instance whose
            solve has not converged by then keeps its RANSAC pose.
    """

    class_threshold: float = 0.3
    conf_threshold: float = 0.5
    radius: float = 0.2
    min_cell_prob: float = 0.0
    min_cells: int = 1
    min_correspondences: int = 6
    reprojection_error: float = 8.0
    ransac_iterations: int = 100
    ransac_confidence: float = 0.99
    wpnp_kernel: str = "cauchy"
    wpnp_threshold: float = 2.0
    wpnp_adaptive: bool = False
    wpnp_min_confidence: float = 0.0
    wpnp_top: int = 0
    wpnp_weight_power: float = 1.0
    wpnp_max_iters: int = 50

    def __post_init__(self) -> None:
        for name in ("class_threshold", "conf_threshold", "min_cell_prob", "wpnp_min_confidence"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:  # also refuses NaN
                raise ValueError(f"{name} is a probability and must lie in [0, 1], got {value}")
        if not self.radius > 0:
            raise ValueError(f"radius must be > 0, got {self.radius}")
        if self.min_cells < 1:
            raise ValueError(f"min_cells must be >= 1, got {self.min_cells}")
        if self.min_correspondences < 4:
            raise ValueError(f"min_correspondences must be >= 4 (EPnP needs 4 points), got {self.min_correspondences}")
        if not self.reprojection_error > 0:
            raise ValueError(f"reprojection_error must be > 0, got {self.reprojection_error}")
        if self.ransac_iterations < 1:
            raise ValueError(f"ransac_iterations must be >= 1, got {self.ransac_iterations}")
        if not 0 < self.ransac_confidence < 1:
            raise ValueError(f"ransac_confidence must lie in (0, 1), got {self.ransac_confidence}")
        if self.wpnp_kernel not in KERNELS:
            raise ValueError(f"wpnp_kernel must be one of {KERNELS}, got {self.wpnp_kernel!r}")
        try:
            RobustKernel("huber", self.wpnp_threshold, self.wpnp_adaptive)
        except ValueError as error:
            raise ValueError(f"wpnp_threshold / wpnp_adaptive: {error}") from None
        check_count("wpnp_top", self.wpnp_top, 0, " (0: every candidate)")
        if not self.wpnp_weight_power > 0:
            raise ValueError(f"wpnp_weight_power must be > 0, got {self.wpnp_weight_power}")
        check_count("wpnp_max_iters", self.wpnp_max_iters)

    @property
    def wpnp_robust(self) -> RobustKernel | None:
        """The ``wpnp`` refinement's kernel, ``None`` for least squares."""
        if self.wpnp_kernel == "l2":
            return None
        return RobustKernel(self.wpnp_kernel, self.wpnp_threshold, self.wpnp_adaptive)

    @property
    def detection(self) -> tuple[float, float, float, int]:
        """The settings instance detection reads (``class_threshold``, ``radius``,
        ``min_cell_prob``, ``min_cells``): configs that agree on them detect the same instances
        in the same output."""
        return (self.class_threshold, self.radius, self.min_cell_prob, self.min_cells)


# --------------------------------------------------------------------------------------------
# results of the stages


@dataclass(frozen=True)
class InstanceCells:
    """One detected instance: its grid cells and all their candidates.

    Tensors are on the output's device and keep the autograd graph of ``keypoints`` and
    ``confidences`` (the cell choice itself is not differentiable).

    Attributes:
        class_index: network class ``k`` (1-based; 0 is background).
        grid_size: ``(S_h, S_w)``.
        cells: ``(C,)`` int64 flat (row-major) grid indices of the instance's cells.
        keypoints: ``(C, N, 2)`` predicted keypoints in pixels of the ``image_size`` image.
        confidences: ``(C, N)`` keypoint confidences in [0, 1].
        class_probs: ``(C,)`` probability of class ``k`` at each cell.
        cell_centres: ``(C, 2)`` cell centres in pixels of the ``image_size`` image.
        pnp_logits: ``(C, N, 2)`` the weight head's log-weights of the candidates (x, y), or
            ``None`` (a network without the head: the weighted PnP weighs by confidence).
        pnp_scale_logits: ``(C,)`` the weight head's log-scale at each cell, or ``None``.
    """

    class_index: int
    grid_size: tuple[int, int]
    cells: torch.Tensor
    keypoints: torch.Tensor
    confidences: torch.Tensor
    class_probs: torch.Tensor
    cell_centres: torch.Tensor
    pnp_logits: torch.Tensor | None = None
    pnp_scale_logits: torch.Tensor | None = None

    @property
    def num_cells(self) -> int:
        return int(self.cells.numel())

    @property
    def score(self) -> float:
        """Mean class probability of the instance's cells."""
        return float(self.class_probs.detach().mean())

    @property
    def centre(self) -> torch.Tensor:
        """``(2,)`` mean of all predicted keypoints, pixels (approximates the projected object centre)."""
        return self.keypoints.detach().mean(dim=(0, 1))

    def mask(self) -> torch.Tensor:
        """``(S_h, S_w)`` bool mask of the instance's cells."""
        flat = torch.zeros(self.grid_size[0] * self.grid_size[1], dtype=torch.bool, device=self.cells.device)
        flat[self.cells] = True
        return flat.view(self.grid_size)


@dataclass(frozen=True)
class Correspondences:
    """2D-3D correspondences of one instance.

    Attributes:
        x2d: ``(M, 2)`` image points, pixels (differentiable w.r.t. the network output).
        x3d: ``(M, 3)`` object points, metres.
        weight: ``(M,)`` keypoint confidence of each candidate (differentiable).
        keypoint_index: ``(M,)`` int64 keypoint of each correspondence.
        cell_index: ``(M,)`` int64 index into ``instance.cells`` of each correspondence.
        obj_id: object id of the instance's class.
        instance: the instance the candidates come from.
    """

    x2d: torch.Tensor
    x3d: torch.Tensor
    weight: torch.Tensor
    keypoint_index: torch.Tensor
    cell_index: torch.Tensor
    obj_id: int
    instance: InstanceCells

    def __len__(self) -> int:
        return int(self.x2d.shape[0])


@dataclass(frozen=True)
class PnPSolution:
    """Output of :func:`e2e_segpose.fusion.ransac.ransac_epnp`.

    Attributes:
        R: ``(3, 3)`` float64 object-to-camera rotation.
        t: ``(3,)`` float64 translation, metres.
        inliers: ``(I,)`` int64 indices of the RANSAC inliers among the correspondences.
    """

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray


@dataclass(frozen=True)
class PoseEstimate:
    """One estimated object pose.

    Attributes:
        obj_id: object id.
        R: ``(3, 3)`` float64 object-to-camera rotation.
        t: ``(3,)`` float64 translation, metres.
        score: mean class probability of the instance's cells.
        class_index: network class (1-based).
        num_correspondences: correspondences given to RANSAC.
        inliers: ``(I,)`` int64 indices of the RANSAC inliers among them.
    """

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    score: float
    class_index: int
    num_correspondences: int
    inliers: np.ndarray

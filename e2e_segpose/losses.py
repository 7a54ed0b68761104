"""Training losses of the paper: focal segmentation loss, keypoint position and confidence losses.

``L = L_seg + beta * L_pos + gamma * L_conf`` (``docs/training.md``, "Baseline (paper-faithful)"):

- ``L_seg``: focal loss (Lin et al. 2017) per grid cell, each cell weighted by the
  median-frequency weight of its target class (Eigen & Fergus 2015; see
  :func:`e2e_segpose.data.targets.median_frequency_weights`).
- ``L_pos = sum_{c in M} sum_i ||Delta_i(c)||_1`` with ``Delta_i(c) = c + h_i(c) - g_i``: cell
  centre ``c`` plus predicted offset ``h_i(c)`` minus target keypoint ``g_i``, all in regression
  units (the input width and height each span 10 units).
- ``L_conf = sum_{c in M} sum_i |s_i(c) - exp(-tau ||Delta_i(c)||_2)|`` with ``s = sigmoid``; the
  target ``exp(-tau ||Delta||)`` is computed from the prediction and *detached*, so ``L_conf``
  trains the confidences only, never the offsets.

``M`` is the set of foreground cells of the target segmentation (class > 0). The regression terms
are weighted per cell by the median-frequency weight of the cell's object class.

Normalisation (the paper only writes sums): every term is a *weighted mean over cells*,
``sum_c w_c l_c / sum_c w_c`` -- over all cells of the batch for ``L_seg`` (so with
``focal_gamma = 0`` it equals ``F.cross_entropy(..., weight=class_weights)``), over the
foreground cells of the batch for ``L_pos`` and ``L_conf`` (whose per-cell value ``l_c`` sums
over the N keypoints, and for ``L_pos`` over x and y). The loss scale therefore depends neither
on the image size nor on the number of objects, and is invariant to a common rescaling of the
class weights. Without foreground cells the regression terms are exactly 0 (no NaN), and target
keypoints at background cells are never read, so they may hold anything, NaN included.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from e2e_segpose.geometry import project, transform_points
from e2e_segpose.model.output import SegPoseOutput, cell_centres

__all__ = [
    "DEFAULT_TAU",
    "LossTerms",
    "SegPoseLoss",
    "focal_loss",
    "keypoint_residuals",
    "position_loss",
    "confidence_loss",
    "pose_loss",
    "reprojection_pose_loss",
]

DEFAULT_TAU = 2.0
"""Default ``tau`` of ``L_conf`` in inverse regression units (not given in the paper): the target
confidence ``exp(-tau d)`` is 0.5 at ``d = ln 2 / tau = 0.35`` units, i.e. about 21 px on a
608 px input, so the inference threshold 0.5 keeps candidates within about 20 px."""

_EPS = 1e-12


@dataclass
class LossTerms:
    """The loss terms of one batch, each a scalar tensor.

    Attributes:
        total: ``seg + beta * pos + gamma * conf``.
        seg: focal segmentation loss ``L_seg``.
        pos: keypoint position loss ``L_pos``.
        conf: keypoint confidence loss ``L_conf``.
    """

    total: torch.Tensor
    seg: torch.Tensor
    pos: torch.Tensor
    conf: torch.Tensor

    def as_dict(self) -> dict[str, float]:
        """The detached values, e.g. for logging: ``{"total": ..., "seg": ..., "pos": ..., "conf": ...}``."""
        return {name: float(value.detach()) for name, value in vars(self).items()}


# --------------------------------------------------------------------------------------------
# the three terms


def focal_loss(
    seg_logits: torch.Tensor, target: torch.Tensor, class_weights: torch.Tensor, gamma: float = 2.0
) -> torch.Tensor:
    """Class-weighted focal loss, weighted mean over cells.

    Per cell ``FL = -(1 - p_y)^gamma log p_y`` with ``p_y`` the softmax probability of the target
    class ``y``; the result is ``sum_cells w_y FL / sum_cells w_y``. With ``gamma = 0`` this is
    ``F.cross_entropy(seg_logits, target, weight=class_weights)``.

    Args:
        seg_logits: ``(B, K+1, S_h, S_w)`` class logits.
        target: ``(B, S_h, S_w)`` integer class labels in ``[0, K]``.
        class_weights: ``(K+1,)`` non-negative per-class weights.
        gamma: focusing parameter (>= 0).

    Returns:
        Scalar tensor.
    """
    _check_seg(seg_logits, target, class_weights)
    if gamma < 0:
        raise ValueError(f"gamma must be >= 0, got {gamma}")
    target = target.long()
    log_p = F.log_softmax(seg_logits, dim=1).gather(1, target[:, None]).squeeze(1)  # (B, S_h, S_w)
    per_cell = -((1.0 - log_p.exp()).clamp_min(_EPS) ** gamma) * log_p  # clamp: finite gradient at p = 1
    return _weighted_mean(per_cell, class_weights.to(per_cell)[target])


def keypoint_residuals(kp_offsets: torch.Tensor, kp_target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Residuals ``Delta_i(c) = c + h_i(c) - g_i`` at the masked cells, in regression units.

    Args:
        kp_offsets: ``(B, N, 2, S_h, S_w)`` predicted offsets ``h`` from the cell centres.
        kp_target: ``(B, S_h, S_w, N, 2)`` target keypoints ``g`` (only masked cells are read).
        mask: ``(B, S_h, S_w)`` bool, the cells to evaluate.

    Returns:
        ``(F, N, 2)`` residuals of the ``F`` masked cells, in row-major (b, i, j) order.
    """
    s_h, s_w = kp_offsets.shape[-2:]
    centres = cell_centres(s_h, s_w, device=kp_offsets.device, dtype=kp_offsets.dtype)  # (2, S_h, S_w)
    predicted = (kp_offsets + centres).permute(0, 3, 4, 1, 2)  # (B, S_h, S_w, N, 2)
    return predicted[mask] - kp_target[mask].to(predicted)


def position_loss(
    kp_offsets: torch.Tensor, kp_target: torch.Tensor, cls_target: torch.Tensor, class_weights: torch.Tensor
) -> torch.Tensor:
    """``L_pos``: per foreground cell ``sum_i ||Delta_i(c)||_1``, class-weighted mean over cells.

    Args:
        kp_offsets: ``(B, N, 2, S_h, S_w)`` predicted offsets, regression units.
        kp_target: ``(B, S_h, S_w, N, 2)`` target keypoints, regression units.
        cls_target: ``(B, S_h, S_w)`` integer labels, 0 = background.
        class_weights: ``(K+1,)`` per-class weights.

    Returns:
        Scalar tensor; 0 when there is no foreground cell.
    """
    _check_regression(kp_offsets, kp_target, cls_target, class_weights)
    mask, weights = _foreground(cls_target, class_weights, kp_offsets)
    delta = keypoint_residuals(kp_offsets, kp_target, mask)  # (F, N, 2)
    return _weighted_mean(delta.abs().sum(dim=(1, 2)), weights)


def confidence_loss(
    conf_logits: torch.Tensor,
    kp_offsets: torch.Tensor,
    kp_target: torch.Tensor,
    cls_target: torch.Tensor,
    class_weights: torch.Tensor,
    tau: float = DEFAULT_TAU,
) -> torch.Tensor:
    """``L_conf``: per foreground cell ``sum_i |s_i(c) - exp(-tau ||Delta_i(c)||_2)|``, class-weighted mean.

    The target ``exp(-tau ||Delta||_2)`` is detached: no gradient reaches ``kp_offsets``.

    Args:
        conf_logits: ``(B, N, S_h, S_w)`` confidence logits (``s = sigmoid``).
        kp_offsets: ``(B, N, 2, S_h, S_w)`` predicted offsets, regression units.
        kp_target: ``(B, S_h, S_w, N, 2)`` target keypoints, regression units.
        cls_target: ``(B, S_h, S_w)`` integer labels, 0 = background.
        class_weights: ``(K+1,)`` per-class weights.
        tau: modulating factor (> 0), inverse regression units.

    Returns:
        Scalar tensor; 0 when there is no foreground cell.
    """
    _check_regression(kp_offsets, kp_target, cls_target, class_weights)
    b, n, s_h, s_w = kp_offsets.shape[0], kp_offsets.shape[1], kp_offsets.shape[3], kp_offsets.shape[4]
    if conf_logits.shape != (b, n, s_h, s_w):
        raise ValueError(f"conf_logits must have shape {(b, n, s_h, s_w)}, got {tuple(conf_logits.shape)}")
    if tau <= 0:
        raise ValueError(f"tau must be > 0, got {tau}")
    mask, weights = _foreground(cls_target, class_weights, conf_logits)
    with torch.no_grad():
        delta = keypoint_residuals(kp_offsets, kp_target, mask)  # (F, N, 2)
        target_conf = torch.exp(-tau * delta.norm(dim=-1))  # (F, N)
    s = conf_logits.sigmoid().permute(0, 2, 3, 1)[mask]  # (F, N)
    return _weighted_mean((s - target_conf.to(s)).abs().sum(dim=1), weights)


class SegPoseLoss(nn.Module):
    """``L = L_seg + beta L_pos + gamma L_conf`` for a :class:`SegPoseOutput` and grid targets.

    Args:
        class_weights: ``(K+1,)`` median-frequency class weights (background first); registered
            as a buffer, so it follows ``.to(device)``.
        beta: weight of ``L_pos``.
        gamma: weight of ``L_conf``.
        tau: modulating factor of the confidence target ``exp(-tau ||Delta||_2)``.
        focal_gamma: focusing parameter of the focal loss.
    """

    class_weights: torch.Tensor

    def __init__(
        self,
        class_weights: torch.Tensor,
        beta: float = 1.0,
        gamma: float = 1.0,
        tau: float = DEFAULT_TAU,
        focal_gamma: float = 2.0,
    ) -> None:
        super().__init__()
        class_weights = torch.as_tensor(class_weights, dtype=torch.float32)
        _check_class_weights(class_weights)
        for name, value in (("beta", beta), ("gamma", gamma), ("focal_gamma", focal_gamma)):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if tau <= 0:
            raise ValueError(f"tau must be > 0, got {tau}")
        self.register_buffer("class_weights", class_weights)
        self.beta, self.gamma, self.tau, self.focal_gamma = beta, gamma, tau, focal_gamma

    def forward(self, output: SegPoseOutput, cls_target: torch.Tensor, kp_target: torch.Tensor) -> LossTerms:
        """Compute all terms.

        Args:
            output: network output with ``seg_logits (B, K+1, S_h, S_w)``,
                ``kp_offsets (B, N, 2, S_h, S_w)`` and ``conf_logits (B, N, S_h, S_w)``.
            cls_target: ``(B, S_h, S_w)`` integer labels (``GridTargets.cls`` stacked).
            kp_target: ``(B, S_h, S_w, N, 2)`` target keypoints in regression units
                (``GridTargets.kp2d`` stacked).

        Returns:
            :class:`LossTerms`.
        """
        seg = focal_loss(output.seg_logits, cls_target, self.class_weights, self.focal_gamma)
        pos = position_loss(output.kp_offsets, kp_target, cls_target, self.class_weights)
        conf = confidence_loss(
            output.conf_logits, output.kp_offsets, kp_target, cls_target, self.class_weights, self.tau
        )
        return LossTerms(total=seg + self.beta * pos + self.gamma * conf, seg=seg, pos=pos, conf=conf)

    def extra_repr(self) -> str:
        return f"beta={self.beta}, gamma={self.gamma}, tau={self.tau}, focal_gamma={self.focal_gamma}"


# --------------------------------------------------------------------------------------------
# helpers


def _weighted_mean(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``sum(w * v) / sum(w)`` over all elements; 0 (not NaN) when the weights sum to 0."""
    return (weights * values).sum() / weights.sum().clamp_min(_EPS)


def _foreground(
    cls_target: torch.Tensor, class_weights: torch.Tensor, like: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Foreground mask ``(B, S_h, S_w)`` and the class weights ``(F,)`` of its cells."""
    mask = cls_target > 0
    return mask, class_weights.to(like)[cls_target[mask].long()]


def _check_class_weights(class_weights: torch.Tensor) -> None:
    if class_weights.ndim != 1 or class_weights.numel() < 2:
        raise ValueError(f"class_weights must have shape (K+1,) with K >= 1, got {tuple(class_weights.shape)}")
    if not torch.isfinite(class_weights).all() or (class_weights < 0).any():
        raise ValueError("class_weights must be finite and non-negative")


def _check_label_range(labels: torch.Tensor, num_classes: int, name: str) -> None:
    if labels.numel() and (labels.min() < 0 or labels.max() >= num_classes):
        raise ValueError(
            f"{name} values must lie in [0, {num_classes - 1}], got [{int(labels.min())}, {int(labels.max())}]"
        )


def _check_cls_target(cls_target: torch.Tensor, shape: tuple[int, ...], num_classes: int) -> None:
    if cls_target.dtype.is_floating_point or cls_target.dtype == torch.bool:
        raise ValueError(f"cls_target must be an integer tensor, got {cls_target.dtype}")
    if tuple(cls_target.shape) != shape:
        raise ValueError(f"cls_target must have shape {shape}, got {tuple(cls_target.shape)}")
    _check_label_range(cls_target, num_classes, "cls_target")


def _check_seg(seg_logits: torch.Tensor, target: torch.Tensor, class_weights: torch.Tensor) -> None:
    if seg_logits.ndim != 4:
        raise ValueError(f"seg_logits must have shape (B, K+1, S_h, S_w), got {tuple(seg_logits.shape)}")
    _check_class_weights(class_weights)
    b, c, s_h, s_w = seg_logits.shape
    if class_weights.numel() != c:
        raise ValueError(f"class_weights must have {c} entries (one per class), got {class_weights.numel()}")
    _check_cls_target(target, (b, s_h, s_w), c)


def _check_regression(
    kp_offsets: torch.Tensor, kp_target: torch.Tensor, cls_target: torch.Tensor, class_weights: torch.Tensor
) -> None:
    if kp_offsets.ndim != 5 or kp_offsets.shape[2] != 2:
        raise ValueError(f"kp_offsets must have shape (B, N, 2, S_h, S_w), got {tuple(kp_offsets.shape)}")
    b, n, _, s_h, s_w = kp_offsets.shape
    if tuple(kp_target.shape) != (b, s_h, s_w, n, 2):
        raise ValueError(f"kp_target must have shape {(b, s_h, s_w, n, 2)}, got {tuple(kp_target.shape)}")
    _check_class_weights(class_weights)
    _check_cls_target(cls_target, (b, s_h, s_w), class_weights.numel())


# --------------------------------------------------------------------------------------------
# end-to-end pose loss


_MIN_DEPTH = 1e-3
"""Metres; estimated points are clamped to this depth before projection (finite loss and gradient)."""


def _pose_points(R, t, R_gt, t_gt, points) -> tuple[torch.Tensor, torch.Tensor]:
    """Model points ``(I, P, 3)`` under the estimated and the ground-truth poses (shapes checked)."""
    if R.shape[-2:] != (3, 3) or R.shape != R_gt.shape or t.shape != t_gt.shape or t.shape != R.shape[:-1]:
        raise ValueError(
            f"R, R_gt must be (I, 3, 3) and t, t_gt (I, 3); "
            f"got {tuple(R.shape)}, {tuple(R_gt.shape)}, {tuple(t.shape)}, {tuple(t_gt.shape)}"
        )
    if points.ndim != 3 or points.shape[0] != R.shape[0] or points.shape[2] != 3:
        raise ValueError(f"points must be (I, P, 3) with I = {R.shape[0]}, got {tuple(points.shape)}")
    return transform_points(R, t, points), transform_points(R_gt, t_gt, points)


def _mean_distance(queries: torch.Tensor, targets: torch.Tensor, symmetric: torch.Tensor) -> torch.Tensor:
    """``(I,)`` mean distance of corresponding points ``(I, P, D)``, or, where ``symmetric``, mean over
    ``queries`` of the distance to the nearest of ``targets`` (the direction of the matching metric)."""
    paired = (queries - targets).norm(dim=-1).mean(-1)
    nearest = torch.cdist(queries, targets).min(dim=-1).values.mean(-1)
    return torch.where(symmetric, nearest, paired)


def pose_loss(
    R: torch.Tensor,
    t: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    points: torch.Tensor,
    diameter: torch.Tensor,
    symmetric: torch.Tensor,
    cap: float = 1.0,
) -> torch.Tensor:
    """Per-instance pose loss: ADD (ADD-S for symmetric objects) in units of the diameter, capped.

    ``ADD = mean_p ||(R p + t) - (R_gt p + t_gt)||`` and ``ADD-S = mean_p min_q ||(R_gt p + t_gt) -
    (R q + t)||`` (Hinterstoisser et al. 2012; over the true points, as :func:`metrics.adds`),
    divided by the object diameter, so the loss is the quantity the ADD-0.1d metric thresholds
    at 0.1. Losses above ``cap`` are clamped (no gradient), so a badly initialised instance
    cannot dominate a batch.

    Args:
        R, R_gt: ``(I, 3, 3)`` estimated and ground-truth rotations.
        t, t_gt: ``(I, 3)`` translations, metres.
        points: ``(I, P, 3)`` model points of each instance's object, metres.
        diameter: ``(I,)`` object diameters, metres.
        symmetric: ``(I,)`` bool, use ADD-S.
        cap: largest loss value, in diameters.

    Returns:
        ``(I,)`` losses.
    """
    estimated, truth = _pose_points(R, t, R_gt, t_gt, points)
    return (_mean_distance(truth, estimated, symmetric) / diameter).clamp(max=cap)


def reprojection_pose_loss(
    R: torch.Tensor,
    t: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    points: torch.Tensor,
    K: torch.Tensor,
    symmetric: torch.Tensor,
    scale_px: float = 10.0,
    cap: float = 10.0,
) -> torch.Tensor:
    """Per-instance reprojection loss: REP (symmetric REP for symmetric objects) in units of ``scale_px``, capped.

    ``REP = mean_p ||proj(K, R p + t) - proj(K, R_gt p + t_gt)||`` (Brachmann et al. 2016), in
    pixels of ``K``'s image. Unlike ADD it barely depends on the depth error, so it still gives
    a gradient when a weak network's poses are far off in depth.

    Args:
        R, R_gt, t, t_gt, points, symmetric: as :func:`pose_loss`.
        K: ``(I, 3, 3)`` cameras.
        scale_px: pixels per loss unit.
        cap: largest loss value, in units of ``scale_px``.

    Returns:
        ``(I,)`` losses.
    """
    if K.shape != R.shape:
        raise ValueError(f"K must be (I, 3, 3) like R, got {tuple(K.shape)}")
    estimated, truth = _pose_points(R, t, R_gt, t_gt, points)
    in_front = torch.cat([estimated[..., :2], estimated[..., 2:].clamp_min(_MIN_DEPTH)], dim=-1)  # no division by ~0
    return (_mean_distance(project(in_front, K), project(truth, K), symmetric) / scale_px).clamp(max=cap)

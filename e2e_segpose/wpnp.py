"""The ``wpnp`` inference strategy and the pieces the end-to-end mode shares with it.

``wpnp`` = ``B-n`` selection and seeded RANSAC-EPnP (the baseline) for a starting pose, then
:func:`e2e_segpose.layers.weighted_pnp` over *all* the instance's candidates (every cell x
keypoint), each weighted by its predicted confidence, from the RANSAC pose; where it does not
converge the RANSAC pose is kept. The refinement's cost is a robust kernel of each candidate's
weighted reprojection error (:class:`e2e_segpose.layers.RobustKernel`; the kernel, its
threshold and a confidence floor are :class:`~e2e_segpose.fusion.types.FusionConfig`'s
``wpnp_*`` settings), or least squares, ``sum_m w_m^2 ||proj(K, R X_m + t) - x_m||^2``. A robust
kernel is needed because the candidates of low confidence are not only noisy but biased
towards the object's centre: under least squares they shrink the projected box and move the
object away from the camera. ``tools/wpnp_choice.py`` measures the settings on a choice split
(``docs/pnp.md``, "The wpnp strategy").

Weights are normalised per instance to mean 1 over its candidates (:func:`normalise_weights`):
the optimum of least squares does not depend on a common scale of the weights, the robust
threshold is then in pixels at the mean weight, and the normalisation keeps the problem's
conditioning (and the end-to-end gradients) independent of how confident the network is
overall, so confidences can neither collapse nor explode through the pose loss.

``wpnp-oracle`` is the same refinement with each candidate weighted by its true error,
``exp(-||x - x_gt|| / ORACLE_SCALE_PX)`` (:func:`truth_weights`; the ground-truth projection of
its keypoint), under least squares (the weights already leave the outliers out; a robust kernel
would also discount the best-weighted candidates): how far better weights alone could take
``wpnp`` on the same candidates.

All candidates of one keypoint share its 3D point, so they go to the layer as that point's
candidate pixels (:func:`stacked_candidates`, ``x2d (I, N, C, 2)``): the layer sums over them
onto the point once per evaluation, exactly, for least squares and for the robust kernels
(``docs/pnp.md``, "Candidates"), and autograd carries the gradients back to every candidate.

This module sits above :mod:`e2e_segpose.fusion` (whose instances and RANSAC poses it takes)
and below the strategy dispatch, :mod:`e2e_segpose.estimate`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import torch
from torch.nn.utils.rnn import pad_sequence

from e2e_segpose.fusion.types import FusionConfig, InstanceCells, PoseEstimate
from e2e_segpose.layers import PnPResult, RobustKernel, weighted_pnp

__all__ = [
    "stacked_candidates",
    "stacked_pnp_logits",
    "pnp_concentration",
    "normalise_weights",
    "ORACLE_SCALE_PX",
    "truth_weights",
    "candidate_problem",
    "refine_poses",
    "refine_estimates",
]


def _most_confident(instance: InstanceCells, top: int) -> torch.Tensor | None:
    """Per keypoint, the cells of the ``top`` most confident of the instance's candidates: ``(k, N)``
    indices into its cells, ``k = min(top, C)``; ``None`` for all of them (``top`` 0, or ``C <= top``)."""
    if top <= 0 or instance.num_cells <= top:
        return None
    return instance.confidences.detach().topk(top, dim=0).indices


def _gathered(values: torch.Tensor, order: torch.Tensor | None) -> torch.Tensor:
    """``values (C, N, ...)`` at the cells ``order (k, N)`` of each keypoint (all when ``None``), differentiable."""
    if order is None:
        return values
    return values.gather(0, order.view(*order.shape, *(1,) * (values.dim() - 2)).expand(-1, -1, *values.shape[2:]))


def _stacked(per_instance: Sequence[torch.Tensor]) -> torch.Tensor:
    """``(k_i, N, ...)`` per instance -> ``(I, N, max k_i, ...)``, zero-padded."""
    return pad_sequence(list(per_instance), batch_first=True).transpose(1, 2)


def stacked_candidates(
    instances: Sequence[InstanceCells], keypoints_3d: Sequence[torch.Tensor], top: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The candidates of each instance's keypoints, zero-padded into one batch.

    Args:
        instances: ``I`` instances with ``C_i`` cells and the same N keypoints each.
        keypoints_3d: per instance, ``(N, 3)`` object keypoints (metres).
        top: per keypoint, only the ``top`` most confident candidates (0: every cell's).

    Returns:
        ``x3d (I, N, 3)``, ``x2d (I, N, C, 2)`` pixels and ``confidence (I, N, C)``, with
        ``C = max k_i`` (``k_i`` = ``C_i``, or at most ``top``), on the instances' device and in
        their dtype; padding has confidence 0 (ignored by the weighted PnP).

    Raises:
        ValueError: no instance.
    """
    if not instances:
        raise ValueError("instances must not be empty")
    like = instances[0].keypoints
    orders = [_most_confident(inst, top) for inst in instances]
    x2d = _stacked([_gathered(inst.keypoints, order) for inst, order in zip(instances, orders)])
    confidence = _stacked([_gathered(inst.confidences, order) for inst, order in zip(instances, orders)])
    kp3d = torch.stack([kp.to("cpu", like.dtype) for kp in keypoints_3d])  # on the host: one copy to the device
    return kp3d.to(like.device), x2d, confidence


def _have_head(instances: Sequence[InstanceCells]) -> bool:
    """Whether the instances carry the weight head's outputs (all of them or none).

    Raises:
        ValueError: some instances have them and others not.
    """
    present = {inst.pnp_logits is not None and inst.pnp_scale_logits is not None for inst in instances}
    if len(present) > 1:
        raise ValueError("instances of one problem must all have the weight head's pnp_logits, or none")
    return present == {True}


def stacked_pnp_logits(instances: Sequence[InstanceCells], top: int = 0) -> torch.Tensor | None:
    """The weight head's log-weights of the candidates :func:`stacked_candidates` stacks: ``(I, N, C, 2)``
    (padding 0), or ``None`` when the instances come from a network without the head.

    Raises:
        ValueError: some instances have the head's outputs and others not.
    """
    if not _have_head(instances):
        return None
    return _stacked([_gathered(inst.pnp_logits, _most_confident(inst, top)) for inst in instances])


def pnp_concentration(instances: Sequence[InstanceCells]) -> torch.Tensor | None:
    """``(I,)`` the concentration of each instance's pose distribution, ``exp`` of the weight head's mean
    log-scale over its cells (differentiable), or ``None`` without the head (:func:`stacked_pnp_logits`)."""
    if not _have_head(instances):
        return None
    return torch.stack([inst.pnp_scale_logits.mean() for inst in instances]).exp()


def normalise_weights(weight: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """``weight (I, ...)`` divided by its mean over each instance's non-zero entries (mean 1 per instance)."""
    flat = weight.flatten(1)
    used = flat > 0
    mean = (flat * used).sum(-1) / used.sum(-1).clamp_min(1)
    return weight / mean.clamp_min(eps).view((-1,) + (1,) * (weight.dim() - 1))


ORACLE_SCALE_PX = 2.0
"""Error, pixels, at which :func:`truth_weights` falls to ``1/e``."""


def truth_weights(
    x2d: torch.Tensor, truth_2d: torch.Tensor, used: torch.Tensor, scale: float = ORACLE_SCALE_PX
) -> torch.Tensor:
    """``(I, N, C)`` weights ``exp(-||x2d - truth_2d|| / scale)`` of candidates ``x2d (I, N, C, 2)``, given
    the true keypoints ``truth_2d (I, N, 2)`` (pixels): the ``wpnp-oracle`` weights; 0 outside
    ``used (I, N, C)`` bool (the instance's real candidates, not padding).

    Each instance's weights are divided by ``exp(-e_min / scale)``, ``e_min`` its smallest error
    among its used candidates (its best candidate weighs 1), so that an instance whose candidates
    are all far off does not underflow to zero weight; a common factor per instance, it leaves the
    normalised weights and the least-squares pose unchanged.

    Raises:
        ValueError: the shapes do not match or ``scale`` is not positive.
    """
    if x2d.dim() != 4 or x2d.shape[-1] != 2 or tuple(truth_2d.shape) != (x2d.shape[0], x2d.shape[1], 2):
        raise ValueError(
            f"truth_weights: x2d must be (I, N, C, 2) and truth_2d (I, N, 2), got {tuple(x2d.shape)} "
            f"and {tuple(truth_2d.shape)}"
        )
    if not scale > 0:
        raise ValueError(f"truth_weights: scale must be > 0 pixels, got {scale}")
    error = (x2d - truth_2d[:, :, None]).norm(dim=-1)
    best = torch.where(used, error, torch.full_like(error, torch.inf)).flatten(1).amin(-1).view(-1, 1, 1)
    return torch.where(used, torch.exp(-(error - best) / scale), torch.zeros_like(error))


def candidate_problem(
    instances: Sequence[InstanceCells],
    keypoints_3d: Sequence[torch.Tensor],
    *,
    dtype: torch.dtype = torch.float64,
    min_confidence: float = 0.0,
    top: int = 0,
    weight_power: float = 1.0,
    truth_2d: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The weighted PnP problems of the instances: ``x3d (I, N, 3)``, ``x2d (I, N, C, 2)`` and
    ``weight (I, N, C)``, or ``(I, N, C, 2)`` (x, y) for instances of a network with the weight head.

    The weights are the confidences to ``weight_power``, 0 below ``min_confidence``; with the
    weight head, those (detached) times ``exp`` of the head's log-weights of the candidate
    (:func:`stacked_pnp_logits`; a head at zero changes nothing). Given the instances' true
    keypoints ``truth_2d (I, N, 2)`` (pixels), the same candidates are weighted by their true
    errors instead (:func:`truth_weights`, detached). Normalised per instance
    (:func:`normalise_weights`), which makes the head's weights a softmax over the instance's
    candidates times their count. ``top`` keeps only each keypoint's most confident candidates
    (:func:`stacked_candidates`). In ``dtype``, differentiable w.r.t. the instances' keypoints
    and either their confidences or, with the head, its log-weights.
    """
    x3d, x2d, confidence = (v.to(dtype) for v in stacked_candidates(instances, keypoints_3d, top))
    weight = _floored(confidence, min_confidence) ** weight_power
    if truth_2d is not None:
        truth = truth_weights(x2d.detach(), truth_2d.to(x2d.device, dtype), weight.detach() > 0)
        return x3d, x2d, normalise_weights(truth)
    logits = stacked_pnp_logits(instances, top)
    if logits is not None:
        logits = logits.to(dtype)
        shift = logits.detach().flatten(1).amax(-1).view(-1, 1, 1, 1)  # exp without overflow; cancels below
        weight = weight.detach()[..., None] * (logits - shift).exp()
    return x3d, x2d, normalise_weights(weight)


def refine_poses(
    instances: Sequence[InstanceCells],
    keypoints_3d: Sequence[torch.Tensor],
    R0: torch.Tensor,
    t0: torch.Tensor,
    K: torch.Tensor,
    *,
    max_iters: int = 50,
    dtype: torch.dtype = torch.float64,
    robust: RobustKernel | None = None,
    min_confidence: float = 0.0,
    top: int = 0,
    weight_power: float = 1.0,
    truth_2d: torch.Tensor | None = None,
) -> PnPResult:
    """Weighted PnP over each instance's candidates (:func:`candidate_problem`) from ``R0 (I, 3, 3)``, ``t0 (I, 3)``.

    ``K`` is ``(3, 3)`` or ``(I, 3, 3)`` (instances of several images may be refined together);
    ``truth_2d (I, N, 2)``, when given, weighs the candidates by their true errors (``wpnp-oracle``).
    The cost is least squares (``robust=None``) or a robust kernel of each candidate's weighted
    error. Runs in ``dtype`` (float64 for training, where the implicit gradients need the exact
    optimum; float32 is enough for inference, see :func:`refine_estimates`); differentiable
    w.r.t. the instances' keypoints and confidences (implicit gradients).
    """
    settings = {"min_confidence": min_confidence, "top": top, "weight_power": weight_power, "truth_2d": truth_2d}
    x3d, x2d, weight = candidate_problem(instances, keypoints_3d, dtype=dtype, **settings)
    device = x3d.device
    K, R0, t0 = (v.to(device, dtype) for v in (K, R0, t0))
    return weighted_pnp(x3d, x2d, weight, K, R0, t0, max_iters=max_iters, robust=robust)


def _floored(confidence: torch.Tensor, min_confidence: float) -> torch.Tensor:
    """``confidence`` with the entries below ``min_confidence`` set to 0 (none when it is 0)."""
    if min_confidence <= 0:
        return confidence
    return torch.where(confidence >= min_confidence, confidence, torch.zeros_like(confidence))


def refine_estimates(
    estimates: Sequence[tuple[PoseEstimate, InstanceCells]],
    keypoints_3d: torch.Tensor,
    K: torch.Tensor,
    config: FusionConfig | None = None,
    truth_2d: Sequence[torch.Tensor | None] | None = None,
) -> list[PoseEstimate]:
    """The ``wpnp`` refinement of RANSAC-EPnP estimates (:func:`e2e_segpose.estimate.estimate_poses`).

    Args:
        estimates: the RANSAC-EPnP estimates with the instance each came from (of one image,
            or of several: all are solved in one batched call).
        keypoints_3d: ``(K, N, 3)`` float64 class keypoints, metres.
        K: ``(3, 3)`` float64 camera of the image the keypoints are expressed in, or
            ``(len(estimates), 3, 3)``, one per estimate.
        config: the fusion settings whose ``wpnp_*`` fields set the refinement, its iteration
            cap included (None: the defaults).
        truth_2d: ``wpnp-oracle``: per estimate, the ``(N, 2)`` true keypoints (pixels) of its
            matched ground-truth instance, or None for an unmatched one; the candidates are then
            weighted by their true errors (:func:`truth_weights`) under least squares, whatever
            ``config.wpnp_kernel``, and unmatched estimates are kept.

    Returns:
        The estimates with refined poses where the weighted PnP converged.

    Raises:
        ValueError: ``truth_2d`` is not one entry per estimate.

    The solve runs in float32 (step tolerance ``1e-5`` of the pose's scale,
    :func:`e2e_segpose.layers.default_tol`); ``tests/test_wpnp.py`` checks its translations
    against the float64 optimum on a noisy scene.
    """
    if truth_2d is not None and len(truth_2d) != len(estimates):
        raise ValueError(f"truth_2d: one entry per estimate ({len(estimates)}), got {len(truth_2d)}")
    chosen = [i for i in range(len(estimates)) if truth_2d is None or truth_2d[i] is not None]
    if not chosen:
        return [estimate for estimate, _ in estimates]
    instances = [estimates[i][1] for i in chosen]
    kp3d = [keypoints_3d[inst.class_index - 1] for inst in instances]
    R0 = torch.from_numpy(np.stack([estimates[i][0].R for i in chosen]))
    t0 = torch.from_numpy(np.stack([estimates[i][0].t for i in chosen]))
    K = K[chosen] if K.dim() == 3 else K
    truth = None if truth_2d is None else torch.stack([torch.as_tensor(truth_2d[i]) for i in chosen])
    config = config or FusionConfig()
    settings = {
        "robust": config.wpnp_robust if truth is None else None,
        "min_confidence": config.wpnp_min_confidence,
        "top": config.wpnp_top,
        "weight_power": config.wpnp_weight_power,
        "truth_2d": truth,
        "max_iters": config.wpnp_max_iters,
    }
    with torch.inference_mode():  # only numpy leaves: no autograd bookkeeping (version counters, views)
        result = refine_poses(instances, kp3d, R0, t0, K, dtype=torch.float32, **settings)
    R, t = result.R.cpu().double().numpy(), result.t.cpu().double().numpy()
    refined = [estimate for estimate, _ in estimates]
    for j, (i, converged) in enumerate(zip(chosen, result.converged.tolist())):
        if converged:
            inst = estimates[i][1]
            candidates = inst.num_cells * inst.keypoints.shape[1]
            refined[i] = replace(
                refined[i],
                R=R[j].copy(),
                t=t[j].copy(),
                num_correspondences=candidates,
                inliers=np.arange(candidates),  # all weighted, none rejected
            )
    return refined

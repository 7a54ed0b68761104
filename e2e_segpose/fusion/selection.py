"""Stage 2 of the fusion: per instance, the candidates (cells x keypoints) a strategy chooses.

``B-n`` the n most confident cells per keypoint whose confidence exceeds ``conf_threshold``
(rank-major order, as the authors' rounds), ``HC`` = ``B-1``, ``NF`` all N keypoints of the cell
nearest the centroid of the instance's cells, ``oracle`` per keypoint the candidate nearest the
ground-truth projection (:mod:`e2e_segpose.fusion.ground_truth`). NF and oracle ignore the
confidences; ``wpnp`` starts from its ``B-n`` selection.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from e2e_segpose.fusion.checks import as_tensor, check_ground_truth, check_obj_ids, check_output
from e2e_segpose.fusion.ground_truth import match_ground_truth
from e2e_segpose.fusion.instances import detect_instances
from e2e_segpose.fusion.types import Correspondences, FusionConfig, InstanceCells, Strategy, parse_strategy
from e2e_segpose.model.output import SegPoseOutput

__all__ = ["select_correspondences", "image_correspondences", "correspondences"]


def select_correspondences(
    instance: InstanceCells,
    keypoints_3d: torch.Tensor | np.ndarray,
    strategy: str | Strategy = "B-10",
    *,
    obj_id: int | None = None,
    keypoints_gt: torch.Tensor | np.ndarray | None = None,
    config: FusionConfig | None = None,
) -> Correspondences:
    """Choose the candidates of one instance by a strategy (see the module docstring).

    Args:
        instance: from :func:`~e2e_segpose.fusion.instances.detect_instances`.
        keypoints_3d: ``(N, 3)`` the instance's class keypoints, metres.
        strategy: ``"NF"``, ``"HC"``, ``"B-n"`` or ``"oracle"`` (or a :class:`Strategy`).
        obj_id: object id recorded in the result (default: the class index).
        keypoints_gt: ``(N, 2)`` ground-truth keypoint projections in pixels; required by
            ``oracle``, ignored otherwise.
        config: ``conf_threshold`` is used by ``B-n`` and ``HC``.

    Returns:
        :class:`Correspondences` (``B-n``: at most ``n N``, in rank-major order; the others: N).
    """
    strategy = parse_strategy(strategy)
    config = config or FusionConfig()
    num_cells, num_kp = instance.confidences.shape
    device = instance.keypoints.device
    x3d = as_tensor(keypoints_3d, "keypoints_3d", (num_kp, 3), device)
    kp_index = torch.arange(num_kp, device=device)
    selection = strategy.spec.selection
    if selection == "confident":  # also wpnp: the B-n selection that initialises it
        n = min(strategy.n, num_cells)
        # A stable descending sort gives the authors' rounds of "argmax, then remove" exactly.
        values, order = torch.sort(instance.confidences.detach(), dim=0, descending=True, stable=True)
        keep = values[:n] > config.conf_threshold  # (n, N)
        cell_index, kp_index = order[:n][keep], kp_index.expand(n, num_kp)[keep]
    elif selection == "nearest":
        centroid = instance.cell_centres.mean(dim=0)
        nearest = (instance.cell_centres - centroid).norm(dim=1).argmin()
        cell_index = nearest.expand(num_kp)
    else:
        if keypoints_gt is None:
            raise ValueError("keypoints_gt: the oracle strategy needs the ground-truth 2D keypoints")
        gt = as_tensor(keypoints_gt, "keypoints_gt", (num_kp, 2), device).to(instance.keypoints.dtype)
        cell_index = (instance.keypoints.detach() - gt).norm(dim=-1).argmin(dim=0)
    return Correspondences(
        x2d=instance.keypoints[cell_index, kp_index],
        x3d=x3d[kp_index],
        weight=instance.confidences[cell_index, kp_index],
        keypoint_index=kp_index,
        cell_index=cell_index,
        obj_id=instance.class_index if obj_id is None else int(obj_id),
        instance=instance,
    )


def image_correspondences(
    instances: Sequence[InstanceCells],
    keypoints_3d: torch.Tensor,
    strategy: Strategy,
    obj_ids: Sequence[int],
    *,
    ground_truth_2d: Sequence[tuple[int, torch.Tensor | np.ndarray]] | None = None,
    config: FusionConfig | None = None,
) -> list[Correspondences]:
    """Stage 2 for one image's instances, checked by the caller (:func:`correspondences`).

    Args:
        instances: the image's detected instances.
        keypoints_3d: ``(K, N, 3)`` keypoints of the K classes in network order, metres.
        strategy: a parsed strategy.
        obj_ids: ``K`` object ids of the classes.
        ground_truth_2d: oracle only: the image's ``(obj_id, (N, 2) keypoints)`` of each
            ground-truth instance; each instance is matched to one of its class
            (:func:`~e2e_segpose.fusion.ground_truth.match_ground_truth`) and unmatched instances
            give no correspondences.
        config: thresholds.
    """
    oracle = strategy.spec.selection == "oracle"
    gts = match_ground_truth(instances, ground_truth_2d, obj_ids) if oracle else [None] * len(instances)
    return [
        select_correspondences(
            inst,
            keypoints_3d[inst.class_index - 1],
            strategy,
            obj_id=obj_ids[inst.class_index - 1],
            keypoints_gt=gt,
            config=config,
        )
        for inst, gt in zip(instances, gts)
        if not oracle or gt is not None
    ]


def correspondences(
    output: SegPoseOutput,
    keypoints_3d: torch.Tensor | np.ndarray,
    image_size: tuple[float, float],
    strategy: str | Strategy = "B-10",
    *,
    obj_ids: Sequence[int] | None = None,
    single_instance: bool = False,
    ground_truth_2d: Sequence[Sequence[tuple[int, torch.Tensor | np.ndarray]]] | None = None,
    config: FusionConfig | None = None,
) -> list[list[Correspondences]]:
    """Stages 1 and 2 on a batch in one call: per image, the correspondences of every detected instance.

    The one-call form of :func:`~e2e_segpose.fusion.instances.detect_instances` and
    :func:`image_correspondences` for a whole batch (the fusion benchmark times it). It keeps the
    output's device and autograd graph, so the correspondences are differentiable w.r.t. the
    network output; the estimation (:mod:`e2e_segpose.estimate`) and the end-to-end fine-tuning
    call the two stages themselves.

    Args:
        output: network output for ``B`` images with ``K`` object classes and ``N`` keypoints.
        keypoints_3d: ``(K, N, 3)`` keypoints of the K classes in network order, metres.
        image_size: ``(W, H)`` of the image in which keypoints are expressed, pixels.
        strategy: see :func:`select_correspondences`.
        obj_ids: ``K`` object ids of the classes (default ``1..K``).
        single_instance: at most one instance per class (the authors' procedure).
        ground_truth_2d: oracle only: per image, ``(obj_id, keypoints (N, 2) pixels)`` of each
            ground-truth instance. Each detected instance is matched to a ground-truth instance
            of its class by the distance between centres (Hungarian assignment); unmatched
            instances give no correspondences.
        config: thresholds.

    Returns:
        Per image, one :class:`Correspondences` per (matched) instance.
    """
    strategy = parse_strategy(strategy)
    batch, num_classes, num_kp = check_output(output)
    kp3d = as_tensor(keypoints_3d, "keypoints_3d", (num_classes - 1, num_kp, 3), output.kp_offsets.device)
    ids = check_obj_ids(obj_ids, num_classes - 1)
    if strategy.spec.selection == "oracle":
        check_ground_truth(ground_truth_2d, batch)
    detected = detect_instances(output, image_size, single_instance=single_instance, config=config)
    return [
        image_correspondences(
            instances,
            kp3d,
            strategy,
            ids,
            ground_truth_2d=None if ground_truth_2d is None else ground_truth_2d[b],
            config=config,
        )
        for b, instances in enumerate(detected)
    ]

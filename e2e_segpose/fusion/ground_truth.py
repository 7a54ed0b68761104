"""The oracle strategies' ground truth: projected keypoints of the true poses, matched to the detected instances."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from e2e_segpose.fusion.checks import as_tensor, check_ground_truth
from e2e_segpose.fusion.types import InstanceCells
from e2e_segpose.geometry import project_points

__all__ = ["project_ground_truth", "match_ground_truth"]


def project_ground_truth(
    ground_truth: Sequence[Sequence[object]] | None,
    batch: int,
    keypoints_3d: torch.Tensor,
    cameras: torch.Tensor,
    obj_ids: Sequence[int],
) -> list[list[tuple[int, torch.Tensor]]]:
    """Per image, ``(obj_id, (N, 2) projected keypoints, pixels)`` of each known ground-truth instance.

    Args:
        ground_truth: per image, the ground-truth instances, each an object with ``obj_id``,
            ``R (3, 3)``, ``t (3,)`` attributes (e.g. ``Sample.instances``) or a tuple
            ``(obj_id, R, t)``. Instances of objects not in ``obj_ids`` are left out.
        batch: images in the batch.
        keypoints_3d: ``(K, N, 3)`` float64 keypoints of the K classes, metres.
        cameras: ``(B, 3, 3)`` float64 intrinsics.
        obj_ids: ``K`` object ids of the classes.
    """
    check_ground_truth(ground_truth, batch)
    class_of = {oid: k for k, oid in enumerate(obj_ids)}
    projected = []
    for b, instances in enumerate(ground_truth):
        image = []
        for item in instances:
            has_fields = hasattr(item, "obj_id")
            oid, R, t = (item.obj_id, item.R, item.t) if has_fields else item  # type: ignore[attr-defined]
            if int(oid) in class_of:
                R = as_tensor(R, "ground_truth R", (3, 3), "cpu").double()
                t = as_tensor(t, "ground_truth t", (3,), "cpu").double()
                image.append((int(oid), project_points(keypoints_3d[class_of[int(oid)]], cameras[b], R, t)))
        projected.append(image)
    return projected


def match_ground_truth(
    instances: Sequence[InstanceCells],
    ground_truth_2d: Sequence[tuple[int, torch.Tensor | np.ndarray]],
    obj_ids: Sequence[int],
) -> list[torch.Tensor | None]:
    """Per instance, the ``(N, 2)`` keypoints of its matched ground-truth instance, or None.

    Per class, detected and ground-truth instances are assigned one-to-one minimising the
    total distance between the instance centre and the mean ground-truth keypoint (Hungarian).

    Args:
        instances: one image's detected instances.
        ground_truth_2d: that image's ``(obj_id, (N, 2) keypoints, pixels)`` of each
            ground-truth instance (:func:`project_ground_truth`).
        obj_ids: ``K`` object ids of the classes.
    """
    matched: list[torch.Tensor | None] = [None] * len(instances)
    for k in {inst.class_index for inst in instances}:
        mine = [j for j, inst in enumerate(instances) if inst.class_index == k]
        of_class = [kp for oid, kp in ground_truth_2d if int(oid) == obj_ids[k - 1]]
        gt_kps = [torch.as_tensor(kp, dtype=torch.float64) for kp in of_class]
        if not gt_kps:
            continue
        centres = torch.stack([instances[j].centre.cpu().double() for j in mine])  # (I, 2)
        gt_centres = torch.stack([kp.mean(dim=0) for kp in gt_kps])  # (G, 2)
        rows, cols = linear_sum_assignment((centres[:, None] - gt_centres[None]).norm(dim=-1).numpy())
        for r, c in zip(rows, cols):
            matched[mine[r]] = gt_kps[c]
    return matched

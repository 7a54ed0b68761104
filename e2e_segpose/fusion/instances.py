"""Stage 1 of the fusion: the network's grid cells -> object instances.

:func:`detect_instances`: per image and object class, the cells whose argmax class is ``k`` are
clustered by the distance between their *mean predicted keypoints* (the mean over the N
keypoints, which approximates the projection of the object centre), in normalised image units
(x / W, y / H), as the authors. Greedy: seed a cluster at the remaining cell with the highest
mean keypoint confidence, take every remaining cell within ``radius`` of the seed's mean
keypoint, repeat. A cluster whose mean class probability is below ``class_threshold`` (or with
fewer than ``min_cells`` cells) is dropped. With ``single_instance=True`` only the first
cluster of each class is considered, which is exactly the authors' procedure
(``docs/fusion.md``).

:func:`instance_from_cells` builds the instance of given cells instead (the end-to-end mode
takes them from the ground-truth mask), and :func:`detach_to_cpu` brings instances to the
host in one copy.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import torch

from e2e_segpose.fusion.checks import check_output, pixel_scale
from e2e_segpose.fusion.types import FusionConfig, InstanceCells
from e2e_segpose.model.output import KEYPOINT_SCALE, SegPoseOutput, cell_centres

__all__ = [
    "cell_candidates",
    "cell_pnp_logits",
    "detect_instances",
    "instance_from_cells",
    "group_cells",
    "detach_to_cpu",
]


def _image_of_cells(image: torch.Tensor | int, cell: torch.Tensor) -> torch.Tensor:
    """``(F,)`` batch index of each cell, given one per cell or one for all (``(F, ...)`` indexing first)."""
    if not isinstance(image, torch.Tensor):
        image = torch.full_like(cell, int(image))  # a fill on the device, not a copy from the host
    return image.expand_as(cell)


def cell_candidates(
    output: SegPoseOutput, image: torch.Tensor | int, cell: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Keypoints, confidences and centres of the given cells only (keeps the autograd graph).

    Args:
        output: network output for a batch.
        image: ``(F,)`` batch index of each cell, or one index for all of them.
        cell: ``(F,)`` int64 flat (row-major) grid indices.

    Returns:
        ``keypoints (F, N, 2)`` and ``centres (F, 2)`` normalised to [0, 1] of the input width
        and height (``(c + h) / 10``, as :meth:`SegPoseOutput.keypoints`), and
        ``confidences (F, N)``.
    """
    s_h, s_w = output.grid_size
    offsets = output.kp_offsets
    image = _image_of_cells(image, cell)
    centres = cell_centres(s_h, s_w, device=offsets.device, dtype=offsets.dtype).flatten(1)[:, cell].T  # (F, 2) units
    keypoints = (offsets.flatten(3)[image, :, :, cell] + centres[:, None, :]) / KEYPOINT_SCALE
    confidences = output.conf_logits.flatten(2)[image, :, cell].sigmoid()
    return keypoints, confidences, centres / KEYPOINT_SCALE


def cell_pnp_logits(
    output: SegPoseOutput, image: torch.Tensor | int, cell: torch.Tensor
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """The weight head's ``pnp_logits (F, N, 2)`` and ``pnp_scale_logits (F,)`` of the given cells
    (as :func:`cell_candidates` indexes them; keeps the autograd graph), ``(None, None)`` without the head."""
    if output.pnp_logits is None or output.pnp_scale_logits is None:
        return None, None
    image = _image_of_cells(image, cell)
    return output.pnp_logits.flatten(3)[image, :, :, cell], output.pnp_scale_logits.flatten(1)[image, cell]


def detect_instances(
    output: SegPoseOutput,
    image_size: tuple[float, float],
    *,
    single_instance: bool = False,
    config: FusionConfig | None = None,
) -> list[list[InstanceCells]]:
    """Segment the grid into object instances (see the module docstring).

    Args:
        output: network output, ``seg_logits (B, K+1, S_h, S_w)``, ``kp_offsets (B, N, 2, S_h, S_w)``,
            ``conf_logits (B, N, S_h, S_w)``.
        image_size: ``(W, H)`` of the image in which keypoints are expressed, pixels.
        single_instance: at most one instance per class, the authors' procedure.
        config: thresholds (``class_threshold``, ``radius``, ``min_cell_prob``, ``min_cells``:
            :attr:`FusionConfig.detection`).

    Returns:
        Per image, the detected instances, ordered by class and, within a class, by cluster
        (the first one seeded at the most confident cell).
    """
    config = config or FusionConfig()
    batch, num_classes, _ = check_output(output)
    scale = pixel_scale(image_size, output.kp_offsets, output.grid_size)
    s_h, s_w = output.grid_size
    with torch.no_grad():
        prob, labels = output.seg_probs().flatten(2).max(dim=1)  # (B, S_h * S_w)
        image, cell = ((labels > 0) & (prob > config.min_cell_prob)).nonzero(as_tuple=True)  # (F,), row-major
    normalised, confidences, centres = cell_candidates(output, image, cell)  # of the F foreground cells only
    pnp_logits, pnp_scale_logits = cell_pnp_logits(output, image, cell)
    with torch.no_grad():
        mean_kp = normalised.mean(dim=1)  # (F, 2), normalised units
        mean_conf = torch.nan_to_num(confidences.mean(dim=1), nan=-1.0)

    instances: list[list[InstanceCells]] = [[] for _ in range(batch)]
    for b, k, group in group_cells(image, labels[image, cell], num_classes):
        for members in _greedy_clusters(mean_kp[group], mean_conf[group], config.radius, single_instance):
            sel = group[members]
            probs_k = prob[b, cell[sel]]
            if sel.numel() < config.min_cells or float(probs_k.mean()) < config.class_threshold:
                continue
            instances[b].append(
                InstanceCells(
                    class_index=k,
                    grid_size=(s_h, s_w),
                    cells=cell[sel],
                    keypoints=normalised[sel] * scale,
                    confidences=confidences[sel],
                    class_probs=probs_k,
                    cell_centres=centres[sel] * scale,
                    pnp_logits=None if pnp_logits is None else pnp_logits[sel],
                    pnp_scale_logits=None if pnp_scale_logits is None else pnp_scale_logits[sel],
                )
            )
    return instances


def instance_from_cells(
    output: SegPoseOutput, image: int, cells: torch.Tensor, class_index: int, image_size: tuple[float, float]
) -> InstanceCells:
    """The candidates of the given cells of one image (keeps the autograd graph).

    Args:
        output: network output for a batch.
        image: batch index.
        cells: ``(C,)`` int64 flat (row-major) grid indices.
        class_index: network class of the instance (1-based).
        image_size: ``(W, H)`` of the image the keypoints are expressed in, pixels.
    """
    scale = pixel_scale(image_size, output.kp_offsets, output.grid_size)
    keypoints, confidences, centres = cell_candidates(output, image, cells)
    probs = output.seg_logits[image].flatten(1)[:, cells].softmax(dim=0)[class_index]
    pnp_logits, pnp_scale_logits = cell_pnp_logits(output, image, cells)
    return InstanceCells(
        class_index,
        output.grid_size,
        cells,
        keypoints * scale,
        confidences,
        probs,
        centres * scale,
        pnp_logits,
        pnp_scale_logits,
    )


def group_cells(image: torch.Tensor, labels: torch.Tensor, num_labels: int) -> Iterator[tuple[int, int, torch.Tensor]]:
    """Group cells by (image, label) with one stable sort.

    Args:
        image: ``(F,)`` image index of each cell, non-decreasing.
        labels: ``(F,)`` label of each cell in ``[0, num_labels)`` (a class, an instance index).
        num_labels: how many labels there can be.

    Yields:
        ``(b, label, group)`` in increasing ``(b, label)``: ``group (C,)`` int64 positions of the
        cells of image b with that label, in their original order.
    """
    key = image * num_labels + labels
    order = torch.argsort(key, stable=True)
    values, counts = torch.unique_consecutive(key[order], return_counts=True)
    for value, group in zip(values.tolist(), torch.split(order, counts.tolist())):
        yield (*divmod(value, num_labels), group)


def _greedy_clusters(
    centres: torch.Tensor, scores: torch.Tensor, radius: float, first_only: bool
) -> Iterator[torch.Tensor]:
    """Greedy radius clustering.

    Args:
        centres: ``(C, 2)`` points to cluster.
        scores: ``(C,)`` seed priority (the highest remaining seeds the next cluster; ties go
            to the lowest index).
        radius: a cell joins the seed's cluster if its distance to the seed is below this.
        first_only: stop after the first cluster.

    Yields:
        ``(C_j,)`` int64 indices of each cluster, seeds in decreasing score.
    """
    remaining = torch.ones(centres.shape[0], dtype=torch.bool, device=centres.device)
    while bool(remaining.any()):
        seed = int(torch.where(remaining, scores, -math.inf).argmax())
        members = remaining & ((centres - centres[seed]).norm(dim=1) < radius)
        members[seed] = True
        remaining &= ~members
        yield members.nonzero().squeeze(1)
        if first_only:
            return


def detach_to_cpu(instances: Sequence[InstanceCells]) -> list[InstanceCells]:
    """The instances detached, on the CPU, with one device-to-host copy for all their cells and
    one for all their floats (instead of one per instance and tensor)."""
    if not instances:
        return []
    fields = ("keypoints", "confidences", "class_probs", "cell_centres", "pnp_logits", "pnp_scale_logits")
    tensors = [
        [getattr(inst, name).detach() for name in fields if getattr(inst, name) is not None] for inst in instances
    ]
    flat = [t for own in tensors for t in own]
    floats = iter(torch.split(torch.cat([t.reshape(-1) for t in flat]).cpu(), [t.numel() for t in flat]))
    cells = torch.split(torch.cat([inst.cells for inst in instances]).cpu(), [inst.num_cells for inst in instances])
    return [
        InstanceCells(
            inst.class_index, inst.grid_size, own_cells, *(next(floats).view(t.shape).to(t.dtype) for t in own)
        )  # the head's two tensors, when present, come last, in the dataclass's order
        for inst, own_cells, own in zip(instances, cells, tensors)
    ]

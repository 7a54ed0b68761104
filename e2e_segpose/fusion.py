"""Inference fusion: network output -> instances -> 2D-3D correspondences -> RANSAC-EPnP poses.

Three stages, each usable on its own (the end-to-end mode reuses the first two and replaces
the third by the differentiable weighted PnP):

1. :func:`detect_instances` -- per image and object class, the cells whose argmax class is
   ``k`` are clustered by the distance between their *mean predicted keypoints* (the mean over
   the N keypoints, which approximates the projection of the object centre), in normalised
   image units (x / W, y / H), as the authors. Greedy: seed a cluster at the remaining cell with
   the highest mean keypoint confidence, take every remaining cell within ``radius`` of the
   seed's mean keypoint, repeat. A cluster whose mean class probability is below
   ``class_threshold`` (or with fewer than ``min_cells`` cells) is dropped. With
   ``single_instance=True`` only the first cluster of each class is considered, which is
   exactly the authors' procedure (``reference/README.md``).
2. :func:`select_correspondences` -- per instance, the candidates (cells x keypoints) chosen by
   a strategy: ``B-n`` the n most confident cells per keypoint whose confidence exceeds
   ``conf_threshold`` (rank-major order, as the authors' rounds), ``HC`` = ``B-1``, ``NF`` all N
   keypoints of the cell nearest the centroid of the instance's cells, ``oracle`` per keypoint
   the candidate nearest the ground-truth projection. NF and oracle ignore the confidences.
3. :func:`ransac_epnp` -- ``cv2.solvePnPRansac(..., flags=cv2.SOLVEPNP_EPNP)`` on float64
   inputs with OpenCV's default RANSAC parameters, ``cv2.setRNGSeed(seed)`` set immediately
   before each call, so a pose depends only on its correspondences and the seed.

:func:`estimate_poses` runs all three on a batch. Keypoint positions are expressed in pixels of
the image the poses refer to: normalised network keypoints are multiplied by ``image_size =
(W, H)``, so a network input resized from a ``W x H`` image gives poses for the ``W x H``
image and its camera matrix.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from e2e_segpose.geometry import project_points
from e2e_segpose.model.output import KEYPOINT_SCALE, SegPoseOutput, cell_centres

__all__ = [
    "STRATEGY_FORMS",
    "Strategy",
    "parse_strategy",
    "FusionConfig",
    "InstanceCells",
    "Correspondences",
    "PnPSolution",
    "PoseEstimate",
    "detect_instances",
    "select_correspondences",
    "correspondences",
    "ransac_epnp",
    "estimate_poses",
]

STRATEGY_FORMS = (
    "'NF', 'HC', 'B-<n>' with an integer n >= 1 (e.g. 'B-10'), 'oracle', "
    "'wpnp' or 'wpnp-<n>' (B-n RANSAC-EPnP refined by the weighted PnP; n = 10 by default) (case-insensitive)"
)
"""The strategy names :func:`parse_strategy` accepts."""

_B_N = re.compile(r"^b-(\d+)$")
_WPNP_N = re.compile(r"^wpnp(?:-(\d+))?$")


# --------------------------------------------------------------------------------------------
# strategies and settings


@dataclass(frozen=True)
class Strategy:
    """A candidate-selection strategy.

    Attributes:
        kind: ``"NF"`` (no fusion), ``"HC"`` (highest confidence), ``"B"`` (n most confident),
            ``"oracle"`` (closest to the ground truth) or ``"wpnp"`` (``B-n`` RANSAC-EPnP, then
            the weighted PnP over all the instance's candidates; :mod:`e2e_segpose.wpnp`).
        n: candidates per keypoint for ``"B"`` and the ``"wpnp"`` start (1 for the others).
    """

    kind: Literal["NF", "HC", "B", "oracle", "wpnp"]
    n: int = 1

    def __str__(self) -> str:
        if self.kind == "B":
            return f"B-{self.n}"
        if self.kind == "wpnp":
            return "wpnp" if self.n == 10 else f"wpnp-{self.n}"
        return self.kind


def parse_strategy(strategy: str | Strategy) -> Strategy:
    """Parse ``"NF"``, ``"HC"``, ``"B-10"``, ``"b-5"``, ``"oracle"``, ``"wpnp"``, ``"wpnp-5"`` (case-insensitive).

    Raises:
        ValueError: for any other name, listing the valid forms.
    """
    if isinstance(strategy, Strategy):
        return strategy
    name = str(strategy).strip().lower()
    if name in ("nf", "hc"):
        return Strategy(name.upper())  # type: ignore[arg-type]
    if name == "oracle":
        return Strategy("oracle")
    match = _B_N.match(name)
    if match and int(match.group(1)) >= 1:
        return Strategy("B", int(match.group(1)))
    match = _WPNP_N.match(name)
    if match and int(match.group(1) or 10) >= 1:
        return Strategy("wpnp", int(match.group(1) or 10))
    raise ValueError(f"unknown fusion strategy {strategy!r}; valid forms: {STRATEGY_FORMS}")


@dataclass(frozen=True)
class FusionConfig:
    """Thresholds of the fusion; the defaults are the authors' (``reference/README.md``).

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

    def __post_init__(self) -> None:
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
    """

    class_index: int
    grid_size: tuple[int, int]
    cells: torch.Tensor
    keypoints: torch.Tensor
    confidences: torch.Tensor
    class_probs: torch.Tensor
    cell_centres: torch.Tensor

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
    """Output of :func:`ransac_epnp`.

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


# --------------------------------------------------------------------------------------------
# stage 1: instances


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
    image = torch.as_tensor(image, device=cell.device).expand_as(cell)  # both advanced indices: (F, ...) first
    centres = cell_centres(s_h, s_w, device=offsets.device, dtype=offsets.dtype).flatten(1)[:, cell].T  # (F, 2) units
    keypoints = (offsets.flatten(3)[image, :, :, cell] + centres[:, None, :]) / KEYPOINT_SCALE
    confidences = output.conf_logits.flatten(2)[image, :, cell].sigmoid()
    return keypoints, confidences, centres / KEYPOINT_SCALE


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
        config: thresholds (``class_threshold``, ``radius``, ``min_cell_prob``, ``min_cells``).

    Returns:
        Per image, the detected instances, ordered by class and, within a class, by cluster
        (the first one seeded at the most confident cell).
    """
    config = config or FusionConfig()
    batch, num_classes, _ = _check_output(output)
    scale = _pixel_scale(image_size, output.kp_offsets)
    s_h, s_w = output.grid_size
    with torch.no_grad():
        prob, labels = output.seg_probs().flatten(2).max(dim=1)  # (B, S_h * S_w)
        image, cell = ((labels > 0) & (prob > config.min_cell_prob)).nonzero(as_tuple=True)  # (F,), row-major
    normalised, confidences, centres = cell_candidates(output, image, cell)  # of the F foreground cells only
    with torch.no_grad():
        mean_kp = normalised.mean(dim=1)  # (F, 2), normalised units
        mean_conf = torch.nan_to_num(confidences.mean(dim=1), nan=-1.0)

    instances: list[list[InstanceCells]] = [[] for _ in range(batch)]
    for b, k, group in _group_by_image_and_class(image, labels[image, cell], num_classes):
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
                )
            )
    return instances


def _group_by_image_and_class(
    image: torch.Tensor, labels: torch.Tensor, num_classes: int
) -> Iterator[tuple[int, int, torch.Tensor]]:
    """Group cells by (image, class) with one stable sort.

    Args:
        image: ``(F,)`` image index of each cell, non-decreasing.
        labels: ``(F,)`` class of each cell.
        num_classes: ``K + 1``.

    Yields:
        ``(b, k, group)``: ``group (C,)`` int64 positions of the cells of image b and class k,
        in their original order.
    """
    key = image * num_classes + labels
    order = torch.argsort(key, stable=True)
    values, counts = torch.unique_consecutive(key[order], return_counts=True)
    for value, group in zip(values.tolist(), torch.split(order, counts.tolist())):
        yield (*divmod(value, num_classes), group)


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


# --------------------------------------------------------------------------------------------
# stage 2: correspondences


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
        instance: from :func:`detect_instances`.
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
    x3d = _as_tensor(keypoints_3d, "keypoints_3d", (num_kp, 3), device)
    kp_index = torch.arange(num_kp, device=device)
    if strategy.kind in ("B", "HC", "wpnp"):  # wpnp: the B-n selection that initialises it
        n = min(strategy.n, num_cells)
        # A stable descending sort gives the authors' rounds of "argmax, then remove" exactly.
        values, order = torch.sort(instance.confidences.detach(), dim=0, descending=True, stable=True)
        keep = values[:n] > config.conf_threshold  # (n, N)
        cell_index, kp_index = order[:n][keep], kp_index.expand(n, num_kp)[keep]
    elif strategy.kind == "NF":
        centroid = instance.cell_centres.mean(dim=0)
        nearest = (instance.cell_centres - centroid).norm(dim=1).argmin()
        cell_index = nearest.expand(num_kp)
    else:
        if keypoints_gt is None:
            raise ValueError("keypoints_gt: the oracle strategy needs the ground-truth 2D keypoints")
        gt = _as_tensor(keypoints_gt, "keypoints_gt", (num_kp, 2), device).to(instance.keypoints.dtype)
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


def correspondences(
    output: SegPoseOutput,
    keypoints_3d: torch.Tensor | np.ndarray,
    image_size: tuple[float, float],
    strategy: str | Strategy = "B-10",
    *,
    obj_ids: Sequence[int] | None = None,
    single_instance: bool = False,
    ground_truth_2d: Sequence[Sequence[tuple[int, np.ndarray]]] | None = None,
    config: FusionConfig | None = None,
) -> list[list[Correspondences]]:
    """Stages 1 and 2 on a batch: per image, the correspondences of every detected instance.

    Keeps the output's device and autograd graph (for the end-to-end mode).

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
    batch, num_classes, num_kp = _check_output(output)
    kp3d = _as_tensor(keypoints_3d, "keypoints_3d", (num_classes - 1, num_kp, 3), output.kp_offsets.device)
    ids = _check_obj_ids(obj_ids, num_classes - 1)
    if strategy.kind == "oracle":
        _check_ground_truth(ground_truth_2d, batch)
    detected = detect_instances(output, image_size, single_instance=single_instance, config=config)
    result = []
    for b, instances in enumerate(detected):
        gts = _match_ground_truth(instances, ground_truth_2d[b], ids) if strategy.kind == "oracle" else None
        result.append(
            [
                select_correspondences(
                    inst,
                    kp3d[inst.class_index - 1],
                    strategy,
                    obj_id=ids[inst.class_index - 1],
                    keypoints_gt=None if gts is None else gts[j],
                    config=config,
                )
                for j, inst in enumerate(instances)
                if gts is None or gts[j] is not None
            ]
        )
    return result


def _match_ground_truth(
    instances: Sequence[InstanceCells], ground_truth_2d: Sequence[tuple[int, np.ndarray]], obj_ids: Sequence[int]
) -> list[np.ndarray | None]:
    """Per instance, the ``(N, 2)`` keypoints of its matched ground-truth instance, or None.

    Per class, detected and ground-truth instances are assigned one-to-one minimising the
    total distance between the instance centre and the mean ground-truth keypoint.
    """
    matched: list[np.ndarray | None] = [None] * len(instances)
    for k in {inst.class_index for inst in instances}:
        mine = [j for j, inst in enumerate(instances) if inst.class_index == k]
        gt_kps = [np.asarray(kp, dtype=np.float64) for oid, kp in ground_truth_2d if int(oid) == obj_ids[k - 1]]
        if not gt_kps:
            continue
        centres = np.stack([instances[j].centre.cpu().double().numpy() for j in mine])  # (I, 2)
        gt_centres = np.stack([kp.mean(axis=0) for kp in gt_kps])  # (G, 2)
        rows, cols = linear_sum_assignment(np.linalg.norm(centres[:, None] - gt_centres[None], axis=-1))
        for r, c in zip(rows, cols):
            matched[mine[r]] = gt_kps[c]
    return matched


# --------------------------------------------------------------------------------------------
# stage 3: RANSAC-EPnP


def ransac_epnp(
    corr: Correspondences,
    camera_K: np.ndarray | torch.Tensor,
    *,
    seed: int = 0,
    config: FusionConfig | None = None,
) -> PnPSolution | None:
    """``cv2.solvePnPRansac`` with EPnP on float64 inputs, seeded; None when no pose is found.

    Non-finite correspondences are dropped first. Returns None (never raises for degenerate
    input) with fewer than ``config.min_correspondences`` left, when OpenCV fails or reports
    no solution, or when the solution is not finite.

    Args:
        corr: correspondences (``x2d`` in pixels of the image ``camera_K`` refers to).
        camera_K: ``(3, 3)`` intrinsics.
        seed: ``cv2.setRNGSeed(seed)`` is called immediately before ``solvePnPRansac``.
        config: ``min_correspondences``, ``reprojection_error``, ``ransac_iterations``,
            ``ransac_confidence``.
    """
    config = config or FusionConfig()
    K = _as_numpy(camera_K, "camera_K", (3, 3))
    x3d = corr.x3d.detach().cpu().double().numpy()
    x2d = corr.x2d.detach().cpu().double().numpy()
    finite = np.isfinite(x3d).all(axis=1) & np.isfinite(x2d).all(axis=1)
    if finite.sum() < config.min_correspondences:
        return None
    cv2.setRNGSeed(int(seed))
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            np.ascontiguousarray(x3d[finite]),
            np.ascontiguousarray(x2d[finite]),
            K,
            None,
            iterationsCount=config.ransac_iterations,
            reprojectionError=config.reprojection_error,
            confidence=config.ransac_confidence,
            flags=cv2.SOLVEPNP_EPNP,
        )
    except cv2.error:
        return None
    if not ok or inliers is None or not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
        return None
    R = cv2.Rodrigues(rvec)[0]
    return PnPSolution(R=R, t=tvec.reshape(3), inliers=np.flatnonzero(finite)[inliers.reshape(-1)].astype(np.int64))


# --------------------------------------------------------------------------------------------
# all stages


def estimate_poses(
    output: SegPoseOutput,
    keypoints_3d: torch.Tensor | np.ndarray,
    camera_K: torch.Tensor | np.ndarray,
    image_size: tuple[float, float],
    strategy: str | Strategy = "B-10",
    *,
    obj_ids: Sequence[int] | None = None,
    single_instance: bool = False,
    ground_truth: Sequence[Sequence[object]] | None = None,
    seed: int = 0,
    config: FusionConfig | None = None,
) -> list[list[PoseEstimate]]:
    """Poses of all detected instances of a batch (on the CPU, without gradients).

    Args:
        output: network output for ``B`` images, ``K`` classes, ``N`` keypoints.
        keypoints_3d: ``(K, N, 3)`` keypoints of the K classes in network order, metres.
        camera_K: ``(3, 3)`` or ``(B, 3, 3)`` intrinsics of the ``image_size`` image(s).
        image_size: ``(W, H)`` of the image the poses refer to, pixels (the network input may
            be a resized version of it).
        strategy: ``"NF"``, ``"HC"``, ``"B-n"`` (any n >= 1), ``"oracle"`` or ``"wpnp"``
            (``"wpnp-n"``); case-insensitive.
        obj_ids: ``K`` object ids of the classes (default ``1..K``).
        single_instance: at most one instance per class; with the default ``config`` this is
            exactly the authors' fusion.
        ground_truth: oracle only: per image, the ground-truth instances, each an object with
            ``obj_id``, ``R (3, 3)``, ``t (3,)`` attributes (e.g. ``Sample.instances``) or a
            tuple ``(obj_id, R, t)``. Instances of unknown objects are ignored.
        seed: RANSAC seed (the same for every instance).
        config: thresholds.

    Returns:
        Per image, a list of :class:`PoseEstimate`.

    Raises:
        ValueError: bad shapes, an unknown strategy, or ``oracle`` without ``ground_truth``.
    """
    strategy = parse_strategy(strategy)
    batch, num_classes, num_kp = _check_output(output)
    kp3d = _as_numpy(keypoints_3d, "keypoints_3d", (num_classes - 1, num_kp, 3))
    cameras = _cameras(camera_K, batch)
    ids = _check_obj_ids(obj_ids, num_classes - 1)
    gt_2d = None
    if strategy.kind == "oracle":
        gt_2d = _project_ground_truth(ground_truth, batch, kp3d, cameras, ids)
    with torch.no_grad():
        tensors = (output.seg_logits, output.kp_offsets, output.conf_logits)
        cpu = SegPoseOutput(*(t.detach().to("cpu", torch.promote_types(t.dtype, torch.float32)) for t in tensors))
        per_image = correspondences(
            cpu,
            kp3d,
            image_size,
            strategy,
            obj_ids=ids,
            single_instance=single_instance,
            ground_truth_2d=gt_2d,
            config=config,
        )
    results: list[list[PoseEstimate]] = []
    for b, corrs in enumerate(per_image):
        poses = []
        for corr in corrs:
            solution = ransac_epnp(corr, cameras[b], seed=seed, config=config)
            if solution is not None:
                estimate = PoseEstimate(
                    obj_id=corr.obj_id,
                    R=solution.R,
                    t=solution.t,
                    score=corr.instance.score,
                    class_index=corr.instance.class_index,
                    num_correspondences=len(corr),
                    inliers=solution.inliers,
                )
                poses.append((estimate, corr.instance))
        if strategy.kind == "wpnp":
            from e2e_segpose.wpnp import refine_estimates  # imports fusion: resolved at call time

            results.append(refine_estimates(poses, kp3d, cameras[b]))
        else:
            results.append([estimate for estimate, _ in poses])
    return results


def _project_ground_truth(
    ground_truth: Sequence[Sequence[object]] | None,
    batch: int,
    keypoints_3d: np.ndarray,
    cameras: np.ndarray,
    obj_ids: Sequence[int],
) -> list[list[tuple[int, np.ndarray]]]:
    """Per image, ``(obj_id, (N, 2) projected keypoints)`` of each known ground-truth instance."""
    _check_ground_truth(ground_truth, batch)
    class_of = {oid: k for k, oid in enumerate(obj_ids)}
    projected = []
    for b, instances in enumerate(ground_truth):
        image = []
        for item in instances:
            oid, R, t = (item.obj_id, item.R, item.t) if hasattr(item, "obj_id") else item  # type: ignore[attr-defined]
            if int(oid) in class_of:
                R = _as_numpy(R, "ground_truth R", (3, 3))
                t = _as_numpy(t, "ground_truth t", (3,))
                image.append((int(oid), project_points(keypoints_3d[class_of[int(oid)]], cameras[b], R, t)))
        projected.append(image)
    return projected


# --------------------------------------------------------------------------------------------
# validation helpers


def _check_output(output: SegPoseOutput) -> tuple[int, int, int]:
    """Check the shapes of a :class:`SegPoseOutput`; returns ``(B, K+1, N)``."""
    if not isinstance(output, SegPoseOutput):
        raise ValueError(f"output must be a SegPoseOutput, got {type(output).__name__}")
    seg, off, conf = output.seg_logits, output.kp_offsets, output.conf_logits
    if seg.ndim != 4 or seg.shape[1] < 2:
        raise ValueError(f"output.seg_logits must have shape (B, K+1, S_h, S_w) with K >= 1, got {tuple(seg.shape)}")
    b, c, s_h, s_w = seg.shape
    if off.ndim != 5 or off.shape[0] != b or off.shape[2] != 2 or off.shape[3:] != (s_h, s_w):
        raise ValueError(f"output.kp_offsets must have shape ({b}, N, 2, {s_h}, {s_w}), got {tuple(off.shape)}")
    n = off.shape[1]
    if tuple(conf.shape) != (b, n, s_h, s_w):
        raise ValueError(f"output.conf_logits must have shape {(b, n, s_h, s_w)}, got {tuple(conf.shape)}")
    return b, c, n


def _pixel_scale(image_size: tuple[float, float], like: torch.Tensor) -> torch.Tensor:
    """``(2,)`` tensor ``(W, H)`` after checking ``image_size``."""
    if len(image_size) != 2 or not all(math.isfinite(v) and v > 0 for v in map(float, image_size)):
        raise ValueError(f"image_size must be (W, H) with positive sizes, got {image_size!r}")
    return torch.tensor([float(image_size[0]), float(image_size[1])], device=like.device, dtype=like.dtype)


def _check_ground_truth(ground_truth: Sequence[object] | None, batch: int) -> None:
    if ground_truth is None:
        raise ValueError("ground_truth: the oracle strategy needs the ground truth of every image")
    if len(ground_truth) != batch:
        raise ValueError(f"ground_truth must have one entry per image ({batch}), got {len(ground_truth)}")


def _check_obj_ids(obj_ids: Sequence[int] | None, num_objects: int) -> list[int]:
    if obj_ids is None:
        return list(range(1, num_objects + 1))
    ids = [int(i) for i in obj_ids]
    if len(ids) != num_objects:
        raise ValueError(f"obj_ids must have one id per object class ({num_objects}), got {len(ids)}")
    return ids


def _as_numpy(value: np.ndarray | torch.Tensor, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """Finite float64 array of the given shape."""
    array = value.detach().cpu().double().numpy() if isinstance(value, torch.Tensor) else np.asarray(value, np.float64)
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite")
    return array


def _as_tensor(
    value: np.ndarray | torch.Tensor, name: str, shape: tuple[int, ...], device: torch.device
) -> torch.Tensor:
    """Finite float tensor of the given shape on ``device`` (float64 unless already a float tensor)."""
    if not (isinstance(value, torch.Tensor) and value.is_floating_point()):
        value = torch.as_tensor(np.asarray(value, dtype=np.float64))
    if tuple(value.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(value.shape)}")
    if not torch.isfinite(value).all():
        raise ValueError(f"{name} must be finite")
    return value.to(device)


def _cameras(camera_K: np.ndarray | torch.Tensor, batch: int) -> np.ndarray:
    """``(B, 3, 3)`` float64 intrinsics from ``(3, 3)`` or ``(B, 3, 3)``."""
    shape = tuple(camera_K.shape) if hasattr(camera_K, "shape") else np.shape(camera_K)
    if shape == (3, 3):
        return np.repeat(_as_numpy(camera_K, "camera_K", (3, 3))[None], batch, axis=0)
    return _as_numpy(camera_K, "camera_K", (batch, 3, 3))

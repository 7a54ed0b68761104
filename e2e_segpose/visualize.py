"""The paper's Fig. 3 row for one image: segmentation mask, all 2D candidates, the selected
candidates, and the estimated pose drawn as the outline of the object's 3D bounding box."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from e2e_segpose.files import atomic_write  # noqa: E402
from e2e_segpose.fusion.types import Correspondences, PoseEstimate  # noqa: E402
from e2e_segpose.geometry import project_points  # noqa: E402

__all__ = ["BOX_EDGES", "TruthOutline", "class_colours", "segmentation_overlay", "figure_row"]

BOX_EDGES = tuple((i, i ^ bit) for i in range(8) for bit in (1, 2, 4) if i < i ^ bit)
"""The 12 edges of a box whose 8 corners follow ``objects.bbox_corners``' bit order."""


TRUTH_COLOUR, ESTIMATE_COLOUR = "lime", "red"
"""Outline colours of the ground-truth and the estimated poses in the pose panel."""


class TruthOutline(NamedTuple):
    """A ground-truth pose to outline: ``obj_id``, ``R (3, 3)``, ``t (3,)``; ``visible`` False for an
    instance with no visible pixel (fully hidden), which is drawn dashed. A plain
    ``(obj_id, R, t)`` tuple converts with ``TruthOutline(*item)``."""

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    visible: bool = True


def class_colours(num_classes: int) -> np.ndarray:
    """``(K+1, 3)`` float RGB in [0, 1]: black background, then distinct hues."""
    colours = plt.get_cmap("tab10" if num_classes <= 11 else "tab20")(np.arange(max(num_classes - 1, 1)))[:, :3]
    return np.concatenate([np.zeros((1, 3)), colours[: num_classes - 1]])


def segmentation_overlay(image: np.ndarray, labels: np.ndarray, num_classes: int, alpha: float = 0.55) -> np.ndarray:
    """Blend cell labels ``(S_h, S_w)`` (upsampled to the image) onto ``image (H, W, 3)`` uint8.

    Returns ``(H, W, 3)`` float RGB in [0, 1]; background cells are darkened.
    """
    h, w = image.shape[:2]
    rows = np.minimum((np.arange(h) * labels.shape[0]) // h, labels.shape[0] - 1)
    cols = np.minimum((np.arange(w) * labels.shape[1]) // w, labels.shape[1] - 1)
    up = labels[rows][:, cols]
    colours = class_colours(num_classes)[up]
    base = image.astype(np.float64) / 255.0
    fg = (up > 0)[..., None]
    return np.where(fg, (1 - alpha) * base + alpha * colours, 0.5 * base)


def _draw_points(ax, points: np.ndarray, keypoint_index: np.ndarray, num_keypoints: int, size: float) -> None:
    colours = plt.get_cmap("hsv")(keypoint_index / max(num_keypoints, 1))
    ax.scatter(points[:, 0], points[:, 1], s=size, c=colours, linewidths=0)


def figure_row(
    image: np.ndarray,
    labels: np.ndarray,
    num_classes: int,
    selections: Sequence[Correspondences],
    estimates: Sequence[PoseEstimate],
    keypoints_3d: dict[int, np.ndarray],
    K: np.ndarray,
    path: str | Path,
    ground_truth: Sequence[TruthOutline] = (),
    title: str = "",
) -> Path:
    """Write the four-panel figure of one image to ``path`` (PNG).

    Args:
        image: ``(H, W, 3)`` uint8 RGB, the image the keypoints and ``K`` refer to.
        labels: ``(S_h, S_w)`` argmax class per cell.
        num_classes: ``K + 1``.
        selections: per detected instance, the chosen correspondences (their ``instance`` gives
            all candidates).
        estimates: poses to outline.
        keypoints_3d: ``obj_id -> (8, 3)`` box corners for the outline.
        K: ``(3, 3)`` camera of ``image``.
        path: output PNG.
        ground_truth: optional poses outlined in green, dashed where not ``visible``.
        title: figure title.

    The pose panel carries a legend: ground truth green (hidden: dashed), estimate red.
    """
    h, w = image.shape[:2]
    fig, axes = plt.subplots(1, 4, figsize=(16, 4.2 * h / w + 0.6), dpi=100)
    panels = ("segmentation", "all 2D candidates", "selected candidates", "pose")
    axes[0].imshow(segmentation_overlay(image, labels, num_classes))
    for ax in axes[1:]:
        ax.imshow(image)
    for sel in selections:
        inst = sel.instance
        n = inst.keypoints.shape[1]
        all_points = inst.keypoints.detach().cpu().numpy().reshape(-1, 2)
        all_index = np.tile(np.arange(n), inst.num_cells)
        _draw_points(axes[1], all_points, all_index, n, 2.0)
        _draw_points(axes[2], sel.x2d.detach().cpu().numpy(), sel.keypoint_index.cpu().numpy(), n, 12.0)
    truth = [TruthOutline(*item) for item in ground_truth if item[0] in keypoints_3d]
    for gt in truth:
        style = "-" if gt.visible else "--"
        _draw_box(axes[3], project_points(keypoints_3d[gt.obj_id], K, gt.R, gt.t), TRUTH_COLOUR, style)
    for est in estimates:
        _draw_box(axes[3], project_points(keypoints_3d[est.obj_id], K, est.R, est.t), ESTIMATE_COLOUR)
    _legend(axes[3], visible=any(gt.visible for gt in truth), hidden=any(not gt.visible for gt in truth))
    for ax, name in zip(axes, panels):
        ax.set_title(name, fontsize=10)
        ax.set_xlim(0, w - 1)
        ax.set_ylim(h - 1, 0)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    try:
        return atomic_write(path, lambda handle: fig.savefig(handle, format="png"))
    finally:
        plt.close(fig)


def _draw_box(ax, corners_2d: np.ndarray, colour: str, style: str = "-") -> None:
    for i, j in BOX_EDGES:
        ax.plot(*corners_2d[[i, j]].T, color=colour, linestyle=style, linewidth=1.2)


def _legend(ax, visible: bool, hidden: bool) -> None:
    """The pose panel's key, below it: the estimate, and the ground truth's styles that are drawn."""
    from matplotlib.lines import Line2D

    entries = [(ESTIMATE_COLOUR, "-", "estimate", True), (TRUTH_COLOUR, "-", "ground truth", visible)]
    entries.append((TRUTH_COLOUR, "--", "ground truth, fully hidden", hidden))
    handles = [Line2D([], [], color=c, linestyle=s, label=label) for c, s, label, shown in entries if shown]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=len(handles), fontsize=8)

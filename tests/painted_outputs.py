"""Painted network outputs with known answers, for the tests, the benchmarks and ``tools/gpu_check.py``.

:class:`PaintedOutput` starts from a grid that is background everywhere and paints instances
from known keypoints: the cells of a rectangle get the class and offsets pointing at the
projected keypoints (plus Gaussian noise), so every fusion strategy must recover the pose, and
:meth:`PaintedOutput.corrupt` shows what each strategy does with bad cells.
:func:`painted_scene` paints several objects of a camera at once. Test support, not
part of the package: it imports only :mod:`e2e_segpose.geometry` and the network's output type.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from e2e_segpose.geometry import project_points, random_rotation
from e2e_segpose.model.output import KEYPOINT_SCALE, SegPoseOutput, cell_centres

__all__ = ["PaintedOutput", "cells_covering", "grid_mask", "painted_scene"]


class PaintedOutput:
    """A network output on a ``grid = (S_h, S_w)`` for ``num_classes`` objects and ``num_kp`` keypoints.

    Keypoints are given in pixels of ``image_size = (W, H)``; cells are painted in grid
    ``(row, col)`` slices. Background logits are 10, painted class logits 10, confidence logits
    -6 outside instances.
    """

    def __init__(
        self,
        num_classes: int,
        num_kp: int,
        grid: tuple[int, int],
        image_size: tuple[float, float],
        seed: int = 0,
    ) -> None:
        self.s_h, self.s_w = grid
        self.size = np.array(image_size, dtype=np.float64)
        self.rng = np.random.default_rng(seed)
        self.seg = np.zeros((num_classes + 1, self.s_h, self.s_w))
        self.seg[0] = 10.0
        self.offsets = np.zeros((num_kp, 2, self.s_h, self.s_w))
        self.conf = np.full((num_kp, self.s_h, self.s_w), -6.0)
        self.centres = cell_centres(self.s_h, self.s_w, dtype=torch.float64).numpy()  # (2, S_h, S_w)

    def paint(
        self, k: int, kp_px: np.ndarray, rows: slice, cols: slice, noise_px: float = 0.3, conf_logit: float = 4.0
    ) -> None:
        """Cells ``[rows, cols]`` belong to class ``k`` and predict ``kp_px (N, 2)`` plus Gaussian noise."""
        self.seg[:, rows, cols] = 0.0
        self.seg[k, rows, cols] = 10.0
        shape = self.offsets[:, :, rows, cols].shape  # (N, 2, h, w)
        target = (kp_px / self.size * KEYPOINT_SCALE)[:, :, None, None]
        noise = self.rng.normal(0.0, noise_px, shape) / self.size[None, :, None, None] * KEYPOINT_SCALE
        self.offsets[:, :, rows, cols] = target - self.centres[None, :, rows, cols] + noise
        self.conf[:, rows, cols] = conf_logit

    def corrupt(self, where: np.ndarray, error_px: float, conf_logit: float) -> None:
        """Shift the keypoints of the cells ``where (S_h, S_w)`` by ``error_px`` in random directions."""
        direction = self.rng.normal(size=self.offsets[:, :, where].shape)  # (N, 2, M)
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        self.offsets[:, :, where] += direction * error_px / self.size[None, :, None] * KEYPOINT_SCALE
        self.conf[:, where] = conf_logit

    def output(self) -> SegPoseOutput:
        """The painting as a float32 :class:`SegPoseOutput` of batch 1."""
        return SegPoseOutput(*(torch.from_numpy(a[None]).float() for a in (self.seg, self.offsets, self.conf)))


def cells_covering(kp_px: np.ndarray, grid: tuple[int, int], image_size: tuple[float, float]) -> tuple[slice, slice]:
    """Grid rows and columns of the bounding box of ``kp_px (N, 2)`` (pixels of ``image_size``)."""
    cols = kp_px[:, 0] / image_size[0] * grid[1]
    rows = kp_px[:, 1] / image_size[1] * grid[0]
    return slice(int(rows.min()), int(rows.max()) + 1), slice(int(cols.min()), int(cols.max()) + 1)


def grid_mask(rows: slice, cols: slice, grid: tuple[int, int]) -> np.ndarray:
    """``(S_h, S_w)`` bool, true on ``[rows, cols]``."""
    mask = np.zeros(grid, dtype=bool)
    mask[rows, cols] = True
    return mask


def painted_scene(
    keypoints_3d: np.ndarray,
    camera_K: np.ndarray,
    translations: Sequence[Sequence[float]],
    grid: tuple[int, int],
    image_size: tuple[float, float],
    noise_px: float = 1.0,
    corrupt_fraction: float = 0.1,
    seed: int = 0,
) -> tuple[SegPoseOutput, list[tuple[int, np.ndarray, np.ndarray]]]:
    """Objects ``1..len(translations)`` at random rotations, each painted over its keypoints' box.

    Args:
        keypoints_3d: ``(K, N, 3)`` keypoints of the K classes, metres.
        camera_K: ``(3, 3)`` intrinsics of ``image_size``.
        translations: one ``(3,)`` translation (metres) per painted object, at most K.
        grid, image_size: the output's ``(S_h, S_w)`` and the image's ``(W, H)``.
        noise_px: keypoint noise of the painted cells.
        corrupt_fraction: share of each object's cells moved 30 px away with low confidence.
        seed: rotations, noise and corruption.

    Returns:
        The output (batch 1) and the ground truth ``(obj_id, R (3, 3), t (3,))`` per object.
    """
    if len(translations) > len(keypoints_3d):
        raise ValueError(f"translations: {len(translations)} objects but only {len(keypoints_3d)} classes")
    rng = np.random.default_rng(seed)
    painting = PaintedOutput(len(keypoints_3d), keypoints_3d.shape[1], grid, image_size, seed=seed)
    truth = []
    for k, t in enumerate(translations, start=1):
        R, t = random_rotation(rng), np.asarray(t, dtype=np.float64)
        kp = project_points(keypoints_3d[k - 1], camera_K, R, t)
        rows, cols = cells_covering(kp, grid, image_size)
        painting.paint(k, kp, rows, cols, noise_px=noise_px)
        bad = grid_mask(rows, cols, grid) & (rng.random(grid) < corrupt_fraction)
        painting.corrupt(bad, error_px=30.0, conf_logit=-0.5)
        truth.append((k, R, t))
    return painting.output(), truth

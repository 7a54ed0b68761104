"""Hand-made network outputs with known answers, shared by the fusion, estimate, wpnp and benchmark tests.

:class:`SyntheticOutput` is the painter of ``painted_outputs.py`` with the
paper's grid as default: cells inside a rectangle get offsets pointing at the projected keypoints
plus a little noise, so every strategy must recover the pose, and corrupting chosen cells shows
what each strategy does. :func:`handcrafted_output` is a 2 x 3
grid whose instances and selections are worked out by hand.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from e2e_segpose.geometry import intrinsics_matrix, project_points, random_rotation
from e2e_segpose.model.output import KEYPOINT_SCALE, SegPoseOutput, cell_centres

from painted_outputs import PaintedOutput
from painted_outputs import cells_covering as painted_cells
from painted_outputs import grid_mask as painted_mask

IMAGE_SIZE = (640, 480)  # the poses' image; the network input is 608 x 608 -> a 76 x 76 grid
GRID = (76, 76)
CAMERA = intrinsics_matrix(572.4114, 573.57043, 325.2611, 242.04899)
BOX = np.array([[x, y, z] for x in (-0.04, 0.04) for y in (-0.03, 0.03) for z in (-0.05, 0.05)])


class SyntheticOutput(PaintedOutput):
    """:class:`PaintedOutput` on the paper's 76 x 76 grid of a 640 x 480 image unless told otherwise."""

    def __init__(self, num_classes: int, num_kp: int, grid=GRID, image_size=IMAGE_SIZE, seed: int = 0):
        super().__init__(num_classes, num_kp, grid, image_size, seed)


def make_pose(rng: np.random.Generator, t=(0.0, 0.0, 0.7)) -> tuple[np.ndarray, np.ndarray]:
    return random_rotation(rng), np.asarray(t, dtype=np.float64)


def cells_covering(kp_px: np.ndarray, grid=GRID, image_size=IMAGE_SIZE) -> tuple[slice, slice]:
    return painted_cells(kp_px, grid, image_size)


def grid_mask(rows: slice, cols: slice, grid=GRID) -> np.ndarray:
    return painted_mask(rows, cols, grid)


def pose_errors(R_est, t_est, R_gt, t_gt) -> tuple[float, float]:
    """Rotation error in degrees and translation error in metres."""
    cos = (np.trace(R_est.T @ R_gt) - 1.0) / 2.0
    return math.degrees(math.acos(np.clip(cos, -1.0, 1.0))), float(np.linalg.norm(t_est - t_gt))


def one_object_scene(rng, t=(0.02, -0.01, 0.7), num_classes=1, k=1):
    R, t = make_pose(rng, t)
    kp = project_points(BOX, CAMERA, R, t)
    scene = SyntheticOutput(num_classes, len(BOX))
    rows, cols = cells_covering(kp)
    scene.paint(k, kp, rows, cols)
    return scene, R, t, kp, rows, cols


def keypoints_3d(num_classes: int) -> np.ndarray:
    return np.stack([BOX * (1.0 + 0.1 * i) for i in range(num_classes)])


def handcrafted_output() -> SegPoseOutput:
    """A 2 x 3 grid, 4 object classes, N = 2 keypoints, image 100 x 100 px.

    cell (flat index): argmax class, class probabilities, mean keypoint (normalised), confidences
      0: class 1 (0.9), mean (0.30, 0.30), conf (0.90, 0.60)
      1: class 1 (0.9), mean (0.35, 0.30), conf (0.70, 0.95)   <- highest mean confidence in class 1
      2: class 1 (0.9), mean (0.70, 0.70), conf (0.80, 0.80)   <- 0.54 from cell 1: not this instance
      3: background (0.45; class 1 0.40), mean (0.32, 0.30), conf (0.99, 0.99)  <- not a class-1 cell
      4: class 1 (0.9), mean (0.30, 0.45), conf (0.40, 0.55)   <- 0.158 from cell 1: in the instance
      5: class 2 (0.28; the other four 0.18 each), mean (0.6, 0.2), conf (0.9, 0.9)  <- mean prob < 0.3
    Keypoint 0 lies at mean - (0.01, 0), keypoint 1 at mean + (0.01, 0).
    """
    probs = np.full((6, 5), 0.025)
    probs[[0, 1, 2, 4], 1] = 0.9
    probs[3] = [0.45, 0.40, 0.05, 0.05, 0.05]
    probs[5] = [0.18, 0.18, 0.28, 0.18, 0.18]
    means = np.array([[0.30, 0.30], [0.35, 0.30], [0.70, 0.70], [0.32, 0.30], [0.30, 0.45], [0.6, 0.2]])
    conf = np.array([[0.9, 0.6], [0.7, 0.95], [0.8, 0.8], [0.99, 0.99], [0.4, 0.55], [0.9, 0.9]])
    kp = means[:, None, :] + np.array([[-0.01, 0.0], [0.01, 0.0]])[None]  # (6, N, 2) normalised
    centres = cell_centres(2, 3, dtype=torch.float64).numpy().reshape(2, 6).T  # (6, 2) regression units
    offsets = kp * KEYPOINT_SCALE - centres[:, None, :]  # (6, N, 2)
    seg = np.log(probs).T.reshape(1, 5, 2, 3)
    kp_offsets = offsets.transpose(1, 2, 0).reshape(1, 2, 2, 2, 3)
    conf_logits = np.log(conf / (1 - conf)).T.reshape(1, 2, 2, 3)
    return SegPoseOutput(*(torch.from_numpy(a).float() for a in (seg, kp_offsets, conf_logits)))


def with_gradients(output: SegPoseOutput) -> SegPoseOutput:
    """``output``, its keypoint offsets and confidence logits made to require gradients (in place)."""
    output.kp_offsets.requires_grad_(True)
    output.conf_logits.requires_grad_(True)
    return output

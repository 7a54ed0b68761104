"""Stage 3: seeded RANSAC-EPnP, degenerate input, and the per-image poses it gives."""

from __future__ import annotations

import numpy as np
import torch

from e2e_segpose.fusion.instances import detect_instances
from e2e_segpose.fusion.ransac import ransac_epnp, ransac_poses
from e2e_segpose.fusion.types import Correspondences, FusionConfig
from e2e_segpose.geometry import project_points

from synthetic_outputs import CAMERA, handcrafted_output, make_pose, pose_errors


def noisy_correspondences(rng, num=60, outliers=20) -> tuple[Correspondences, np.ndarray, np.ndarray]:
    R, t = make_pose(rng)
    x3d = rng.uniform(-0.05, 0.05, (num, 3))
    x2d = project_points(x3d, CAMERA, R, t) + rng.normal(0, 0.5, (num, 2))
    angle = rng.uniform(0, 2 * np.pi, outliers)
    x2d[:outliers] += rng.uniform(20, 60, (outliers, 1)) * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    [[instance]] = detect_instances(handcrafted_output(), (100, 100), single_instance=True)
    corr = Correspondences(
        x2d=torch.from_numpy(x2d), x3d=torch.from_numpy(x3d), weight=torch.ones(num),
        keypoint_index=torch.arange(num), cell_index=torch.zeros(num, dtype=torch.long), obj_id=1, instance=instance,
    )  # fmt: skip
    return corr, R, t


def test_ransac_is_deterministic_for_a_seed_and_rejects_outliers(rng):
    corr, R, t = noisy_correspondences(rng)
    runs = [ransac_epnp(corr, CAMERA, seed=3) for _ in range(3)]
    for run in runs[1:]:
        np.testing.assert_array_equal(run.R, runs[0].R)
        np.testing.assert_array_equal(run.t, runs[0].t)
        np.testing.assert_array_equal(run.inliers, runs[0].inliers)
    assert pose_errors(runs[0].R, runs[0].t, R, t)[0] < 1.0
    assert set(range(20)).isdisjoint(runs[0].inliers.tolist())  # the shifted points are outliers
    # the camera may be a tensor: the NumPy boundary is here
    np.testing.assert_array_equal(ransac_epnp(corr, torch.from_numpy(CAMERA), seed=3).R, runs[0].R)


def test_ransac_degenerate_input_gives_none_not_an_error(rng):
    corr, *_ = noisy_correspondences(rng, num=5, outliers=0)
    assert ransac_epnp(corr, CAMERA) is None  # fewer than 6
    assert ransac_epnp(corr, CAMERA, config=FusionConfig(min_correspondences=4)) is not None
    same, *_ = noisy_correspondences(rng, num=8, outliers=0)
    same = Correspondences(**{**same.__dict__, "x3d": torch.zeros(8, 3), "x2d": torch.zeros(8, 2)})
    assert ransac_epnp(same, CAMERA) is None  # all points identical
    nan, *_ = noisy_correspondences(rng, num=8, outliers=0)
    nan.x2d[:3] = float("nan")
    assert ransac_epnp(nan, CAMERA) is None  # 5 finite points left


def test_ransac_poses_keep_the_instances_that_get_a_pose(rng):
    good, R, t = noisy_correspondences(rng)
    few, *_ = noisy_correspondences(rng, num=5, outliers=0)
    [(estimate, corr)] = ransac_poses([few, good], CAMERA, seed=3)
    assert corr is good
    solution = ransac_epnp(good, CAMERA, seed=3)
    np.testing.assert_array_equal(estimate.R, solution.R)
    np.testing.assert_array_equal(estimate.inliers, solution.inliers)
    assert (estimate.obj_id, estimate.class_index, estimate.num_correspondences) == (1, 1, 60)
    assert estimate.score == good.instance.score

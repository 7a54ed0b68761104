"""Stage 3 of the fusion: correspondences -> poses by seeded RANSAC-EPnP.

``cv2.solvePnPRansac(..., flags=cv2.SOLVEPNP_EPNP)`` on float64 inputs with OpenCV's default
RANSAC parameters, ``cv2.setRNGSeed(seed)`` set immediately before each call, so a pose depends
only on its correspondences and the seed. This is the one place the fusion leaves torch: the
correspondences and the camera become NumPy arrays here, for OpenCV.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch

from e2e_segpose.fusion.checks import as_numpy
from e2e_segpose.fusion.types import Correspondences, FusionConfig, PnPSolution, PoseEstimate

__all__ = ["ransac_epnp", "ransac_poses"]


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
    K = as_numpy(camera_K, "camera_K", (3, 3))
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


def ransac_poses(
    corrs: Sequence[Correspondences],
    camera_K: np.ndarray | torch.Tensor,
    *,
    seed: int = 0,
    config: FusionConfig | None = None,
) -> list[tuple[PoseEstimate, Correspondences]]:
    """The RANSAC-EPnP pose of each instance of one image that gets one, with its correspondences.

    Args:
        corrs: the image's correspondences, one per instance.
        camera_K: ``(3, 3)`` intrinsics of the image.
        seed: RANSAC seed (the same for every instance).
        config: see :func:`ransac_epnp`.
    """
    K = as_numpy(camera_K, "camera_K", (3, 3))  # once for all the image's instances
    posed = []
    for corr in corrs:
        solution = ransac_epnp(corr, K, seed=seed, config=config)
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
            posed.append((estimate, corr))
    return posed

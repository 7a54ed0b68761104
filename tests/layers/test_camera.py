"""The pinhole camera of ``layers/camera.py``: projections by hand, NumPy and torch alike, batched."""

import numpy as np
import torch

from e2e_segpose.geometry import intrinsics_matrix, random_rotation
from e2e_segpose.layers.camera import project_points, transform_points


def test_projection_of_a_point_on_the_optical_axis_is_the_principal_point():
    K = intrinsics_matrix(500.0, 510.0, 320.0, 240.0)
    uv = project_points(np.array([[0.0, 0.0, 0.0], [0.1, -0.2, 0.0]]), K, np.eye(3), np.array([0.0, 0.0, 2.0]))
    np.testing.assert_allclose(uv, [[320.0, 240.0], [320.0 + 500 * 0.05, 240.0 - 510 * 0.1]])


def test_numpy_and_torch_agree_and_batch(rng):
    K = intrinsics_matrix(572.4, 573.6, 325.3, 242.0)
    R = np.stack([random_rotation(rng) for _ in range(3)])
    t = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 0.8], [-0.1, 0.05, 1.2]])
    X = rng.uniform(-0.05, 0.05, (3, 7, 3))
    uv_np = project_points(X, K, R, t)
    uv_t = project_points(torch.from_numpy(X), torch.from_numpy(K), torch.from_numpy(R), torch.from_numpy(t))
    np.testing.assert_allclose(uv_t.numpy(), uv_np, rtol=1e-12)
    xc = transform_points(R[1], t[1], X[1])
    np.testing.assert_allclose(xc, (R[1] @ X[1].T).T + t[1])

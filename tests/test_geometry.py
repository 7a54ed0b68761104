"""Camera and pose helpers of ``e2e_segpose.geometry`` (the projections are tested in tests/layers/test_camera.py)."""

import numpy as np

from e2e_segpose.geometry import random_rotation


def test_random_rotation_is_a_rotation(rng):
    for _ in range(10):
        R = random_rotation(rng)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) > 0.999

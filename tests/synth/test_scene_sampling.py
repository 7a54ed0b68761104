"""Scene sampling: object counts, depths and image positions, reproducibility, upright rotations."""

from __future__ import annotations

import numpy as np
import pytest

from e2e_segpose.synth.generate import DEFAULT_K
from e2e_segpose.synth.scene_sampling import UPRIGHT_ELEVATION_DEG, UPRIGHT_ROLL_DEG, sample_scene, upright_rotation


def test_sample_scene_ranges(objects):
    K = DEFAULT_K
    for seed in range(20):
        spec = sample_scene(np.random.default_rng(seed), objects, K, 640, 480, min_objects=3, max_objects=8)
        again = sample_scene(np.random.default_rng(seed), objects, K, 640, 480, min_objects=3, max_objects=8)
        assert len(spec.objects_and_poses) == len(again.objects_and_poses)
        for (m, R, t), (m2, R2, t2) in zip(spec.objects_and_poses, again.objects_and_poses):
            assert m is m2 and np.array_equal(R, R2) and np.array_equal(t, t2)
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
            centre = R @ ((m.mesh.vertices.min(0) + m.mesh.vertices.max(0)) / 2) + t
            assert 0.5 <= centre[2] <= 1.2
            u, v = (K @ centre)[:2] / centre[2]
            assert 0.05 * 640 - 1e-6 <= u <= 0.95 * 640 + 1e-6 and 0.05 * 480 - 1e-6 <= v <= 0.95 * 480 + 1e-6
        ids = [m.obj_id for m, _, _ in spec.objects_and_poses]
        assert 3 <= len(ids) <= 6 and len(set(ids)) == len(ids)


def test_upright_rotations_are_tabletop_views(objects):
    rng = np.random.default_rng(0)
    R = np.stack([upright_rotation(rng) for _ in range(2000)])
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    up = R[:, :, 2]  # the object's z axis in camera coordinates: up in the image, tilted towards the camera
    elevation = np.degrees(np.arcsin(-up[:, 2]))
    roll = np.degrees(np.arctan2(up[:, 0], -up[:, 1]))
    lo, hi = UPRIGHT_ELEVATION_DEG
    assert lo <= elevation.min() < lo + 1 and hi - 1 < elevation.max() <= hi
    assert -UPRIGHT_ROLL_DEG <= roll.min() < -UPRIGHT_ROLL_DEG + 1
    assert UPRIGHT_ROLL_DEG - 1 < roll.max() <= UPRIGHT_ROLL_DEG
    # azimuth uniform: the object's x axis, seen from the camera, turns all the way round
    azimuth = np.degrees(np.arctan2(R[:, 2, 1], R[:, 2, 0]))  # direction of the optical axis in the xy plane
    assert np.histogram(azimuth, bins=8, range=(-180, 180))[0].min() > 2000 / 8 * 0.7

    spec = sample_scene(np.random.default_rng(1), objects, DEFAULT_K, 640, 480, rotations="upright")
    for _, R_obj, _ in spec.objects_and_poses:
        assert R_obj[1, 2] < 0  # every object stands up in the image
    with pytest.raises(ValueError, match="rotations"):
        sample_scene(np.random.default_rng(1), objects, DEFAULT_K, 640, 480, rotations="sideways")

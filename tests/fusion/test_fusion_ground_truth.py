"""The oracle's ground truth: projection of the true poses and Hungarian matching to the instances."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from e2e_segpose.data.sample import Instance
from e2e_segpose.fusion.ground_truth import match_ground_truth, project_ground_truth
from e2e_segpose.fusion.instances import detect_instances
from e2e_segpose.geometry import project_points

from synthetic_outputs import BOX, CAMERA, handcrafted_output, make_pose


def test_ground_truth_is_projected_per_image_for_known_objects_only(rng):
    (R1, t1), (R2, t2) = make_pose(rng), make_pose(rng, (0.1, 0.0, 0.9))
    kp3d = torch.from_numpy(np.stack([BOX, 2 * BOX]))
    cameras = torch.from_numpy(np.stack([CAMERA, 0.5 * CAMERA]))
    truth = [[(7, R1, t1), (3, R2, t2)], [Instance(obj_id=9, R=R2, t=t2, mask_visib=np.zeros((1, 1), bool))]]
    first, second = project_ground_truth(truth, 2, kp3d, cameras, obj_ids=[7, 9])
    [(oid, kp)] = first  # object 3 is not one of the network's
    assert oid == 7 and kp.dtype == torch.float64
    np.testing.assert_allclose(kp.numpy(), project_points(BOX, CAMERA, R1, t1), rtol=1e-12)
    [(oid, kp)] = second
    np.testing.assert_allclose(kp.numpy(), project_points(2 * BOX, 0.5 * CAMERA, R2, t2), rtol=1e-12)
    with pytest.raises(ValueError, match="one entry per image"):
        project_ground_truth(truth[:1], 2, kp3d, cameras, obj_ids=[7, 9])
    with pytest.raises(ValueError, match="ground_truth R"):
        project_ground_truth([[(7, np.eye(2), t1)], []], 2, kp3d, cameras, obj_ids=[7, 9])


def test_instances_are_matched_one_to_one_by_centre_within_their_class():
    [instances] = detect_instances(handcrafted_output(), (100, 100))  # two class-1 instances
    near_second = instances[1].centre.double() + torch.tensor([[-1.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    near_first = instances[0].centre.double() + torch.tensor([[-1.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    # listed in the other order, plus an instance of another object
    truth = [(1, near_second.numpy()), (2, near_first), (1, near_first)]
    first, second = match_ground_truth(instances, truth, obj_ids=[1, 2, 3, 4])
    torch.testing.assert_close(first, near_first)
    torch.testing.assert_close(second, near_second)
    # a single ground-truth instance is given to the nearer one; the other stays unmatched
    assert [m is None for m in match_ground_truth(instances, truth[:1], obj_ids=[1, 2, 3, 4])] == [True, False]

"""Stage 1: instance clustering on a grid worked out by hand, instances from given cells, host copies."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from e2e_segpose.fusion.instances import detach_to_cpu, detect_instances, group_cells, instance_from_cells
from e2e_segpose.fusion.types import FusionConfig

from synthetic_outputs import IMAGE_SIZE, handcrafted_output, one_object_scene, with_gradients


def test_single_instance_detects_the_authors_cells_by_hand():
    [[instance]] = detect_instances(handcrafted_output(), (100, 100), single_instance=True)
    assert instance.class_index == 1
    assert instance.cells.tolist() == [0, 1, 4]
    assert instance.score == pytest.approx(0.9, abs=1e-6)
    np.testing.assert_array_equal(instance.mask().numpy(), [[True, True, False], [False, True, False]])


def test_multi_instance_clustering_splits_far_cells_into_their_own_instance():
    [instances] = detect_instances(handcrafted_output(), (100, 100))
    assert [(i.class_index, i.cells.tolist()) for i in instances] == [(1, [0, 1, 4]), (1, [2])]
    # a larger radius merges them; a lower class threshold admits class 2 (mean probability 0.28)
    config = FusionConfig(radius=0.6, class_threshold=0.25)
    [merged] = detect_instances(handcrafted_output(), (100, 100), config=config)
    assert [(i.class_index, i.cells.tolist()) for i in merged] == [(1, [0, 1, 2, 4]), (2, [5])]


def test_detection_rejects_a_bad_image_size():
    with pytest.raises(ValueError, match="image_size"):
        detect_instances(handcrafted_output(), (100, 0))


def test_cells_group_by_image_and_label_in_order():
    image = torch.tensor([0, 0, 0, 1, 1, 1])
    labels = torch.tensor([2, 0, 2, 1, 0, 1])
    groups = [(b, k, g.tolist()) for b, k, g in group_cells(image, labels, 3)]
    assert groups == [(0, 0, [1]), (0, 2, [0, 2]), (1, 0, [4]), (1, 1, [3, 5])]


def test_instance_from_cells_matches_detection_and_keeps_gradients():
    output = with_gradients(one_object_scene(np.random.default_rng(2))[0].output())
    [[detected]] = detect_instances(output, IMAGE_SIZE)
    rebuilt = instance_from_cells(output, 0, detected.cells, detected.class_index, IMAGE_SIZE)
    torch.testing.assert_close(rebuilt.keypoints, detected.keypoints)
    torch.testing.assert_close(rebuilt.confidences, detected.confidences)
    torch.testing.assert_close(rebuilt.cell_centres, detected.cell_centres)
    torch.testing.assert_close(rebuilt.class_probs, detected.class_probs)
    (rebuilt.keypoints.sum() + rebuilt.confidences.sum()).backward()
    assert output.kp_offsets.grad.abs().sum() > 0 and output.conf_logits.grad.abs().sum() > 0


def test_detach_to_cpu_copies_every_instance_exactly_without_the_graph():
    output = with_gradients(one_object_scene(np.random.default_rng(4))[0].output())
    [[inst]] = detect_instances(output, IMAGE_SIZE)
    small = instance_from_cells(output, 0, inst.cells[:3], 1, IMAGE_SIZE)
    moved = detach_to_cpu([inst, small])
    assert detach_to_cpu([]) == []
    for before, after in zip([inst, small], moved):
        assert (after.class_index, after.grid_size) == (before.class_index, before.grid_size)
        for name in ("cells", "keypoints", "confidences", "class_probs", "cell_centres"):
            original, copy = getattr(before, name), getattr(after, name)
            assert copy.device.type == "cpu" and not copy.requires_grad and copy.dtype == original.dtype
            torch.testing.assert_close(copy, original.detach(), rtol=0, atol=0)

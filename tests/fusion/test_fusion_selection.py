"""Stage 2: the strategies' candidates, by hand and against a literal loop version of the authors' fusion."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from e2e_segpose.fusion.instances import detect_instances
from e2e_segpose.fusion.selection import correspondences, select_correspondences
from e2e_segpose.model.output import SegPoseOutput

from synthetic_outputs import handcrafted_output, with_gradients


def test_b_n_and_hc_take_the_authors_rounds_by_hand():
    [[instance]] = detect_instances(handcrafted_output(), (100, 100), single_instance=True)
    kp3d = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])

    # two rounds: per keypoint the most confident remaining cell with confidence > 0.5
    corr = select_correspondences(instance, kp3d, "B-2")
    assert instance.cells[corr.cell_index].tolist() == [0, 1, 1, 0]
    assert corr.keypoint_index.tolist() == [0, 1, 0, 1]
    np.testing.assert_allclose(corr.weight.numpy(), [0.9, 0.95, 0.7, 0.6], rtol=1e-6)
    np.testing.assert_allclose(corr.x2d.numpy(), [[29, 30], [36, 30], [34, 30], [31, 30]], atol=1e-4)
    np.testing.assert_array_equal(corr.x3d.numpy(), kp3d[[0, 1, 0, 1]])
    # a third round adds only keypoint 1 of cell 4 (0.55); its keypoint 0 (0.40) is below 0.5
    corr3 = select_correspondences(instance, kp3d, "B-3")
    assert instance.cells[corr3.cell_index].tolist() == [0, 1, 1, 0, 4]
    assert corr3.keypoint_index.tolist() == [0, 1, 0, 1, 1]
    hc = select_correspondences(instance, kp3d, "HC")
    assert instance.cells[hc.cell_index].tolist() == [0, 1]


def test_nf_takes_all_keypoints_of_the_cell_nearest_the_centroid_of_the_cells():
    [[instance]] = detect_instances(handcrafted_output(), (100, 100), single_instance=True)
    # cells 0, 1, 4 have centres (16.7, 25), (50, 25), (50, 75) px: centroid (38.9, 41.7) -> cell 1
    corr = select_correspondences(instance, np.zeros((2, 3)), "NF")
    assert instance.cells[corr.cell_index].tolist() == [1, 1]
    assert corr.keypoint_index.tolist() == [0, 1]


def test_oracle_takes_per_keypoint_the_candidate_nearest_the_truth_and_needs_it():
    [[instance]] = detect_instances(handcrafted_output(), (100, 100), single_instance=True)
    # keypoint 0 of cells 0, 1, 4 lies at (29, 30), (34, 30), (29, 45); keypoint 1 at (31, 30), (36, 30), (31, 45)
    corr = select_correspondences(instance, np.zeros((2, 3)), "oracle", keypoints_gt=np.array([[29, 44], [37, 31]]))
    assert instance.cells[corr.cell_index].tolist() == [4, 1]
    with pytest.raises(ValueError, match="keypoints_gt"):
        select_correspondences(instance, np.zeros((2, 3)), "oracle")


def authors_selection(output: SegPoseOutput, image_size, kp3d: np.ndarray, rounds: int) -> dict:
    """The authors' fusion (``docs/fusion.md``, "The authors' procedure"), written as literally as
    possible with loops (NumPy).

    Returns ``{class k: (x2d (M, 2), x3d (M, 3))}`` for the classes that are not skipped.
    """
    probs = output.seg_probs()[0].numpy()
    labels, class_prob = probs.argmax(axis=0).ravel(), probs.max(axis=0).ravel()
    kp = output.keypoints()[0].numpy().reshape(kp3d.shape[1], 2, -1).transpose(2, 0, 1)  # (P, N, 2)
    conf = output.confidences()[0].numpy().reshape(kp3d.shape[1], -1).T.copy()  # (P, N)
    selected = {}
    for k in range(1, probs.shape[0]):
        cells = np.flatnonzero(labels == k)
        if len(cells) == 0:
            continue
        centres = kp[cells].mean(axis=1)
        ref = cells[np.argmax(conf[cells].mean(axis=1))]
        cells = cells[np.linalg.norm(centres - kp[ref].mean(axis=0), axis=1) < 0.2]
        if class_prob[cells].mean() < 0.3:
            continue
        remaining = conf[cells].copy()
        x2d, x3d = [], []
        for _ in range(min(len(cells), rounds)):
            for i in range(kp3d.shape[1]):
                best = int(np.argmax(remaining[:, i]))
                if remaining[best, i] > 0.5:
                    x2d.append(kp[cells[best], i] * image_size)
                    x3d.append(kp3d[k - 1, i])
            remaining[np.argmax(remaining, axis=0), np.arange(kp3d.shape[1])] = 0.0
        selected[k] = (np.array(x2d).reshape(-1, 2), np.array(x3d).reshape(-1, 3))
    return selected


@pytest.mark.parametrize("seed", range(6))
def test_single_instance_b_n_matches_a_literal_loop_version_of_the_authors_fusion(seed):
    """Random outputs: 8 x 10 grid, 7 classes (some skipped for mean probability < 0.3), N = 4,
    confidences on a coarse grid so that ties occur."""
    g = torch.Generator().manual_seed(seed)
    seg = torch.randn(1, 8, 8, 10, generator=g)
    offsets = torch.randn(1, 4, 2, 8, 10, generator=g)
    conf = torch.logit(torch.randint(1, 10, (1, 4, 8, 10), generator=g) / 10.0)  # 0.1 ... 0.9
    out = SegPoseOutput(seg, offsets, conf)
    kp3d = np.random.default_rng(seed).normal(size=(7, 4, 3))
    size = np.array([640.0, 480.0])
    expected = authors_selection(out, size, kp3d, rounds=3)
    [got] = correspondences(out, kp3d, (640, 480), "B-3", single_instance=True)
    assert sorted(expected) == [c.obj_id for c in got]
    for c in got:
        np.testing.assert_allclose(c.x2d.numpy(), expected[c.obj_id][0], rtol=1e-6)
        np.testing.assert_array_equal(c.x3d.numpy(), expected[c.obj_id][1])


def test_selected_candidates_keep_the_autograd_graph():
    out = with_gradients(handcrafted_output())
    [[instance]] = detect_instances(out, (100, 100), single_instance=True)
    corr = select_correspondences(instance, np.zeros((2, 3)), "B-2")
    (corr.x2d.sum() + corr.weight.sum()).backward()
    # each selected (cell, keypoint) receives d x2d / d offset = W / 10 = 10 px per regression unit
    grad = out.kp_offsets.grad[0].permute(2, 3, 0, 1).reshape(6, 2, 2)
    assert grad[[0, 1, 1, 0], [0, 1, 0, 1]].eq(10.0).all()
    assert grad.abs().sum() == 4 * 2 * 10.0
    assert out.conf_logits.grad[0].flatten(1).T.ne(0).sum() == 4


def test_batch_correspondences_check_their_arguments():
    out = handcrafted_output()
    with pytest.raises(ValueError, match="keypoints_3d"):
        correspondences(out, np.zeros((4, 3, 3)), (100, 100))
    with pytest.raises(ValueError, match="obj_ids"):
        correspondences(out, np.zeros((4, 2, 3)), (100, 100), obj_ids=[1])
    with pytest.raises(ValueError, match="oracle.*ground truth"):
        correspondences(out, np.zeros((4, 2, 3)), (100, 100), "oracle")

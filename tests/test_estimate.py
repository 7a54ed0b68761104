"""The strategy dispatch: poses of every strategy from synthetic outputs, scoring many strategies
and settings on one detection, and running the network once."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from e2e_segpose.data.sample import Instance
from e2e_segpose.estimate import estimate_all, estimate_poses, infer
from e2e_segpose.fusion.types import FusionConfig
from e2e_segpose.geometry import project_points
from e2e_segpose.model.output import SegPoseOutput

from synthetic_outputs import (
    BOX,
    CAMERA,
    GRID,
    IMAGE_SIZE,
    SyntheticOutput,
    cells_covering,
    grid_mask,
    keypoints_3d,
    make_pose,
    one_object_scene,
    pose_errors,
)

# --------------------------------------------------------------------------------------------
# poses from synthetic outputs


def test_estimate_poses_rejects_an_unknown_strategy(rng):
    scene, *_ = one_object_scene(rng)
    with pytest.raises(ValueError, match="unknown fusion strategy"):
        estimate_poses(scene.output(), BOX[None], CAMERA, IMAGE_SIZE, "top-3")


@pytest.mark.parametrize("strategy", ["NF", "HC", "B-2", "B-10", "oracle"])
def test_every_strategy_recovers_a_known_pose(rng, strategy):
    scene, R, t, _, _, _ = one_object_scene(rng, num_classes=3, k=2)
    gt = [[(7, R, t)]]
    kp3d = np.stack([BOX * 0.5, BOX, BOX * 2.0])
    [[pose]] = estimate_poses(scene.output(), kp3d, CAMERA, IMAGE_SIZE, strategy, obj_ids=[5, 7, 9], ground_truth=gt)
    assert (pose.obj_id, pose.class_index) == (7, 2)
    assert pose.score > 0.99
    rot_err, t_err = pose_errors(pose.R, pose.t, R, t)
    assert rot_err < 1.0 and t_err < 0.01
    expected_m = {"NF": 8, "HC": 8, "B-2": 16, "B-10": 80, "oracle": 8}[strategy]
    assert pose.num_correspondences == expected_m
    assert pose.R.dtype == np.float64 and pose.t.shape == (3,)


def test_poses_refer_to_image_size_not_to_the_network_input(rng):
    """The same output read for a half-size image with its camera (pixels x 0.5) gives the same pose."""
    scene, R, t, *_ = one_object_scene(rng)
    half_K = np.diag([0.5, 0.5, 1.0]) @ CAMERA
    [[full]] = estimate_poses(scene.output(), BOX[None], CAMERA, IMAGE_SIZE)
    [[half]] = estimate_poses(scene.output(), BOX[None], half_K, (320, 240))
    rot_err, t_err = pose_errors(half.R, half.t, full.R, full.t)
    assert rot_err < 1e-3 and t_err < 1e-5
    # read for the wrong image size, the same keypoints give a wrong pose
    [[wrong]] = estimate_poses(scene.output(), BOX[None], CAMERA, (320, 240))
    assert pose_errors(wrong.R, wrong.t, R, t)[1] > 0.1


def test_b10_beats_nf_when_the_centre_cell_is_corrupted(rng):
    scene, R, t, _, rows, cols = one_object_scene(rng)
    r_mid, c_mid = (rows.start + rows.stop - 1) // 2, (cols.start + cols.stop - 1) // 2
    scene.corrupt(grid_mask(slice(r_mid - 1, r_mid + 2), slice(c_mid - 1, c_mid + 2)), error_px=25.0, conf_logit=-1.0)
    out = scene.output()
    [[nf]] = estimate_poses(out, BOX[None], CAMERA, IMAGE_SIZE, "NF")
    [[b10]] = estimate_poses(out, BOX[None], CAMERA, IMAGE_SIZE, "B-10")
    nf_err = pose_errors(nf.R, nf.t, R, t)
    b10_err = pose_errors(b10.R, b10.t, R, t)
    assert b10_err[0] < 1.0 and b10_err[1] < 0.01
    assert nf_err[0] > 3 * b10_err[0] and nf_err[1] > 3 * b10_err[1]


def test_oracle_ignores_misleading_confidences_and_needs_ground_truth(rng):
    scene, R, t, _, rows, cols = one_object_scene(rng)
    confident_and_wrong = grid_mask(slice(rows.start, rows.start + 2), cols)
    scene.corrupt(confident_and_wrong, error_px=30.0, conf_logit=8.0)
    out = scene.output()
    [hc] = estimate_poses(out, BOX[None], CAMERA, IMAGE_SIZE, "HC")
    [[oracle]] = estimate_poses(out, BOX[None], CAMERA, IMAGE_SIZE, "oracle", ground_truth=[[(1, R, t)]])
    assert not hc or pose_errors(hc[0].R, hc[0].t, R, t)[0] > 2.0  # HC trusts the wrong cells
    rot_err, t_err = pose_errors(oracle.R, oracle.t, R, t)
    assert rot_err < 1.0 and t_err < 0.01
    with pytest.raises(ValueError, match="oracle.*ground truth"):
        estimate_poses(out, BOX[None], CAMERA, IMAGE_SIZE, "oracle")
    with pytest.raises(ValueError, match="one entry per image"):
        estimate_poses(out, BOX[None], CAMERA, IMAGE_SIZE, "oracle", ground_truth=[[], []])


def test_an_empty_ground_truth_leaves_the_oracle_nothing_to_select_and_wpnp_oracle_its_start(rng):
    out = one_object_scene(rng)[0].output()
    [[start]] = estimate_poses(out, BOX[None], CAMERA, IMAGE_SIZE, "B-10")  # there is an instance
    assert estimate_poses(out, BOX[None], CAMERA, IMAGE_SIZE, "oracle", ground_truth=[[]]) == [[]]
    [[kept]] = estimate_poses(out, BOX[None], CAMERA, IMAGE_SIZE, "wpnp-oracle", ground_truth=[[]])
    assert np.array_equal(kept.R, start.R) and np.array_equal(kept.t, start.t)  # unmatched: not refined


def two_cans(rng):
    """Two instances of class 1, left and right in the image."""
    scene = SyntheticOutput(1, len(BOX))
    poses = [make_pose(rng, (-0.15, 0.0, 0.8)), make_pose(rng, (0.16, 0.05, 0.8))]
    for R, t in poses:
        kp = project_points(BOX, CAMERA, R, t)
        scene.paint(1, kp, *cells_covering(kp))
    return scene, poses


def test_two_instances_of_a_class_give_two_correct_poses(rng):
    scene, poses = two_cans(rng)
    [estimates] = estimate_poses(scene.output(), BOX[None], CAMERA, IMAGE_SIZE, "B-10")
    assert len(estimates) == 2
    for R, t in poses:
        errors = [pose_errors(e.R, e.t, R, t) for e in estimates]
        assert min(e[0] for e in errors) < 1.0 and min(e[1] for e in errors) < 0.01
    # the oracle matches each ground-truth can (here Sample instances, listed in the other order) to its cluster
    gt = [[Instance(obj_id=1, R=R, t=t, mask_visib=np.zeros((1, 1), bool)) for R, t in poses[::-1]]]
    [oracle] = estimate_poses(scene.output(), BOX[None], CAMERA, IMAGE_SIZE, "oracle", ground_truth=gt)
    assert len(oracle) == 2
    for R, t in poses:
        assert min(pose_errors(e.R, e.t, R, t)[1] for e in oracle) < 0.01


def test_single_instance_gives_one_pose_per_class(rng):
    scene, _ = two_cans(rng)
    scene.seg = np.concatenate([scene.seg, np.zeros((1, *GRID))])  # a second class, one instance
    R, t = make_pose(rng, (0.0, 0.1, 0.6))
    kp = project_points(keypoints_3d(2)[1], CAMERA, R, t)
    scene.paint(2, kp, *cells_covering(kp))
    [estimates] = estimate_poses(scene.output(), keypoints_3d(2), CAMERA, IMAGE_SIZE, single_instance=True)
    assert sorted(e.obj_id for e in estimates) == [1, 2]
    [many] = estimate_poses(scene.output(), keypoints_3d(2), CAMERA, IMAGE_SIZE)
    assert sorted(e.obj_id for e in many) == [1, 1, 2]


def test_classes_below_the_probability_threshold_give_no_pose(rng):
    # 8 object classes; the object's cells give it logit 1.1 against 0 for the 8 others: p = 0.273
    scene, *_ = one_object_scene(rng, num_classes=8, k=3)
    scene.seg[3][scene.seg[3] > 0] = 1.1
    assert estimate_poses(scene.output(), keypoints_3d(8), CAMERA, IMAGE_SIZE) == [[]]
    scene.seg[3][scene.seg[3] > 0] = 1.6  # p = 0.382
    [[pose]] = estimate_poses(scene.output(), keypoints_3d(8), CAMERA, IMAGE_SIZE)
    assert pose.class_index == 3 and 0.3 < pose.score < 0.4


def test_too_few_confident_candidates_give_no_pose(rng):
    scene, _, _, _, rows, cols = one_object_scene(rng)
    scene.conf[:, rows, cols] = -2.0  # every confidence 0.12 < 0.5: B-n and HC select nothing
    out = scene.output()
    assert estimate_poses(out, BOX[None], CAMERA, IMAGE_SIZE, "B-10") == [[]]
    assert len(estimate_poses(out, BOX[None], CAMERA, IMAGE_SIZE, "NF")[0]) == 1  # NF ignores confidences


def test_batch_with_per_image_cameras(rng):
    a, Ra, ta, *_ = one_object_scene(rng)
    b, Rb, tb, *_ = one_object_scene(rng, t=(-0.05, 0.03, 0.9))
    oa, ob = a.output(), b.output()
    empty = SyntheticOutput(1, len(BOX)).output()
    batch = SegPoseOutput(*(torch.cat(x) for x in zip(
        (oa.seg_logits, oa.kp_offsets, oa.conf_logits),
        (empty.seg_logits, empty.kp_offsets, empty.conf_logits),
        (ob.seg_logits, ob.kp_offsets, ob.conf_logits),
    )))  # fmt: skip
    results = estimate_poses(batch, BOX[None], np.stack([CAMERA] * 3), IMAGE_SIZE)
    assert [len(r) for r in results] == [1, 0, 1]
    assert pose_errors(results[0][0].R, results[0][0].t, Ra, ta)[0] < 1.0
    assert pose_errors(results[2][0].R, results[2][0].t, Rb, tb)[1] < 0.01


def test_argument_checks_name_the_argument(rng):
    scene, *_ = one_object_scene(rng)
    out = scene.output()
    with pytest.raises(ValueError, match="keypoints_3d"):
        estimate_poses(out, BOX, CAMERA, IMAGE_SIZE)
    with pytest.raises(ValueError, match="camera_K"):
        estimate_poses(out, BOX[None], CAMERA[:2], IMAGE_SIZE)
    with pytest.raises(ValueError, match="image_size"):
        estimate_poses(out, BOX[None], CAMERA, (640, 0))
    with pytest.raises(ValueError, match="obj_ids"):
        estimate_poses(out, BOX[None], CAMERA, IMAGE_SIZE, obj_ids=[1, 2])
    bad = SegPoseOutput(out.seg_logits, out.kp_offsets, out.conf_logits[:, :3])
    with pytest.raises(ValueError, match="output.conf_logits"):
        estimate_poses(bad, BOX[None], CAMERA, IMAGE_SIZE)


# --------------------------------------------------------------------------------------------
# estimate_all: one detection, every strategy, every setting


def test_score_gives_each_strategy_the_poses_estimate_poses_gives(rng):
    scene, R, t, *_ = one_object_scene(rng)
    out = scene.output()
    strategies = ["NF", "HC", "B-10", "oracle", "wpnp"]
    truth = [[(1, R, t)]]
    [scored] = estimate_all(out, BOX[None], CAMERA, IMAGE_SIZE, strategies, ground_truth=truth)
    assert list(scored.poses) == list(scored.selections) == list(scored.seconds) == strategies
    assert scored.detection_seconds > 0 and all(s > 0 for s in scored.seconds.values())
    [[instance]] = scored.instances
    for name in strategies:
        [[alone]] = estimate_poses(out, BOX[None], CAMERA, IMAGE_SIZE, name, ground_truth=truth)
        [[pose]] = scored.poses[name]
        np.testing.assert_array_equal(pose.R, alone.R)
        np.testing.assert_array_equal(pose.t, alone.t)
        [[selection]] = scored.selections[name]
        assert selection.instance is instance  # every strategy works on the one detection
    assert len(scored.selections["wpnp"][0][0]) == len(scored.selections["B-10"][0][0])  # its B-10 start
    with pytest.raises(ValueError, match="strategies: duplicates"):
        estimate_all(out, BOX[None], CAMERA, IMAGE_SIZE, ["B-10", "b-10"])
    with pytest.raises(ValueError, match="configs"):
        estimate_all(out, BOX[None], CAMERA, IMAGE_SIZE, configs=[])


def test_settings_that_detect_alike_share_one_detection(rng):
    scene, _, _, _, rows, cols = one_object_scene(rng)
    scene.conf[:, rows, cols] = 0.5  # confidence 0.62: above 0.5, below 0.7
    out = scene.output()
    strict, default, loose = FusionConfig(conf_threshold=0.7), FusionConfig(), FusionConfig(class_threshold=0.1)
    configs = [strict, None, loose]
    by_strict, by_default, by_loose = estimate_all(out, BOX[None], CAMERA, IMAGE_SIZE, ["B-10"], configs=configs)
    assert by_strict.instances is by_default.instances and by_loose.instances is not by_default.instances
    assert by_strict.detection_seconds == by_default.detection_seconds
    assert by_strict.poses["B-10"] == [[]] and len(by_default.poses["B-10"][0]) == 1  # the threshold still applies
    for config, scored in zip([strict, default, loose], [by_strict, by_default, by_loose]):
        poses = estimate_poses(out, BOX[None], CAMERA, IMAGE_SIZE, "B-10", config=config)
        assert [[(p.obj_id, p.t.tolist()) for p in image] for image in poses] == [
            [(p.obj_id, p.t.tolist()) for p in image] for image in scored.poses["B-10"]
        ]


def test_infer_runs_the_network_once_and_leaves_its_output_on_the_cpu():
    class Counting(torch.nn.Module):
        calls = 0

        def forward(self, images):
            self.calls += 1
            b = images.shape[0]
            return SegPoseOutput(torch.zeros(b, 3, 2, 2), torch.zeros(b, 8, 2, 2, 2, requires_grad=True),
                                 torch.zeros(b, 8, 2, 2, dtype=torch.float16))  # fmt: skip

    network = Counting()
    inference = infer(network, torch.zeros(2, 3, 16, 16), "cpu")
    assert network.calls == 1 and inference.network_ms > 0
    assert not inference.output.kp_offsets.requires_grad
    assert inference.output.conf_logits.dtype == torch.float32  # float16 is widened once, here
    with pytest.raises(ValueError, match="images"):
        infer(network, torch.zeros(3, 16, 16), "cpu")

"""Fusion: instance clustering, candidate selection strategies and seeded RANSAC-EPnP.

Network outputs are built by hand (:class:`SyntheticOutput`) from known poses: cells inside a
rectangle get offsets pointing at the projected keypoints plus a little noise, so every
strategy must recover the pose, and corrupting chosen cells shows what each strategy does.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from e2e_segpose.fusion import (
    Correspondences,
    FusionConfig,
    Strategy,
    correspondences,
    detect_instances,
    estimate_poses,
    parse_strategy,
    ransac_epnp,
    select_correspondences,
)
from e2e_segpose.data.sample import Instance
from e2e_segpose.geometry import intrinsics_matrix, project_points, random_rotation
from e2e_segpose.model.output import KEYPOINT_SCALE, SegPoseOutput, cell_centres

IMAGE_SIZE = (640, 480)  # the poses' image; the network input is 608 x 608 -> a 76 x 76 grid
GRID = (76, 76)
CAMERA = intrinsics_matrix(572.4114, 573.57043, 325.2611, 242.04899)
BOX = np.array([[x, y, z] for x in (-0.04, 0.04) for y in (-0.03, 0.03) for z in (-0.05, 0.05)])


class SyntheticOutput:
    """Hand-made network output on a grid: background everywhere, then painted instances.

    Keypoints are given in pixels of ``image_size``; cells are painted in grid (row, col) slices.
    """

    def __init__(self, num_classes: int, num_kp: int, grid=GRID, image_size=IMAGE_SIZE, seed: int = 0):
        self.s_h, self.s_w = grid
        self.size = np.array(image_size, dtype=np.float64)
        self.rng = np.random.default_rng(seed)
        self.seg = np.zeros((num_classes + 1, self.s_h, self.s_w))
        self.seg[0] = 10.0
        self.offsets = np.zeros((num_kp, 2, self.s_h, self.s_w))
        self.conf = np.full((num_kp, self.s_h, self.s_w), -6.0)
        self.centres = cell_centres(self.s_h, self.s_w, dtype=torch.float64).numpy()  # (2, S_h, S_w)

    def paint(self, k: int, kp_px: np.ndarray, rows: slice, cols: slice, noise_px=0.3, conf_logit=4.0):
        """Cells ``[rows, cols]`` belong to class ``k`` and predict ``kp_px (N, 2)`` plus Gaussian noise."""
        self.seg[:, rows, cols] = 0.0
        self.seg[k, rows, cols] = 10.0
        shape = self.offsets[:, :, rows, cols].shape  # (N, 2, h, w)
        target = (kp_px / self.size * KEYPOINT_SCALE)[:, :, None, None]
        noise = self.rng.normal(0.0, noise_px, shape) / self.size[None, :, None, None] * KEYPOINT_SCALE
        self.offsets[:, :, rows, cols] = target - self.centres[None, :, rows, cols] + noise
        self.conf[:, rows, cols] = conf_logit

    def corrupt(self, where: np.ndarray, error_px: float, conf_logit: float) -> None:
        """Shift the keypoints of the cells ``where (S_h, S_w)`` by ``error_px`` in random directions."""
        direction = self.rng.normal(size=self.offsets[:, :, where].shape)  # (N, 2, M)
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        self.offsets[:, :, where] += direction * error_px / self.size[None, :, None] * KEYPOINT_SCALE
        self.conf[:, where] = conf_logit

    def output(self) -> SegPoseOutput:
        as_t = lambda a: torch.from_numpy(a[None]).float()  # noqa: E731
        return SegPoseOutput(as_t(self.seg), as_t(self.offsets), as_t(self.conf))


def make_pose(rng: np.random.Generator, t=(0.0, 0.0, 0.7)) -> tuple[np.ndarray, np.ndarray]:
    return random_rotation(rng), np.asarray(t, dtype=np.float64)


def cells_covering(kp_px: np.ndarray, grid=GRID, image_size=IMAGE_SIZE) -> tuple[slice, slice]:
    """Grid rows and columns of the bounding box of ``kp_px (N, 2)``."""
    cols = kp_px[:, 0] / image_size[0] * grid[1]
    rows = kp_px[:, 1] / image_size[1] * grid[0]
    return slice(int(rows.min()), int(rows.max()) + 1), slice(int(cols.min()), int(cols.max()) + 1)


def grid_mask(rows: slice, cols: slice, grid=GRID) -> np.ndarray:
    mask = np.zeros(grid, dtype=bool)
    mask[rows, cols] = True
    return mask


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


# --------------------------------------------------------------------------------------------
# strategies


def test_strategy_names_parse_case_insensitively():
    assert parse_strategy("NF") == Strategy("NF")
    assert parse_strategy("hc") == Strategy("HC")
    assert parse_strategy("B-10") == Strategy("B", 10)
    assert parse_strategy(" b-5 ") == Strategy("B", 5)
    assert parse_strategy("Oracle") == Strategy("oracle")
    assert str(parse_strategy("b-3")) == "B-3"


@pytest.mark.parametrize("name", ["B-0", "B10", "best", "B-x", "", "NF-2"])
def test_unknown_strategy_is_a_value_error_listing_the_valid_forms(name):
    with pytest.raises(ValueError, match="valid forms.*NF.*HC.*B-<n>.*oracle"):
        parse_strategy(name)


def test_estimate_poses_rejects_an_unknown_strategy(rng):
    scene, *_ = one_object_scene(rng)
    with pytest.raises(ValueError, match="unknown fusion strategy"):
        estimate_poses(scene.output(), BOX[None], CAMERA, IMAGE_SIZE, "top-3")


# --------------------------------------------------------------------------------------------
# the authors' selection, worked out by hand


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


def test_single_instance_selects_the_authors_cells_by_hand():
    [[instance]] = detect_instances(handcrafted_output(), (100, 100), single_instance=True)
    assert instance.class_index == 1
    assert instance.cells.tolist() == [0, 1, 4]
    assert instance.score == pytest.approx(0.9, abs=1e-6)
    np.testing.assert_array_equal(instance.mask().numpy(), [[True, True, False], [False, True, False]])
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


def test_multi_instance_clustering_splits_far_cells_into_their_own_instance():
    [instances] = detect_instances(handcrafted_output(), (100, 100))
    assert [(i.class_index, i.cells.tolist()) for i in instances] == [(1, [0, 1, 4]), (1, [2])]
    # a larger radius merges them; a lower class threshold admits class 2 (mean probability 0.28)
    [merged] = detect_instances(handcrafted_output(), (100, 100), config=FusionConfig(radius=0.6, class_threshold=0.25))
    assert [(i.class_index, i.cells.tolist()) for i in merged] == [(1, [0, 1, 2, 4]), (2, [5])]


def test_nf_takes_all_keypoints_of_the_cell_nearest_the_centroid_of_the_cells():
    [[instance]] = detect_instances(handcrafted_output(), (100, 100), single_instance=True)
    # cells 0, 1, 4 have centres (16.7, 25), (50, 25), (50, 75) px: centroid (38.9, 41.7) -> cell 1
    corr = select_correspondences(instance, np.zeros((2, 3)), "NF")
    assert instance.cells[corr.cell_index].tolist() == [1, 1]
    assert corr.keypoint_index.tolist() == [0, 1]


def authors_selection(output: SegPoseOutput, image_size, kp3d: np.ndarray, rounds: int) -> dict:
    """The fusion of reference/README.md, written as literally as possible with loops (NumPy).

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


# --------------------------------------------------------------------------------------------
# poses from synthetic outputs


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
    scene.corrupt(grid_mask(slice(rows.start, rows.start + 2), cols), error_px=30.0, conf_logit=8.0)  # confident, wrong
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


# --------------------------------------------------------------------------------------------
# RANSAC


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


# --------------------------------------------------------------------------------------------
# reuse by the end-to-end mode, argument checks


def test_selected_candidates_keep_the_autograd_graph():
    out = handcrafted_output()
    out.kp_offsets.requires_grad_(True)
    out.conf_logits.requires_grad_(True)
    [[instance]] = detect_instances(out, (100, 100), single_instance=True)
    corr = select_correspondences(instance, np.zeros((2, 3)), "B-2")
    (corr.x2d.sum() + corr.weight.sum()).backward()
    # each selected (cell, keypoint) receives d x2d / d offset = W / 10 = 10 px per regression unit
    grad = out.kp_offsets.grad[0].permute(2, 3, 0, 1).reshape(6, 2, 2)
    assert grad[[0, 1, 1, 0], [0, 1, 0, 1]].eq(10.0).all()
    assert grad.abs().sum() == 4 * 2 * 10.0
    assert out.conf_logits.grad[0].flatten(1).T.ne(0).sum() == 4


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
    with pytest.raises(ValueError, match="min_correspondences"):
        FusionConfig(min_correspondences=3)

"""End-to-end fine-tuning: the pose loss decreases and its gradients reach keypoints and confidences."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from e2e_segpose.losses import SegPoseLoss, pose_loss
from e2e_segpose.model import SegPoseNet
from e2e_segpose.train.dataset import TrainingSet, collate
from e2e_segpose.train.finetune import E2EConfig, PoseTerm, load_e2e_recipe


def test_pose_loss_by_hand():
    points = torch.tensor([[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]], dtype=torch.float64)
    eye, zero = torch.eye(3, dtype=torch.float64)[None], torch.zeros(1, 3, dtype=torch.float64)
    shifted = torch.tensor([[0.0, 0.02, 0.0]], dtype=torch.float64)
    d = torch.tensor([0.2], dtype=torch.float64)
    # a pure translation of 2 cm: ADD = 0.02 m = 0.1 diameters, and ADD-S is the same here
    assert float(pose_loss(eye, shifted, eye, zero, points, d, torch.tensor([False]))) == pytest.approx(0.1)
    # swapping the two points is free for ADD-S, costs 0.1 m per point for ADD
    flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))[None]
    t_flip = torch.tensor([[0.1, 0.0, 0.0]], dtype=torch.float64)
    assert float(pose_loss(flip, t_flip, eye, zero, points, d, torch.tensor([True]))) == pytest.approx(0.0, abs=1e-12)
    assert float(pose_loss(flip, t_flip, eye, zero, points, d, torch.tensor([False]))) == pytest.approx(0.5)
    assert float(pose_loss(eye, shifted * 100, eye, zero, points, d, torch.tensor([False]), cap=1.0)) == 1.0


@pytest.mark.parametrize("symmetric", [False, True])
def test_pose_losses_equal_the_metrics_they_train_for(symmetric):
    """On points where the nearest-point direction matters, the losses are the evaluation's numbers."""
    from e2e_segpose.geometry import random_rotation
    from e2e_segpose.losses import reprojection_pose_loss
    from e2e_segpose.metrics import add, adds, rep

    rng = np.random.default_rng(0)
    points = rng.normal(scale=0.05, size=(60, 3)) * [1.0, 0.5, 0.2]  # anisotropic: ADD-S(a, b) != ADD-S(b, a)
    R_gt, t_gt = random_rotation(rng), np.array([0.02, -0.01, 0.8])
    R, t = random_rotation(rng), t_gt + [0.03, 0.0, 0.1]
    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    diameter = 0.3
    as_batch = [torch.from_numpy(np.asarray(x, dtype=np.float64))[None] for x in (R, t, R_gt, t_gt, points)]
    sym = torch.tensor([symmetric])
    metric = (adds if symmetric else add)(R, t, R_gt, t_gt, points)
    assert abs(adds(R, t, R_gt, t_gt, points) - adds(R_gt, t_gt, R, t, points)) > 1e-4  # the test can tell
    loss = pose_loss(*as_batch, torch.tensor([diameter], dtype=torch.float64), sym, cap=100.0)
    assert float(loss) * diameter == pytest.approx(metric, rel=1e-9)
    K_t = torch.from_numpy(K)[None]
    loss_px = reprojection_pose_loss(*as_batch, K_t, sym, cap=100.0)
    assert float(loss_px) * 10.0 == pytest.approx(rep(R, t, R_gt, t_gt, K, points, symmetric=symmetric), rel=1e-9)


@pytest.fixture
def tiny_batch(tiny_root, tiny_recipe):
    """The first two tiny images as a training batch."""
    from e2e_segpose.data.bop_dataset import BopDataset

    samples = BopDataset(tiny_root, "train")
    dataset = TrainingSet(samples, samples.objects, tiny_recipe(), augment=False)
    return samples.objects, collate([dataset[0], dataset[1]])


def _regression_weight(model: SegPoseNet) -> torch.Tensor:
    return next(p for name, p in model.reg_stream.out.named_parameters() if name.endswith("weight"))


@pytest.mark.parametrize("kind", ["add", "reprojection"])
def test_few_steps_decrease_the_pose_loss_and_reach_keypoints_and_confidences(tiny_batch, kind):
    objects, batch = tiny_batch
    torch.manual_seed(0)
    model = SegPoseNet(len(objects), backbone="tiny")
    # first overfit the batch with the paper's losses so that RANSAC-EPnP has a start
    criterion = SegPoseLoss(torch.ones(len(objects) + 1))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(150):
        opt.zero_grad()
        criterion(model(batch.images), batch.cls, batch.kp2d).total.backward()
        opt.step()

    cap = 1.0 if kind == "add" else 10.0
    term = PoseTerm(objects, (128, 96), E2EConfig(min_cells=2, pose_loss=kind, loss_cap=cap))
    opt = torch.optim.SGD(model.parameters(), lr=1e-4 if kind == "add" else 5e-4)
    losses = []
    for step in range(8):
        opt.zero_grad()
        pose = term(model(batch.images), batch)
        assert pose["pose_used"] >= 2, pose
        pose["loss_pose"].backward()
        if step == 0:
            grad = _regression_weight(model).grad  # (3N, C, 1, 1): N confidences, N x, N y
            n = model.num_keypoints
            assert grad[:n].abs().sum() > 0, "no gradient reached the confidence outputs"
            assert grad[n:].abs().sum() > 0, "no gradient reached the keypoint outputs"
        assert 0 <= pose["pose_capped"] <= pose["pose_used"]
        losses.append(float(pose["loss_pose"].detach()))
        opt.step()
    assert losses[-1] < 0.8 * losses[0], losses
    # a cap below every loss: all used instances are capped, so the pose term gives no gradient
    capped_term = PoseTerm(objects, (128, 96), E2EConfig(min_cells=2, pose_loss=kind, loss_cap=1e-9))
    capped = capped_term(model(batch.images), batch)
    assert capped["pose_capped"] == capped["pose_used"] > 0


def test_e2e_recipes_load_and_reject_unknown_keys(tmp_path):
    recipe, config = load_e2e_recipe("e2e_demo")
    assert recipe.model.backbone == "tiny" and config.pose_weight > 0
    assert load_e2e_recipe("e2e_lmo")[0].model.backbone == "darknet53"
    bad = tmp_path / "bad.toml"
    bad.write_text("[e2e]\npose_wieght = 1.0\n")
    with pytest.raises(ValueError, match="pose_wieght"):
        load_e2e_recipe(bad)


def test_reprojection_pose_loss_by_hand():
    from e2e_segpose.losses import reprojection_pose_loss

    points = torch.tensor([[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]], dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)[None]
    K = torch.tensor([[[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]], dtype=torch.float64)
    t_gt = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    # a lateral shift of 1 cm at 1 m is 5 px for both points: 0.5 units of 10 px
    shifted = t_gt + torch.tensor([[0.01, 0.0, 0.0]], dtype=torch.float64)
    loss = float(reprojection_pose_loss(eye, shifted, eye, t_gt, points, K, torch.tensor([False])))
    assert loss == pytest.approx(0.5)
    # a depth error moves the projections much less than ADD would say: 0 px for the centre point
    deeper = t_gt + torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    loss = float(reprojection_pose_loss(eye, deeper, eye, t_gt, points, K, torch.tensor([False])))
    assert loss == pytest.approx((0 + (50 - 25)) / 2 / 10)
    behind = t_gt - torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64)
    assert torch.isfinite(reprojection_pose_loss(eye, behind, eye, t_gt, points, K, torch.tensor([False]))).all()


def test_pose_term_counts_every_known_instance_and_skips_small_and_unknown_ones(tiny_batch):
    from dataclasses import replace

    objects, batch = tiny_batch
    torch.manual_seed(0)
    output = SegPoseNet(len(objects), backbone="tiny")(batch.images)
    known = int((batch.inst_class > 0).sum())
    assert known > 0
    too_small = PoseTerm(objects, (128, 96), E2EConfig(min_cells=10**6))(output, batch)
    assert (float(too_small["pose_seen"]), float(too_small["pose_used"])) == (known, 0.0)
    assert float(too_small["loss_pose"].detach()) == 0.0
    unknown = replace(batch, inst_class=torch.zeros_like(batch.inst_class))
    assert float(PoseTerm(objects, (128, 96), E2EConfig(min_cells=1))(output, unknown)["pose_seen"]) == 0.0

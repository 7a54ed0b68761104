"""Losses: each term against hand-computed values on a 2 x 2 grid, gradients, normalisation; the pose losses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from e2e_segpose.geometry import random_rotation
from e2e_segpose.losses import (
    SegPoseLoss,
    confidence_loss,
    focal_loss,
    pose_loss,
    position_loss,
    reprojection_pose_loss,
)
from e2e_segpose.metrics import add, adds, rep
from e2e_segpose.model.output import SegPoseOutput

NAN = float("nan")
WEIGHTS = torch.tensor([0.5, 2.0, 3.0])


def tiny_batch() -> tuple[SegPoseOutput, torch.Tensor, torch.Tensor]:
    """B = 1, a 2 x 2 grid, K = 2 object classes, N = 2 keypoints.

    Cell centres (regression units): (0,0) -> (2.5, 2.5), (0,1) -> (7.5, 2.5), (1,0) -> (2.5, 7.5).
    Labels: (0,0) background, (0,1) class 1, (1,0) class 2, (1,1) background.
    Class probabilities from logits ln(a, b, c): (0,0) (2,1,1)/4, (0,1) (1,3,1)/5,
    (1,0) (2,1,1)/4, (1,1) (1,1,1)/3.
    Keypoint residuals c + h - g:
      (0,1): kp0 (7.5, 2.5) + (0.5, -0.5) - (7, 2)   = (1, 0);   kp1 (7.5, 2.5) + 0 - (7.5, 3) = (0, -0.5)
      (1,0): kp0 (2.5, 7.5) + (1, 1) - (3, 8)        = (0.5, 0.5); kp1 (2.5, 7.5) + (-1, 0) - (0.5, 7.5) = (1, 0)
    Confidences: (0,1) (0.5, 0.75), (1,0) (0.75, 0.5). Background targets are NaN.
    """
    probs = {(0, 0): (2, 1, 1), (0, 1): (1, 3, 1), (1, 0): (2, 1, 1), (1, 1): (1, 1, 1)}
    seg = torch.zeros(1, 3, 2, 2)
    for (i, j), abc in probs.items():
        seg[0, :, i, j] = torch.log(torch.tensor(abc, dtype=torch.float32))
    cls = torch.tensor([[[0, 1], [2, 0]]])
    offsets = torch.zeros(1, 2, 2, 2, 2)  # (B, N, 2, S_h, S_w)
    offsets[0, :, :, 0, 1] = torch.tensor([[0.5, -0.5], [0.0, 0.0]])
    offsets[0, :, :, 1, 0] = torch.tensor([[1.0, 1.0], [-1.0, 0.0]])
    target = torch.full((1, 2, 2, 2, 2), NAN)  # (B, S_h, S_w, N, 2)
    target[0, 0, 1] = torch.tensor([[7.0, 2.0], [7.5, 3.0]])
    target[0, 1, 0] = torch.tensor([[3.0, 8.0], [0.5, 7.5]])
    conf = torch.zeros(1, 2, 2, 2)
    conf[0, 1, 0, 1] = math.log(3.0)  # sigmoid -> 0.75
    conf[0, 0, 1, 0] = math.log(3.0)
    return SegPoseOutput(seg, offsets, conf), cls, target


def focal(p: float, gamma: float = 2.0) -> float:
    return -((1 - p) ** gamma) * math.log(p)


def test_focal_loss_by_hand():
    out, cls, _ = tiny_batch()
    # target classes 0, 1, 2, 0 with probabilities 1/2, 3/5, 1/4, 1/3; weights 0.5, 2, 3, 0.5
    expected = (0.5 * focal(1 / 2) + 2.0 * focal(3 / 5) + 3.0 * focal(1 / 4) + 0.5 * focal(1 / 3)) / 6.0
    assert focal_loss(out.seg_logits, cls, WEIGHTS).item() == pytest.approx(expected, rel=1e-6)
    expected_g1 = (0.5 * focal(1 / 2, 1) + 2.0 * focal(3 / 5, 1) + 3.0 * focal(1 / 4, 1) + 0.5 * focal(1 / 3, 1)) / 6.0
    assert focal_loss(out.seg_logits, cls, WEIGHTS, gamma=1.0).item() == pytest.approx(expected_g1, rel=1e-6)


def test_position_loss_by_hand():
    out, cls, target = tiny_batch()
    # L1 sums: cell (0,1) 1 + 0.5 = 1.5 (weight 2), cell (1,0) 1 + 1 = 2 (weight 3)
    expected = (2.0 * 1.5 + 3.0 * 2.0) / 5.0
    assert position_loss(out.kp_offsets, target, cls, WEIGHTS).item() == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("tau", [0.5, 2.0])
def test_confidence_loss_by_hand(tau):
    out, cls, target = tiny_batch()
    # residual norms: (0,1) 1 and 0.5; (1,0) sqrt(0.5) and 1
    cell_01 = abs(0.5 - math.exp(-tau)) + abs(0.75 - math.exp(-tau * 0.5))
    cell_10 = abs(0.75 - math.exp(-tau * math.sqrt(0.5))) + abs(0.5 - math.exp(-tau))
    expected = (2.0 * cell_01 + 3.0 * cell_10) / 5.0
    got = confidence_loss(out.conf_logits, out.kp_offsets, target, cls, WEIGHTS, tau=tau)
    assert got.item() == pytest.approx(expected, rel=1e-6)


def test_total_is_seg_plus_beta_pos_plus_gamma_conf():
    out, cls, target = tiny_batch()
    terms = SegPoseLoss(WEIGHTS, beta=2.0, gamma=0.5, tau=1.0)(out, cls, target)
    assert terms.seg.item() == pytest.approx(focal_loss(out.seg_logits, cls, WEIGHTS).item())
    assert terms.pos.item() == pytest.approx(1.8, rel=1e-6)
    assert terms.conf.item() == pytest.approx(
        confidence_loss(out.conf_logits, out.kp_offsets, target, cls, WEIGHTS, tau=1.0).item()
    )
    assert terms.total.item() == pytest.approx(terms.seg.item() + 2.0 * 1.8 + 0.5 * terms.conf.item(), rel=1e-6)
    expected = {name: getattr(terms, name).item() for name in ("total", "seg", "pos", "conf")}
    assert terms.as_dict() == pytest.approx(expected)


def test_regression_gradients_are_exactly_zero_at_background_cells():
    out, cls, target = tiny_batch()
    out.kp_offsets.requires_grad_(True)
    out.conf_logits.requires_grad_(True)
    out.seg_logits.requires_grad_(True)
    terms = SegPoseLoss(WEIGHTS)(out, cls, target)
    terms.total.backward()
    assert torch.isfinite(terms.total)  # NaN targets at background cells are never read
    background = (cls == 0)[0]
    for grad in (out.kp_offsets.grad[0], out.conf_logits.grad[0]):
        assert torch.isfinite(grad).all()
        assert (grad[..., background] == 0).all()
        assert (grad[..., ~background] != 0).any(dim=0).all()
    assert (out.seg_logits.grad[0][:, background] != 0).all()  # the segmentation sees every cell


def test_confidence_target_is_detached():
    out, cls, target = tiny_batch()
    out.kp_offsets.requires_grad_(True)
    out.conf_logits.requires_grad_(True)
    confidence_loss(out.conf_logits, out.kp_offsets, target, cls, WEIGHTS).backward()
    assert out.kp_offsets.grad is None or (out.kp_offsets.grad == 0).all()
    assert (out.conf_logits.grad != 0).any()


def test_focal_loss_with_gamma_zero_is_weighted_cross_entropy():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 5, 4, 6, generator=g)
    labels = torch.randint(0, 5, (3, 4, 6), generator=g)
    weights = torch.rand(5, generator=g) + 0.1
    expected = F.cross_entropy(logits, labels, weight=weights)
    assert focal_loss(logits, labels, weights, gamma=0.0).item() == pytest.approx(expected.item(), rel=1e-6)


def test_gradients_match_finite_differences():
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(1, 3, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    labels = torch.randint(0, 3, (1, 3, 3), generator=g)
    labels[0, 0, 0] = 1
    weights = torch.tensor([0.5, 2.0, 3.0], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: focal_loss(x, labels, weights), (logits,))
    offsets = torch.randn(1, 2, 2, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    kp_target = torch.rand(1, 3, 3, 2, 2, generator=g, dtype=torch.float64) * 10
    assert torch.autograd.gradcheck(lambda h: position_loss(h, kp_target, labels, weights), (offsets,))
    conf = torch.randn(1, 2, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda s: confidence_loss(s, offsets.detach(), kp_target, labels, weights), (conf,)
    )


def cat_batches(*batches):
    outs, clss, targets = zip(*batches)
    fields = zip(*((o.seg_logits, o.kp_offsets, o.conf_logits) for o in outs))
    return SegPoseOutput(*(torch.cat(f) for f in fields)), torch.cat(clss), torch.cat(targets)


def test_normalisation_is_a_mean_over_cells_and_invariant_to_weight_scale():
    loss = SegPoseLoss(WEIGHTS)
    base = loss(*tiny_batch())
    twice = loss(*cat_batches(tiny_batch(), tiny_batch()))
    for a, b in ((base.seg, twice.seg), (base.pos, twice.pos), (base.conf, twice.conf)):
        assert b.item() == pytest.approx(a.item(), rel=1e-6)
    # an extra image without objects changes L_seg but not the regression terms
    out, cls, target = tiny_batch()
    empty = (SegPoseOutput(out.seg_logits, out.kp_offsets + 3.0, out.conf_logits - 1.0), torch.zeros_like(cls), target)
    padded = loss(*cat_batches(tiny_batch(), empty))
    assert padded.pos.item() == pytest.approx(base.pos.item(), rel=1e-6)
    assert padded.conf.item() == pytest.approx(base.conf.item(), rel=1e-6)
    assert padded.seg.item() != pytest.approx(base.seg.item(), rel=1e-3)
    scaled = SegPoseLoss(WEIGHTS * 10)(*tiny_batch())
    assert scaled.total.item() == pytest.approx(base.total.item(), rel=1e-6)


def test_no_foreground_gives_zero_regression_terms_without_nan():
    out, _, target = tiny_batch()
    out.kp_offsets.requires_grad_(True)
    cls = torch.zeros(1, 2, 2, dtype=torch.long)
    terms = SegPoseLoss(WEIGHTS)(out, cls, target)
    assert terms.pos.item() == 0.0 and terms.conf.item() == 0.0
    assert torch.isfinite(terms.total)
    terms.total.backward()
    assert (out.kp_offsets.grad == 0).all()


def test_shape_and_value_checks_name_the_argument():
    out, cls, target = tiny_batch()
    loss = SegPoseLoss(WEIGHTS)
    with pytest.raises(ValueError, match="kp_target"):
        loss(out, cls, target[..., :1, :])
    with pytest.raises(ValueError, match="cls_target"):
        loss(out, cls.float(), target)
    with pytest.raises(ValueError, match="cls_target"):
        loss(out, cls + 2, target)
    with pytest.raises(ValueError, match="class_weights"):
        focal_loss(out.seg_logits, cls, WEIGHTS[:2])
    with pytest.raises(ValueError, match="class_weights"):
        SegPoseLoss(torch.tensor([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="conf_logits"):
        loss(SegPoseOutput(out.seg_logits, out.kp_offsets, out.conf_logits[:, :1]), cls, target)
    with pytest.raises(ValueError, match="kp_offsets"):
        position_loss(out.kp_offsets[:, :, :1], target, cls, WEIGHTS)
    with pytest.raises(ValueError, match="tau"):
        SegPoseLoss(WEIGHTS, tau=0.0)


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


def test_reprojection_pose_loss_by_hand():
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

"""The ``wpnp`` strategy: B-n RANSAC-EPnP refined by the weighted PnP over all candidates."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from e2e_segpose.estimate import estimate_poses
from e2e_segpose.fusion.instances import detach_to_cpu, detect_instances, instance_from_cells
from e2e_segpose.fusion.types import FusionConfig
from e2e_segpose.geometry import project_points
from e2e_segpose.layers import RobustKernel, weighted_pnp
from e2e_segpose.wpnp import (
    ORACLE_SCALE_PX,
    candidate_problem,
    normalise_weights,
    pnp_concentration,
    refine_estimates,
    refine_poses,
    stacked_candidates,
    truth_weights,
)

from synthetic_outputs import BOX, CAMERA, IMAGE_SIZE, one_object_scene, with_gradients


def _reprojection_error(R, t, R_gt, t_gt) -> float:
    errors = project_points(BOX, CAMERA, R, t) - project_points(BOX, CAMERA, R_gt, t_gt)
    return float(np.linalg.norm(errors, axis=1).mean())


def test_wpnp_recovers_the_pose_and_uses_every_candidate():
    scene, R, t, kp, rows, cols = one_object_scene(np.random.default_rng(3))
    output = scene.output()
    [[estimate]] = estimate_poses(output, BOX[None], CAMERA, IMAGE_SIZE, "wpnp")
    cells = (rows.stop - rows.start) * (cols.stop - cols.start)
    assert estimate.num_correspondences == cells * len(BOX)
    assert _reprojection_error(estimate.R, estimate.t, R, t) < 0.2


def test_wpnp_averages_noise_better_than_b10():
    """With many equally noisy cells, weighting all of them beats keeping 10 per keypoint."""
    wins, errors = 0, []
    for seed in range(6):
        scene, R, t, kp, rows, cols = one_object_scene(np.random.default_rng(seed))
        scene.paint(1, kp, rows, cols, noise_px=4.0)
        output = scene.output()
        err = {}
        for strategy in ("B-10", "wpnp"):
            [[estimate]] = estimate_poses(output, BOX[None], CAMERA, IMAGE_SIZE, strategy)
            err[strategy] = _reprojection_error(estimate.R, estimate.t, R, t)
        wins += err["wpnp"] < err["B-10"]
        errors.append(err)
    assert wins >= 5, errors
    assert np.mean([e["wpnp"] for e in errors]) < 0.7 * np.mean([e["B-10"] for e in errors])


def test_low_confidence_outliers_barely_move_the_weighted_pose():
    scene, R, t, kp, rows, cols = one_object_scene(np.random.default_rng(1))
    bad = np.zeros((scene.s_h, scene.s_w), dtype=bool)
    bad[rows.start : rows.start + 2, cols] = True
    scene.corrupt(bad, error_px=40.0, conf_logit=-7.0)  # s ~ 1e-3
    [[estimate]] = estimate_poses(scene.output(), BOX[None], CAMERA, IMAGE_SIZE, "wpnp")
    assert _reprojection_error(estimate.R, estimate.t, R, t) < 0.5


def test_refinement_keeps_the_start_where_the_weighted_pnp_does_not_converge():
    scene, R, t, *_ = one_object_scene(np.random.default_rng(5))
    [[instance]] = detect_instances(scene.output(), IMAGE_SIZE)
    [[start]] = estimate_poses(scene.output(), BOX[None], CAMERA, IMAGE_SIZE, "B-10")
    kp3d, K = torch.from_numpy(BOX[None]), torch.from_numpy(CAMERA)
    [refined] = refine_estimates([(start, instance)], kp3d, K)
    candidates = instance.num_cells * len(BOX)  # all weighted, none rejected
    assert refined.num_correspondences == candidates and refined.inliers.tolist() == list(range(candidates))
    assert _reprojection_error(refined.R, refined.t, R, t) < 0.2
    zero = instance_from_cells(scene.output(), 0, instance.cells, 1, IMAGE_SIZE)
    zero = type(zero)(**{**zero.__dict__, "confidences": torch.zeros_like(zero.confidences)})  # no usable point
    [kept] = refine_estimates([(start, zero)], kp3d, K)
    assert kept is start
    assert refine_estimates([], kp3d, K) == []


def test_the_iteration_cap_reaches_the_solver_and_an_unfinished_solve_keeps_the_start():
    scene, R, t, *_ = one_object_scene(np.random.default_rng(5))
    [[instance]] = detect_instances(scene.output(), IMAGE_SIZE)
    [[start]] = estimate_poses(scene.output(), BOX[None], CAMERA, IMAGE_SIZE, "B-10")
    far = replace(start, t=start.t + np.array([0.004, -0.002, 0.01]))  # 1 cm too deep: more than one step away
    kp3d, K = torch.from_numpy(BOX[None]), torch.from_numpy(CAMERA)
    [capped] = refine_estimates([(far, instance)], kp3d, K, FusionConfig(wpnp_max_iters=1))
    assert capped is far
    [refined] = refine_estimates([(far, instance)], kp3d, K, FusionConfig())
    assert _reprojection_error(refined.R, refined.t, R, t) < 0.2


def test_stacking_padding_top_k_and_weight_normalisation_keep_gradients():
    output = with_gradients(one_object_scene(np.random.default_rng(4))[0].output())
    [[inst]] = detect_instances(output, IMAGE_SIZE)
    small = instance_from_cells(output, 0, inst.cells[:3], 1, IMAGE_SIZE)
    x3d, x2d, w = stacked_candidates([inst, small], [torch.from_numpy(BOX)] * 2)
    n = len(BOX)
    assert x2d.shape == (2, n, inst.num_cells, 2) and x3d.dtype == x2d.dtype == torch.float32
    assert (w[1, :, 3:] == 0).all() and (w[1, :, :3] > 0).all()
    torch.testing.assert_close(x2d[1, :, :3], small.keypoints.transpose(0, 1))
    torch.testing.assert_close(x3d[1], torch.from_numpy(BOX).float())
    (x2d.sum() + w.sum()).backward()
    assert output.kp_offsets.grad.abs().sum() > 0 and output.conf_logits.grad.abs().sum() > 0
    _, top_x2d, top_w = stacked_candidates([inst], [torch.from_numpy(BOX)], top=2)
    best = inst.confidences.detach().topk(2, dim=0)
    torch.testing.assert_close(top_w[0], best.values.T)
    torch.testing.assert_close(top_x2d[0, 3], inst.keypoints.detach()[best.indices[:, 3], 3])
    wn = normalise_weights(torch.tensor([[2.0, 4.0, 0.0], [1.0, 1.0, 1.0]]))
    torch.testing.assert_close(wn, torch.tensor([[2 / 3, 4 / 3, 0.0], [1.0, 1.0, 1.0]]))
    stacked = normalise_weights(torch.tensor([[[2.0, 0.0], [4.0, 0.0]]]))  # (I, N, C): mean over non-zero entries
    torch.testing.assert_close(stacked, torch.tensor([[[2 / 3, 0.0], [4 / 3, 0.0]]]))


@pytest.mark.parametrize("robust", [None, RobustKernel("cauchy", 2.0)], ids=["l2", "cauchy"])
def test_stacked_candidates_give_the_pose_and_gradients_of_the_flat_problem(robust):
    """Candidates stacked per keypoint: the pose and gradients of the weighted PnP over all C N points."""
    scene, *_ = one_object_scene(np.random.default_rng(6))
    noisy = np.zeros((scene.s_h, scene.s_w), dtype=bool)
    noisy[: scene.s_h // 2] = True
    scene.corrupt(noisy, error_px=3.0, conf_logit=-1.0)  # residuals, and unequal weights
    output = with_gradients(scene.output())
    [[inst]] = detect_instances(output, IMAGE_SIZE)
    [[start]] = estimate_poses(scene.output(), BOX[None], CAMERA, IMAGE_SIZE, "B-10")
    kp3d, K = [torch.from_numpy(BOX)], torch.from_numpy(CAMERA)
    R0, t0 = torch.from_numpy(start.R)[None], torch.from_numpy(start.t)[None]
    stacked = refine_poses([inst], kp3d, R0, t0, K, robust=robust)
    x2d = inst.keypoints.double().reshape(1, -1, 2)  # cell-major: candidate c of keypoint n at c N + n
    x3d = torch.from_numpy(BOX).repeat(inst.num_cells, 1)[None]
    weight = normalise_weights(inst.confidences.double().reshape(1, -1))
    flat = weighted_pnp(x3d, x2d, weight, K.double(), R0, t0, robust=robust)
    assert stacked.converged.all() and flat.converged.all()
    # both stop where the decrease of the cost (the candidates scatter included) is below its rounding
    torch.testing.assert_close(stacked.R, flat.R, rtol=0, atol=1e-7)
    torch.testing.assert_close(stacked.t, flat.t, rtol=0, atol=1e-7)
    torch.testing.assert_close(stacked.cost, flat.cost, rtol=1e-8, atol=0)
    probe = torch.randn(3, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    grads = []
    for result in (stacked, flat):
        loss = (result.R[0] * probe[:, :3]).sum() + (result.t[0] * probe[:, 3]).sum()
        grads.append(torch.autograd.grad(loss, (output.kp_offsets, output.conf_logits), retain_graph=True))
    for a, b in zip(*grads):
        assert a.abs().sum() > 0
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6 * b.abs().max().item())


def test_inference_refinement_in_float32_agrees_with_the_float64_optimum():
    scene, *_ = one_object_scene(np.random.default_rng(7))
    noisy = np.zeros((scene.s_h, scene.s_w), dtype=bool)
    noisy[::2] = True
    scene.corrupt(noisy, error_px=3.0, conf_logit=-1.0)
    [[inst]] = detect_instances(scene.output(), IMAGE_SIZE)
    [[start]] = estimate_poses(scene.output(), BOX[None], CAMERA, IMAGE_SIZE, "B-10")
    kp3d, K = torch.from_numpy(BOX[None]), torch.from_numpy(CAMERA)
    [refined] = refine_estimates([(start, inst)], kp3d, K)
    config = FusionConfig()  # the default refinement: a robust kernel over every candidate
    assert config.wpnp_robust is not None
    R0, t0 = torch.from_numpy(start.R)[None], torch.from_numpy(start.t)[None]
    exact = refine_poses([inst], [kp3d[0]], R0, t0, K, robust=config.wpnp_robust)
    assert exact.converged.all() and refined.R.dtype == np.float64
    assert np.abs(refined.t - exact.t[0].numpy()).max() < 1e-5  # metres, at about 1 m
    assert np.abs(refined.R - exact.R[0].numpy()).max() < 1e-5
    assert np.abs(refined.t - start.t).max() > 1e-4  # it did move from the start


def test_the_instances_of_a_batch_of_images_are_refined_in_one_call(monkeypatch):
    """``wpnp`` on two images in one ``score`` call: one weighted PnP, the poses of two calls apart."""
    import e2e_segpose.estimate as estimate

    scenes = [one_object_scene(np.random.default_rng(seed))[0].output() for seed in (8, 9)]
    batch = type(scenes[0])(
        *(torch.cat(parts) for parts in zip(*(vars(o).values() for o in scenes)) if None not in parts)
    )
    cameras = np.stack([CAMERA, CAMERA * np.array([[1.1], [1.1], [1.0]])])  # a different camera per image
    apart = [estimate_poses(output, BOX[None], K, IMAGE_SIZE, "wpnp")[0] for output, K in zip(scenes, cameras)]
    calls = []
    refine = estimate.refine_estimates
    monkeypatch.setattr(estimate, "refine_estimates", lambda *a, **k: calls.append(len(a[0])) or refine(*a, **k))
    together = estimate_poses(batch, BOX[None], cameras, IMAGE_SIZE, "wpnp")
    assert calls == [2]
    for [alone], [joint] in zip(apart, together):
        np.testing.assert_allclose(joint.t, alone.t, atol=1e-6)
        np.testing.assert_allclose(joint.R, alone.R, atol=1e-6)


def _with_head(output, logits: torch.Tensor | None = None, scale: float = 0.0):
    """``output`` with weight-head outputs (``logits (B, N, 2, S_h, S_w)``, default 0) that take gradients."""
    b, n, _, s_h, s_w = output.kp_offsets.shape
    logits = torch.zeros(b, n, 2, s_h, s_w) if logits is None else logits
    return replace(
        output,
        pnp_logits=logits.clone().requires_grad_(True),
        pnp_scale_logits=torch.full((b, s_h, s_w), scale, requires_grad=True),
    )


def test_a_fresh_weight_head_gives_the_confidence_weights_and_the_same_wpnp_poses():
    scene, *_ = one_object_scene(np.random.default_rng(7))
    noisy = np.zeros((scene.s_h, scene.s_w), dtype=bool)
    noisy[: scene.s_h // 2] = True
    scene.corrupt(noisy, error_px=3.0, conf_logit=-1.0)
    output = scene.output()
    [[plain]] = detect_instances(output, IMAGE_SIZE)
    [[headed]] = detect_instances(_with_head(output), IMAGE_SIZE)
    kp3d = [torch.from_numpy(BOX)]
    _, _, weight = candidate_problem([plain], kp3d)
    _, _, head_weight = candidate_problem([headed], kp3d)
    assert head_weight.shape == (*weight.shape, 2)
    torch.testing.assert_close(head_weight, weight[..., None].expand_as(head_weight))
    [[a]] = estimate_poses(output, BOX[None], CAMERA, IMAGE_SIZE, "wpnp")
    [[b]] = estimate_poses(_with_head(output), BOX[None], CAMERA, IMAGE_SIZE, "wpnp")
    np.testing.assert_allclose(b.t, a.t, rtol=0, atol=1e-6)
    np.testing.assert_allclose(b.R, a.R, rtol=0, atol=1e-6)


def test_the_weight_heads_logits_weigh_each_axis_and_take_the_gradient_from_the_confidences():
    output = with_gradients(one_object_scene(np.random.default_rng(4))[0].output())
    logits = torch.randn(output.kp_offsets.shape, generator=torch.Generator().manual_seed(0)) * 3
    headed = _with_head(output, logits, scale=0.7)
    [[inst]] = detect_instances(headed, IMAGE_SIZE)
    _, _, weight = candidate_problem([inst], [torch.from_numpy(BOX)], weight_power=2.0)
    expected = inst.confidences.detach().double()[..., None] ** 2 * inst.pnp_logits.detach().double().exp()
    expected = (expected / expected.mean()).transpose(0, 1)[None]  # (1, N, C, 2), mean 1
    torch.testing.assert_close(weight, expected)
    weight.square().sum().backward()
    assert headed.pnp_logits.grad.abs().sum() > 0
    assert output.conf_logits.grad is None or output.conf_logits.grad.abs().sum() == 0
    concentration = pnp_concentration([inst])
    torch.testing.assert_close(concentration, torch.tensor([0.7]).exp())
    plain = detect_instances(output, IMAGE_SIZE)[0][0]
    with pytest.raises(ValueError, match="must all have the weight head's pnp_logits, or none"):
        candidate_problem([inst, plain], [torch.from_numpy(BOX)] * 2)
    assert pnp_concentration([plain]) is None
    [top] = detach_to_cpu([inst])
    torch.testing.assert_close(top.pnp_logits, inst.pnp_logits.detach())
    torch.testing.assert_close(top.pnp_scale_logits, inst.pnp_scale_logits.detach())


def _confidently_biased_scene(seed: int):
    """Every cell predicts the true keypoints at confidence 0.5, but the upper half of the rows, at
    confidence 0.98, predicts them drawn 15 % towards their centre (the object seen too far away)."""
    scene, R, t, kp, rows, cols = one_object_scene(np.random.default_rng(seed))
    scene.paint(1, kp, rows, cols, conf_logit=0.0)
    shrunk = kp.mean(0) + 0.85 * (kp - kp.mean(0))
    upper = slice(rows.start, (rows.start + rows.stop) // 2)
    scene.paint(1, shrunk, upper, cols, conf_logit=4.0)
    return scene, R, t


def test_oracle_weights_recover_the_pose_that_confidently_biased_candidates_move():
    scene, R, t = _confidently_biased_scene(8)
    output = scene.output()
    truth = [[(1, R, t)]]
    [[wpnp]] = estimate_poses(output, BOX[None], CAMERA, IMAGE_SIZE, "wpnp")
    [[oracle]] = estimate_poses(output, BOX[None], CAMERA, IMAGE_SIZE, "wpnp-oracle", ground_truth=truth)
    assert wpnp.t[2] > 1.1 * t[2]  # the confident cells win: the object is placed too far
    assert _reprojection_error(oracle.R, oracle.t, R, t) < 0.3 and abs(oracle.t[2] - t[2]) < 0.005
    [[five]] = estimate_poses(output, BOX[None], CAMERA, IMAGE_SIZE, "wpnp-oracle-5", ground_truth=truth)
    assert abs(five.t[2] - t[2]) < 0.005
    # least squares whatever the kernel of wpnp: the same pose under the Cauchy and the l2 setting
    l2 = FusionConfig(wpnp_kernel="l2")
    [[same]] = estimate_poses(output, BOX[None], CAMERA, IMAGE_SIZE, "wpnp-oracle", ground_truth=truth, config=l2)
    np.testing.assert_array_equal(same.t, oracle.t)
    with pytest.raises(ValueError, match="oracle.*ground truth"):
        estimate_poses(output, BOX[None], CAMERA, IMAGE_SIZE, "wpnp-oracle")


def test_a_batch_refines_the_matched_instances_with_their_own_camera_and_keeps_the_others():
    """Two images with their own cameras, ground truth for the second only: the first keeps its B-10
    pose, the second gets the pose it gets alone (with its camera)."""
    scenes = [_confidently_biased_scene(seed) for seed in (8, 9)]
    outputs = [scene.output() for scene, _, _ in scenes]
    batch = type(outputs[0])(
        *(torch.cat(parts) for parts in zip(*(vars(o).values() for o in outputs)) if None not in parts)
    )
    cameras = np.stack([CAMERA, CAMERA * np.array([[1.1], [1.1], [1.0]])])
    truth = [(1, scenes[1][1], scenes[1][2])]
    [[start], _] = estimate_poses(batch, BOX[None], cameras, IMAGE_SIZE, "B-10")
    [[first], [second]] = estimate_poses(
        batch, BOX[None], cameras, IMAGE_SIZE, "wpnp-oracle", ground_truth=[[], truth]
    )
    [[alone]] = estimate_poses(outputs[1], BOX[None], cameras[1], IMAGE_SIZE, "wpnp-oracle", ground_truth=[truth])
    [[other_camera]] = estimate_poses(outputs[1], BOX[None], CAMERA, IMAGE_SIZE, "wpnp-oracle", ground_truth=[truth])
    np.testing.assert_array_equal(first.t, start.t)
    np.testing.assert_allclose(second.t, alone.t, atol=1e-6)
    np.testing.assert_allclose(second.R, alone.R, atol=1e-6)
    assert np.abs(other_camera.t - alone.t).max() > 0.01  # the camera matters: the batch used the right one


def test_an_instance_without_a_matched_ground_truth_keeps_its_start_pose():
    scene, R, t = _confidently_biased_scene(9)
    output = scene.output()
    [[b10]] = estimate_poses(output, BOX[None], CAMERA, IMAGE_SIZE, "B-10")
    [[kept]] = estimate_poses(output, BOX[None], CAMERA, IMAGE_SIZE, "wpnp-oracle", ground_truth=[[]])
    np.testing.assert_array_equal(kept.R, b10.R)
    np.testing.assert_array_equal(kept.t, b10.t)
    [[instance]] = detect_instances(output, IMAGE_SIZE)
    with pytest.raises(ValueError, match="truth_2d: one entry per estimate"):
        refine_estimates([(b10, instance)], torch.from_numpy(BOX[None]), torch.from_numpy(CAMERA), truth_2d=[])


def test_truth_weights_are_exp_of_the_error_over_the_scale_and_leave_padding_out():
    x2d = torch.tensor([[[[3.0, 4.0], [0.0, 2.0]]]])  # (I=1, N=1, C=2, 2): errors 5 and 2 px
    truth, used = torch.zeros(1, 1, 2), torch.ones(1, 1, 2, dtype=torch.bool)
    # relative to the instance's best candidate, which weighs 1
    torch.testing.assert_close(truth_weights(x2d, truth, used), torch.tensor([[[math.exp(-1.5), 1.0]]]))
    wider = torch.tensor([[[math.exp(-0.6), 1.0]]])
    torch.testing.assert_close(truth_weights(x2d, truth, used, scale=5.0), wider)
    with pytest.raises(ValueError, match="truth_2d \\(I, N, 2\\)"):
        truth_weights(x2d, torch.zeros(1, 2), used)
    with pytest.raises(ValueError, match="scale must be > 0"):
        truth_weights(x2d, truth, used, scale=0.0)
    # candidates 500 px off do not underflow in float32 (exp(-250) does); padding weighs 0
    far = torch.tensor([[[[500.0, 0.0], [502.0, 0.0], [0.0, 0.0]]]])
    some = torch.tensor([[[True, True, False]]])
    torch.testing.assert_close(truth_weights(far, truth, some), torch.tensor([[[1.0, math.exp(-1.0), 0.0]]]))
    output = one_object_scene(np.random.default_rng(4))[0].output()
    [[inst]] = detect_instances(output, IMAGE_SIZE)
    small = instance_from_cells(output, 0, inst.cells[:3], 1, IMAGE_SIZE)
    kp3d = [torch.from_numpy(BOX)] * 2
    _, x2d, _ = candidate_problem([inst, small], kp3d)
    exact = x2d[:, :, 0]  # each instance's first cell as the truth: its candidates weigh most
    _, _, weight = candidate_problem([inst, small], kp3d, truth_2d=exact)
    assert (weight[1, :, 3:] == 0).all() and (weight[1, :, :3] > 0).all()
    errors = (x2d[0] - exact[0, :, None]).norm(dim=-1)
    expected = torch.exp(-errors / ORACLE_SCALE_PX)  # the best candidate's error is 0: no shift
    torch.testing.assert_close(weight[0], expected / expected.mean())

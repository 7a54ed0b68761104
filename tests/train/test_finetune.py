"""End-to-end fine-tuning: the pose loss decreases and its gradients reach keypoints and confidences."""

from __future__ import annotations

import pytest
import torch

from e2e_segpose.losses import SegPoseLoss
from e2e_segpose.model import SegPoseNet
from e2e_segpose.train.dataset import TrainingSet, collate
from e2e_segpose.train.finetune import E2EConfig, PoseTerm, load_e2e_recipe
from e2e_segpose.train.recipe_files import RECIPES_DIR, load_recipe


@pytest.fixture
def tiny_batch(tiny_root, tiny_recipe):
    """The first two tiny images as a training batch."""
    from e2e_segpose.data.bop_dataset import BopDataset

    samples = BopDataset(tiny_root, "train")
    dataset = TrainingSet(samples, samples.objects, tiny_recipe(), augment=False)
    return samples.objects, collate([dataset[0], dataset[1]])


def _regression_weight(model: SegPoseNet) -> torch.Tensor:
    return next(p for name, p in model.reg_stream.out.named_parameters() if name.endswith("weight"))


def _overfit(objects, batch) -> SegPoseNet:
    """A tiny network overfit to the batch with the paper's losses, so that RANSAC-EPnP has a start."""
    torch.manual_seed(0)
    model = SegPoseNet(len(objects), backbone="tiny")
    criterion = SegPoseLoss(torch.ones(len(objects) + 1))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(150):
        opt.zero_grad()
        criterion(model(batch.images), batch.cls, batch.kp2d).total.backward()
        opt.step()
    return model


@pytest.mark.parametrize(
    "kind, extra",
    [
        ("add", {}),
        ("reprojection", {}),
        ("add", {"robust_kernel": "cauchy", "kl_weight": 1e-3, "kl_method": "laplace"}),
    ],
    ids=["add", "reprojection", "add-cauchy-kl"],
)
def test_few_steps_decrease_the_pose_loss_and_reach_keypoints_and_confidences(tiny_batch, kind, extra):
    objects, batch = tiny_batch
    model = _overfit(objects, batch)

    cap = 1.0 if kind == "add" else 10.0
    config = E2EConfig(min_cells=2, pose_loss=kind, loss_cap=cap, **extra)
    term = PoseTerm(objects, (128, 96), config)
    opt = torch.optim.SGD(model.parameters(), lr=1e-4 if kind == "add" else 5e-4)
    losses = []
    for step in range(8):
        opt.zero_grad()
        pose = term(model(batch.images), batch)
        assert pose["pose_used"] >= 2, pose
        assert (pose["loss_kl"] != 0) == (config.kl_weight > 0) and torch.isfinite(pose["loss_kl"])
        if step == 0 and config.kl_weight > 0:  # the KL term alone reaches both outputs too
            (kl_grad,) = torch.autograd.grad(pose["loss_kl"], _regression_weight(model), retain_graph=True)
            assert kl_grad[: model.num_keypoints].abs().sum() > 0 and kl_grad[model.num_keypoints :].abs().sum() > 0
        (pose["loss_pose"] + config.kl_weight * pose["loss_kl"]).backward()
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


def test_the_weight_head_starts_where_the_confidences_were_and_takes_their_place_in_the_pose_terms(tiny_batch):
    """A fresh head changes no pose; the pose loss then trains the head and the keypoints, not the
    confidences (the detection threshold stays the paper's), and L_kl reaches the head's scale."""
    objects, batch = tiny_batch
    model = _overfit(objects, batch)
    config = E2EConfig(min_cells=2, robust_kernel="cauchy", kl_weight=1e-3, kl_method="laplace", weight_head=True)
    term = PoseTerm(objects, (128, 96), config)
    without = term(model(batch.images), batch)
    model.add_pnp_weight_head()
    pose = term(model(batch.images), batch)
    assert pose["pose_used"] == without["pose_used"] >= 2
    torch.testing.assert_close(pose["loss_pose"], without["loss_pose"], rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(pose["loss_kl"], without["loss_kl"], rtol=1e-6, atol=1e-8)  # concentration exp(0)
    head = model.pnp_weight_head.conv.weight  # (2N + 1, C, 1, 1): N x 2 log-weights, the log-scale
    n = model.num_keypoints
    grads = torch.autograd.grad(pose["loss_pose"], [head, _regression_weight(model)], retain_graph=True)
    assert grads[0][: 2 * n].abs().sum() > 0 and grads[0][2 * n].abs().sum() == 0  # the scale is not in the pose
    assert grads[1][:n].abs().sum() == 0, "the pose loss reached the confidences"
    assert grads[1][n:].abs().sum() > 0, "no gradient reached the keypoint outputs"
    (kl_head,) = torch.autograd.grad(pose["loss_kl"], head)
    assert kl_head[2 * n].abs().sum() > 0 and kl_head[: 2 * n].abs().sum() > 0
    opt = torch.optim.SGD(model.parameters(), lr=1e-4)
    losses = []
    for _ in range(6):
        opt.zero_grad()
        pose = term(model(batch.images), batch)
        pose["loss_pose"].backward()
        losses.append(float(pose["loss_pose"].detach()))
        opt.step()
    assert losses[-1] < 0.9 * losses[0], losses


def test_e2e_recipes_load_and_reject_unknown_keys(tmp_path):
    recipe, config = load_e2e_recipe("e2e_demo")
    assert recipe.model == load_recipe("demo").model and config.pose_weight > 0  # it fine-tunes demo.pt
    assert load_e2e_recipe("e2e_lmo")[0].model.backbone == "darknet53"
    bad = tmp_path / "bad.toml"
    bad.write_text("[e2e]\npose_wieght = 1.0\n")
    with pytest.raises(ValueError, match="pose_wieght"):
        load_e2e_recipe(bad)
    bad.write_text("e2e = 3\n")
    with pytest.raises(ValueError, match=r"\[e2e\] must be a table"):
        load_e2e_recipe(bad)


@pytest.mark.parametrize("path", sorted(RECIPES_DIR.glob("e2e_demo*.toml")), ids=lambda p: p.stem)
def test_every_demo_finetuning_recipe_fits_the_demo_checkpoint(path):
    """Each shipped e2e_demo* recipe loads, is named after its file, and fits demo.pt's architecture and targets."""
    recipe, config = load_e2e_recipe(path)
    demo = load_recipe("demo")
    assert recipe.name == path.stem
    assert (recipe.model, recipe.data.canonical_symmetric) == (demo.model, demo.data.canonical_symmetric)
    assert config.pose_weight > 0


@pytest.mark.parametrize(
    "key, value",
    [
        ("init_conf_threshold", 2),
        ("init_strategy", "NF"),
        ("robust_kernel", "tukey"),
        ("robust_threshold", 0),
        ("kl_method", "exact"),
        ("kl_weight", -1.0),
        ("max_iters", 0),
        ("pose_loss", "l1"),
        ("loss_cap", "big"),
    ],
)
def test_e2e_settings_out_of_range_are_refused_on_load_naming_the_key(tmp_path, key, value):
    bad = tmp_path / "bad.toml"
    bad.write_text((RECIPES_DIR / "demo.toml").read_text() + f"\n[e2e]\n{key} = {value!r}\n".replace("'", '"'))
    with pytest.raises(ValueError, match=rf"bad.toml.*\[e2e\] {key}"):
        load_e2e_recipe(bad)


def test_a_recipe_without_an_e2e_table_is_refused_naming_it(tmp_path):
    with pytest.raises(ValueError, match=r"recipe 'demo' \(.*demo.toml\) has no \[e2e\] table"):
        load_e2e_recipe("demo")
    defaults = tmp_path / "defaults.toml"
    defaults.write_text((RECIPES_DIR / "demo.toml").read_text() + "\n[e2e]\n")
    assert load_e2e_recipe(defaults)[1] == E2EConfig()  # an empty table asks for the defaults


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


def test_finetuning_refuses_other_keypoint_targets_than_the_checkpoints(tiny_root, tiny_recipe, tmp_path):
    """A checkpoint trained on annotated poses is not fine-tuned on canonical ones (or the reverse)."""
    from dataclasses import replace

    from e2e_segpose.train.baseline import train_baseline
    from e2e_segpose.train.finetune import finetune

    recipe = tiny_recipe(epochs=1)
    train_baseline(recipe, tiny_root, tmp_path / "base")
    canonical = replace(recipe, data=replace(recipe.data, canonical_symmetric=True))
    with pytest.raises(ValueError, match="canonical_symmetric"):
        finetune(tmp_path / "base" / "checkpoint.pt", canonical, E2EConfig(), tiny_root, tmp_path / "ft")

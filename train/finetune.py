"""End-to-end fine-tuning: the baseline network trained through the weighted PnP on a pose loss.

For each ground-truth instance of a batch, the cells of its target mask give their N predicted
keypoints (pixels of the network input) with their confidences as weights; a B-n selection on
the detached predictions and seeded RANSAC-EPnP give the starting pose; the weighted PnP
(:func:`e2e_segpose.wpnp.refine_poses`, implicit gradients) gives the pose, and the pose loss
(:func:`e2e_segpose.losses.pose_loss`: ADD / ADD-S over the diameter, capped) is added to the
paper's losses, which stay as regularisers:

    L = seg_weight L_seg + beta L_pos + gamma L_conf + pose_weight L_pose + kl_weight L_kl

``L_kl`` (off by default) is the negative log-likelihood of the true pose under the distribution
the weighted PnP's cost defines (:func:`e2e_segpose.layers.pose_kl_loss`, Monte-Carlo or Laplace
log-partition), at the canonical pose of symmetric objects when the recipe trains on those; it
trains the weights on where the pose is and how sure it is. The weights are the confidences
normalised to mean 1 per instance, so the distribution's concentration is that of a 1 px noise
per candidate at the mean confidence. With ``weight_head`` the network gets the weight head
(:meth:`~e2e_segpose.model.SegPoseNet.add_pnp_weight_head`, zero at the start, so the first
step sees the confidence weights): the weights become the detached confidences times the
head's weight of each candidate's x and y (:func:`e2e_segpose.wpnp.candidate_problem`), so the
pose terms train the head and leave the confidences, and with them the detection threshold,
to ``L_conf``; the head's scale is ``L_kl``'s concentration.

The network runs as baseline training runs it (:func:`~e2e_segpose.train.baseline.training_forward`:
the recipe's ``precision`` and ``channels_last``). The weighted PnP minimises least squares or,
with ``robust_kernel``, a robust cost of each candidate's reprojection error (the kernel the
``wpnp`` strategy refines with, :class:`e2e_segpose.layers.RobustKernel`).

Guards: instances with fewer than ``min_cells`` cells, no RANSAC pose, or a weighted PnP that
did not converge are skipped (``L_pose`` is the mean over the rest, 0 if none); weights are
normalised per instance (mean 1) so the confidences can neither collapse nor explode through
the pose term; gradients are clipped (``[optim] grad_clip``). Logging, checkpoints, resume and
progress are those of baseline training (:mod:`e2e_segpose.train.loop`).

The recipe is a baseline recipe plus an ``[e2e]`` table (keys of :class:`E2EConfig`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch

from e2e_segpose.device import select_device
from e2e_segpose.fusion.instances import detach_to_cpu, group_cells, instance_from_cells
from e2e_segpose.fusion.ransac import ransac_epnp
from e2e_segpose.fusion.selection import select_correspondences
from e2e_segpose.fusion.types import FusionConfig, parse_strategy
from e2e_segpose.layers import RobustKernel, pose_kl_loss, weighted_pnp
from e2e_segpose.layers.pose_kl import KL_METHODS
from e2e_segpose.layers.robust import KERNELS
from e2e_segpose.losses import pose_loss, reprojection_pose_loss
from e2e_segpose.model import SegPoseNet, SegPoseOutput, load_checkpoint
from e2e_segpose.model.checkpoint import Checkpoint, ObjectRecord
from e2e_segpose.objects import ObjectModel
from e2e_segpose.recipe import Recipe, check_count
from e2e_segpose.symmetry import canonical_poses
from e2e_segpose.train.baseline import (
    epoch_loader,
    first_camera,
    paper_loss,
    prepare_model,
    training_forward,
    training_run,
)
from e2e_segpose.train.dataset import TrainingBatch, TrainingSet, training_split
from e2e_segpose.train.distributed import refuse_launch
from e2e_segpose.train.loop import fit
from e2e_segpose.train.recipe_files import load_recipe, recipe_path
from e2e_segpose.trained import match_objects
from e2e_segpose.wpnp import candidate_problem, pnp_concentration

__all__ = ["E2EConfig", "PoseTerm", "load_e2e_recipe", "finetune"]


@dataclass(frozen=True)
class E2EConfig:
    """The ``[e2e]`` table of a fine-tuning recipe.

    Attributes:
        pose_weight: lambda, weight of ``L_pose``.
        seg_weight: weight of ``L_seg`` (``beta``, ``gamma`` of ``[loss]`` weigh the others).
        init_strategy: selection for the RANSAC-EPnP start (``B-n``).
        init_conf_threshold: confidence a candidate needs to enter that selection. The cells
            come from the ground-truth mask here, so the inference threshold (0.5), which
            rejects unreliable detections, is not needed to find a start; 0 keeps every cell.
        min_cells: instances with fewer target cells are skipped.
        num_points: model points per object for the pose loss.
        pose_loss: ``"add"`` (:func:`~e2e_segpose.losses.pose_loss`: ADD / ADD-S over the
            diameter) or ``"reprojection"`` (:func:`~e2e_segpose.losses.reprojection_pose_loss`:
            REP in units of 10 px, which still gives gradient when poses are far off in depth).
        loss_cap: per-instance pose loss cap (diameters for ``add``, 10 px for ``reprojection``).
        max_iters: Levenberg-Marquardt iterations of the weighted PnP.
        robust_kernel: the weighted PnP's cost: ``"l2"`` (least squares), ``"huber"`` or ``"cauchy"``.
        robust_threshold: its threshold, pixels at the mean weight (weights normalised to mean 1
            per instance).
        kl_weight: weight of ``L_kl`` (0: off).
        kl_method: its log-partition, ``"mc"`` (importance sampling) or ``"laplace"``.
        kl_samples: importance samples per instance (``"mc"``).
        weight_head: give the network the weight head (:meth:`SegPoseNet.add_pnp_weight_head`;
            kept when the baseline has one): the weighted PnP then weighs each candidate's x and
            y by the detached confidence times the head's weight, the pose terms train the head
            instead of the confidences, and ``L_kl`` takes the head's scale as its concentration.

    Raises:
        ValueError: a setting out of its range, named.
    """

    pose_weight: float = 1.0
    seg_weight: float = 1.0
    init_strategy: str = "B-10"
    init_conf_threshold: float = 0.0
    min_cells: int = 4
    num_points: int = 128
    pose_loss: str = "add"
    loss_cap: float = 1.0
    max_iters: int = 30
    robust_kernel: str = "l2"
    robust_threshold: float = 2.0
    kl_weight: float = 0.0
    kl_method: str = "laplace"
    kl_samples: int = 64
    weight_head: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.weight_head, bool):
            raise ValueError(f"[e2e] weight_head must be true or false, got {self.weight_head!r}")
        for name in ("pose_weight", "seg_weight", "kl_weight"):
            if not (_number(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"[e2e] {name} must be a number >= 0, got {getattr(self, name)!r}")
        for name in ("loss_cap", "robust_threshold"):
            if not (_number(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"[e2e] {name} must be a positive number, got {getattr(self, name)!r}")
        if not (_number(self.init_conf_threshold) and 0 <= self.init_conf_threshold <= 1):
            raise ValueError(f"[e2e] init_conf_threshold is a probability in [0, 1], got {self.init_conf_threshold!r}")
        for name in ("min_cells", "num_points", "max_iters", "kl_samples"):
            check_count(f"[e2e] {name}", getattr(self, name))
        try:
            strategy = parse_strategy(self.init_strategy)
        except (ValueError, TypeError):
            strategy = None
        if strategy is None or strategy.kind != "B":
            raise ValueError(f"[e2e] init_strategy must be 'B-<n>' (e.g. 'B-10'), got {self.init_strategy!r}")
        if self.pose_loss not in ("add", "reprojection"):
            raise ValueError(f"[e2e] pose_loss must be 'add' or 'reprojection', got {self.pose_loss!r}")
        if self.robust_kernel not in KERNELS:
            raise ValueError(f"[e2e] robust_kernel must be one of {KERNELS}, got {self.robust_kernel!r}")
        if self.kl_method not in KL_METHODS:
            raise ValueError(f"[e2e] kl_method must be one of {KL_METHODS}, got {self.kl_method!r}")

    @property
    def robust(self) -> RobustKernel | None:
        """The weighted PnP's kernel, ``None`` for least squares."""
        return None if self.robust_kernel == "l2" else RobustKernel(self.robust_kernel, float(self.robust_threshold))


def _number(value: object) -> bool:
    """A finite int or float, not a bool."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def load_e2e_recipe(name_or_path: str | Path) -> tuple[Recipe, E2EConfig]:
    """A recipe with its ``[e2e]`` table (unknown keys in it are errors).

    Raises:
        ValueError: the recipe has no ``[e2e]`` table (a baseline recipe such as ``demo``: an
            empty ``[e2e]`` table asks for the defaults), or the table has unknown or bad keys.
    """
    path = recipe_path(name_or_path)
    recipe = load_recipe(path, extra_tables=("e2e",))
    allowed = {f.name for f in fields(E2EConfig)}
    if "e2e" not in recipe.extra:
        raise ValueError(
            f"recipe {recipe.name!r} ({path}) has no [e2e] table: fine-tuning needs one (keys {sorted(allowed)}; "
            "an empty [e2e] takes their defaults), as in the shipped e2e_demo and e2e_lmo"
        )
    if not isinstance(recipe.extra["e2e"], dict):
        raise ValueError(f"recipe {recipe.name!r} ({path}): [e2e] must be a table")
    table = dict(recipe.extra["e2e"])
    bad = set(table) - allowed
    if bad:
        raise ValueError(f"recipe {recipe.name!r}: unknown key(s) {sorted(bad)} in [e2e]; allowed {sorted(allowed)}")
    try:
        config = E2EConfig(**table)
    except ValueError as error:
        raise ValueError(f"recipe {recipe.name!r} ({path}): {error}") from None
    return recipe, config


class PoseTerm:
    """``L_pose`` of a batch (see the module docstring), with counts for the log.

    Args:
        objects: the network's objects, class ``k`` = ``objects[k - 1]``.
        input_size: network input ``(W, H)``; keypoints are in its pixels.
        config: the ``[e2e]`` settings.
        canonical_symmetric: the keypoints follow the canonical poses of symmetric objects
            (recipe ``[data]``): ``L_kl`` is taken at those.
        seed: of the Monte-Carlo draws of ``L_kl``.
    """

    def __init__(
        self,
        objects: list[ObjectModel],
        input_size: tuple[int, int],
        config: E2EConfig,
        canonical_symmetric: bool = False,
        seed: int = 0,
    ):
        self.input_size = input_size
        self.config = config
        self.symmetries = [o.symmetry if canonical_symmetric else None for o in objects]
        self.generator = torch.Generator().manual_seed(seed)
        self.keypoints = [torch.from_numpy(o.keypoints) for o in objects]
        rng = np.random.default_rng(0)
        count = min(config.num_points, *(len(o.points) for o in objects))
        chosen = [o.points[rng.choice(len(o.points), size=count, replace=False)] for o in objects]
        self.points = torch.from_numpy(np.stack(chosen))
        self.diameter = torch.tensor([o.diameter for o in objects], dtype=torch.float64)
        self.symmetric = torch.tensor([o.symmetric for o in objects])

    def __call__(self, output: SegPoseOutput, batch: TrainingBatch) -> dict[str, torch.Tensor]:
        """``{"loss_pose": L_pose, "loss_kl": L_kl, "pose_used": instances used, "pose_seen": instances
        seen, "pose_capped": used instances at the loss cap}`` (a capped instance gives no gradient).

        The device is waited for a fixed number of times per batch, not per instance: the
        instances' cells come from one ``nonzero`` over the batch's instance maps, and the
        RANSAC-EPnP starts from one copy of all the instances' candidates to the host.
        """
        fusion = FusionConfig(conf_threshold=self.config.init_conf_threshold)
        classes = batch.inst_class.cpu()  # (B, I)
        seen = int((classes > 0).sum())
        labels = batch.instance.flatten(1)  # (B, S_h * S_w) instance index per cell, -1 background
        image, cell = (labels >= 0).nonzero(as_tuple=True)  # row-major: instances' cells in increasing order
        candidates = []  # (instance on the output's device, (b, j, k))
        for b, j, group in group_cells(image, labels[image, cell], classes.shape[1]):
            k = int(classes[b, j])
            if k > 0 and group.numel() >= self.config.min_cells:
                candidates.append((instance_from_cells(output, b, cell[group], k, self.input_size), (b, j, k)))
        cameras = batch.K.cpu()
        instances, starts, truths = [], [], []
        for (inst, (b, j, k)), host in zip(candidates, detach_to_cpu([inst for inst, _ in candidates])):
            corr = select_correspondences(host, self.keypoints[k - 1], self.config.init_strategy, config=fusion)
            start = ransac_epnp(corr, cameras[b], config=fusion)
            if start is not None:
                instances.append(inst)
                starts.append(start)
                truths.append((b, j, k))
        zero = output.kp_offsets.sum() * 0.0
        if not instances:
            return {
                "loss_pose": zero,
                "loss_kl": zero,
                "pose_used": torch.tensor(0.0),
                "pose_seen": torch.tensor(float(seen)),
                "pose_capped": torch.tensor(0.0),
            }
        device = output.kp_offsets.device
        b_idx = torch.tensor([b for b, _, _ in truths], device=device)
        j_idx = torch.tensor([j for _, j, _ in truths], device=device)
        K = batch.K[b_idx]
        x3d, x2d, weight = candidate_problem(instances, [self.keypoints[k - 1] for _, _, k in truths])
        R0, t0 = (torch.from_numpy(np.stack(v)).to(x3d) for v in ([s.R for s in starts], [s.t for s in starts]))
        K64 = K.to(x3d)
        result = weighted_pnp(
            x3d, x2d, weight, K64, R0, t0, max_iters=self.config.max_iters, robust=self.config.robust
        )
        classes = torch.tensor([k - 1 for _, _, k in truths])
        truth = (batch.inst_R[b_idx, j_idx].to(result.R), batch.inst_t[b_idx, j_idx].to(result.R))
        points, symmetric = self.points[classes].to(result.R), self.symmetric[classes].to(device)
        cap = self.config.loss_cap
        if self.config.pose_loss == "reprojection":
            losses = reprojection_pose_loss(result.R, result.t, *truth, points, K.to(result.R), symmetric, cap=cap)
        else:
            diameter = self.diameter[classes].to(result.R)
            losses = pose_loss(result.R, result.t, *truth, points, diameter, symmetric, cap=cap)
        used = result.converged
        mean = torch.where(used, losses, 0.0).sum() / used.sum().clamp_min(1)
        capped = (used & (losses.detach() >= self.config.loss_cap)).sum().float()
        kl = zero
        if self.config.kl_weight > 0:
            concentration = pnp_concentration(instances)
            concentration = None if concentration is None else concentration.to(x3d)
            kl = self._kl(x3d, x2d, weight, K64, truth, classes, result, concentration).to(zero.dtype) + zero
        return {
            "loss_pose": mean.to(output.kp_offsets.dtype) + zero,
            "loss_kl": kl,
            "pose_used": used.sum().float(),
            "pose_seen": torch.tensor(float(seen)),
            "pose_capped": capped,
        }

    def _kl(self, x3d, x2d, weight, K, truth, classes, result, concentration) -> torch.Tensor:
        """Mean ``L_kl`` over the converged instances with a valid loss (0 if none); ``concentration``
        ``(I,)`` is the weight head's (``None`` without it)."""
        R_true, t_true = canonical_poses(
            truth[0].detach().cpu().numpy(), truth[1].detach().cpu().numpy(), [self.symmetries[c] for c in classes]
        )
        R_true, t_true = (torch.from_numpy(v).to(x3d) for v in (R_true, t_true))
        kl = pose_kl_loss(
            x3d,
            x2d,
            weight,
            K,
            R_true,
            t_true,
            result.R,
            result.t,
            robust=self.config.robust,
            method=self.config.kl_method,
            samples=self.config.kl_samples,
            generator=self.generator,
            concentration=concentration,
        )
        used = result.converged & kl.valid
        return torch.where(used, kl.loss, 0.0).sum() / used.sum().clamp_min(1)


def finetune(
    checkpoint: str | Path,
    recipe: Recipe,
    config: E2EConfig,
    data_root: str | Path,
    out_dir: str | Path,
    *,
    resume: bool = False,
    device: str | None = None,
) -> list[dict[str, float]]:
    """Fine-tune a baseline checkpoint end to end; writes what baseline training writes (nothing when refused)."""
    refuse_launch(f"finetune {recipe.name}")
    out_dir = Path(out_dir)
    torch.manual_seed(recipe.seed)
    base = load_checkpoint(checkpoint)
    network = base.network
    if network.backbone != recipe.model.backbone or network.num_keypoints != recipe.model.num_keypoints:
        ours, theirs = asdict(recipe.model), network.architecture
        raise ValueError(f"recipe [model] {ours} does not match the checkpoint's architecture {theirs}")
    if base.recipe.data.canonical_symmetric != recipe.data.canonical_symmetric:
        raise ValueError(
            f"recipe [data] canonical_symmetric = {recipe.data.canonical_symmetric} differs from the checkpoint's "
            f"({base.recipe.data.canonical_symmetric}): fine-tuning would train other keypoint targets"
        )
    class_weights = base.class_weights
    if class_weights is None:
        raise ValueError(f"{checkpoint} stores no class weights: is it a baseline training checkpoint?")
    if config.weight_head and not network.pnp_weights:
        network.add_pnp_weight_head()
    samples = training_split(recipe, data_root)
    objects = match_objects(base.objects, samples.objects, recipe.data.symmetric_ids)
    dataset = TrainingSet(samples, objects, recipe)

    dev = select_device(device)
    model: SegPoseNet = prepare_model(network.to(dev), recipe.optim)
    weights = torch.tensor(class_weights, dtype=torch.float32, device=dev)
    criterion = paper_loss(recipe, weights)
    pose_term = PoseTerm(objects, recipe.data.input_size, config, recipe.data.canonical_symmetric, recipe.seed)

    def step(batch: TrainingBatch) -> dict[str, torch.Tensor]:
        batch = batch.to(dev)
        output = training_forward(model, batch.images, recipe.optim)
        terms = criterion(output, batch.cls, batch.kp2d)
        pose = pose_term(output, batch)
        total = (
            config.seg_weight * terms.seg
            + recipe.loss.beta * terms.pos
            + recipe.loss.gamma * terms.conf
            + config.pose_weight * pose["loss_pose"]
            + config.kl_weight * pose["loss_kl"]
        )
        return {"loss": total, "loss_seg": terms.seg, "loss_pos": terms.pos, "loss_conf": terms.conf, **pose}

    start = Checkpoint(
        model,
        recipe,
        [ObjectRecord.of(o) for o in objects],
        class_weights=list(class_weights),
        camera=first_camera(samples),
        base_checkpoint=str(checkpoint),
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    run = training_run(start, out_dir, title=f"finetune {recipe.name}")
    return fit(run, epoch_loader(dataset, recipe), step, resume=resume)

"""Model x dataset -> per-object REP-5px / ADD-0.1d tables for each fusion strategy, and timings.

For every batch of test images (``batch_size``, default 1): resize them to the network input,
run the network once (timed, :func:`e2e_segpose.estimate.infer`), then estimate the poses
(:func:`e2e_segpose.estimate.estimate_all`): detect the instances once per fusion setting (timed) and
run each strategy on them (each timed apart; a batch's times are shared equally by its images).
Several settings (e.g. two keypoint-confidence thresholds) are scored on the same
network output. Estimates are matched to the ground-truth instances of the same object
greedily, each ground-truth instance (in annotation order) taking the unused estimate with the
lowest ADD (ADD-S for symmetric objects); a ground-truth instance left without an estimate
counts as a failure. Instances of objects the network does not know are not evaluated. The
errors are measured in the original image (its camera ``K``).

With ``bop_rows=True`` every image's poses are also kept as BOP'19 rows per strategy
(:mod:`e2e_segpose.bop_results`), timed as the network's time on the image plus the instance
detection plus that strategy's own time. The reports that write an evaluation's tables, timings
and BOP'19 files are :mod:`e2e_segpose.reports`.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from e2e_segpose.bop_results import BopResult, image_results
from e2e_segpose.data.resize import resize_sample
from e2e_segpose.data.sample import Sample
from e2e_segpose.data.targets import GridTargets, make_grid_targets
from e2e_segpose.data.tensors import image_to_tensor
from e2e_segpose.diagnostics import KeypointDiagnostics
from e2e_segpose.estimate import Estimates, NetworkPass, estimate_all, infer
from e2e_segpose.fusion.types import Correspondences, FusionConfig, PoseEstimate, parse_strategy
from e2e_segpose.metrics import InstanceResult, evaluate_instance
from e2e_segpose.model import SegPoseNet
from e2e_segpose.objects import ObjectModel
from e2e_segpose.symmetry import canonical_poses

__all__ = [
    "StrategyResults",
    "Evaluation",
    "evaluate",
    "oracle_truth",
    "match_estimates",
    "DEFAULT_STRATEGIES",
    "ImageHook",
]

DEFAULT_STRATEGIES = ("NF", "HC", "B-10", "oracle")
"""The paper's Table 4 strategies."""

ImageHook = Callable[[int, Sample, Mapping[str, Sequence[Correspondences]]], None]
"""``on_image(index, resized_sample, correspondences_by_strategy)`` of :func:`evaluate`."""


@dataclass
class StrategyResults:
    """Per-instance errors and fusion time of one strategy."""

    results: list[InstanceResult] = field(default_factory=list)
    fusion_seconds: float = 0.0

    @property
    def fusion_ms_per_object(self) -> float:
        """The strategy's own wall time (selection and PnP; instance detection excluded) per
        ground-truth object of the test images, milliseconds."""
        return 1000.0 * self.fusion_seconds / max(len(self.results), 1)


@dataclass
class Evaluation:
    """What :func:`evaluate` measured with one fusion setting.

    ``bop_rows`` (None: not gathered) maps each strategy to the BOP'19 rows of its estimates, the
    time of an image being its network time, the detection and the strategy's own time.
    """

    objects: list[ObjectModel]
    strategies: dict[str, StrategyResults]
    network_ms: list[float] = field(default_factory=list)
    detection_seconds: float = 0.0
    images: int = 0
    keypoints: KeypointDiagnostics | None = None
    bop_rows: dict[str, list[BopResult]] | None = None

    @property
    def detection_ms_per_object(self) -> float:
        """Instance detection (shared by the strategies) per ground-truth object, milliseconds."""
        objects = len(next(iter(self.strategies.values())).results) if self.strategies else 0
        return 1000.0 * self.detection_seconds / max(objects, 1)

    def add(
        self,
        samples: Sequence[Sample],
        inference: NetworkPass,
        targets: Sequence[GridTargets | None],
        estimates: Estimates,
    ) -> None:
        """Add a batch of test images: their network output, grid targets (None: none could be
        made) and the scored estimates of this evaluation's setting. The batch's network,
        detection and strategy times are shared equally by its images."""
        n = len(samples)
        self.network_ms += [inference.network_ms / n] * n
        if self.keypoints is not None:
            made = [b for b, target in enumerate(targets) if target is not None]
            self.keypoints.skipped += n - len(made)
            if made:
                self.keypoints.add(inference.output.images(made), [targets[b] for b in made])
        self.detection_seconds += estimates.detection_seconds
        for name, scores in self.strategies.items():
            scores.fusion_seconds += estimates.seconds[name]
            seconds = (inference.network_ms / 1000.0 + estimates.detection_seconds + estimates.seconds[name]) / n
            for sample, poses in zip(samples, estimates.poses[name]):
                scores.results.extend(match_estimates(sample, poses, self.objects))
                if self.bop_rows is not None:
                    self.bop_rows[name] += image_results(sample.scene_id, sample.im_id, poses, seconds)
        self.images += n


def match_estimates(
    sample: Sample, estimates: Sequence[PoseEstimate], objects: Sequence[ObjectModel]
) -> list[InstanceResult]:
    """Errors of every known ground-truth instance of ``sample`` against ``estimates`` (see module doc)."""
    by_id = {o.obj_id: o for o in objects}
    unused = list(estimates)
    results = []
    for inst in sample.instances:
        model = by_id.get(inst.obj_id)
        if model is None:
            continue
        candidates = [
            (evaluate_instance(model, inst.R, inst.t, sample.K, e.R, e.t), i)
            for i, e in enumerate(unused)
            if e.obj_id == inst.obj_id
        ]
        if candidates:
            best, chosen = min(candidates, key=lambda pair: pair[0].add_m)
            del unused[chosen]
            results.append(best)
        else:
            results.append(evaluate_instance(model, inst.R, inst.t, sample.K))
    return results


def _grid_targets(sample: Sample, objects: Sequence[ObjectModel], canonical_symmetric: bool) -> GridTargets | None:
    """The keypoint targets of ``sample`` (resized to the input), or None where none can be made."""
    try:
        return make_grid_targets(sample, objects, canonical_symmetric=canonical_symmetric)
    except ValueError:  # e.g. an annotated instance behind the camera: no keypoint targets
        return None


def oracle_truth(
    sample: Sample, objects: Sequence[ObjectModel], canonical: bool
) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """``(obj_id, R, t)`` of ``sample``'s instances for the oracle: with ``canonical``, objects with a
    ``symmetry`` in their canonical pose (the one their keypoint targets were made from)."""
    axes = {o.obj_id: o.symmetry for o in objects} if canonical else {}
    R = np.array([np.asarray(inst.R, dtype=np.float64).reshape(3, 3) for inst in sample.instances]).reshape(-1, 3, 3)
    t = np.array([np.asarray(inst.t, dtype=np.float64).reshape(3) for inst in sample.instances]).reshape(-1, 3)
    R, t = canonical_poses(R, t, [axes.get(inst.obj_id) for inst in sample.instances])
    return [(inst.obj_id, R[i], t[i]) for i, inst in enumerate(sample.instances)]


def evaluate(
    model: SegPoseNet,
    samples: Sequence[Sample],
    objects: Sequence[ObjectModel],
    *,
    input_size: tuple[int, int],
    strategies: Sequence[str] = DEFAULT_STRATEGIES,
    device: torch.device | str = "cpu",
    seed: int = 0,
    configs: Sequence[FusionConfig] = (FusionConfig(),),
    single_instance: bool = False,
    canonical_symmetric: bool = False,
    bop_rows: bool = False,
    batch_size: int = 1,
    on_image: ImageHook | None = None,
) -> list[Evaluation]:
    """Run ``model`` once on every sample and score each fusion strategy under each setting.

    Args:
        model: network whose classes are ``objects`` in order.
        samples: test images with ground truth (e.g. a ``BopDataset``).
        objects: the network's objects, in class order.
        input_size: network input ``(W, H)``; images are resized to it.
        strategies: fusion strategies (``parse_strategy`` names).
        device: where the network runs; fusion runs on the CPU.
        seed: RANSAC seed.
        configs: fusion settings (default: the authors'), all scored on the same network
            outputs.
        single_instance: at most one instance per class (the authors' setting).
        canonical_symmetric: the network was trained on keypoints of canonical poses (recipe
            ``[data] canonical_symmetric``): the keypoint diagnostics and the oracle compare with
            those. The pose metrics do not depend on it (ADD-S and symmetric REP).
        bop_rows: also keep every estimate as a BOP'19 row (:attr:`Evaluation.bop_rows`).
        batch_size: images per network pass; the instances of a batch are scored together (the
            ``wpnp`` refinement of all of them in one call), and the batch's times are shared
            by its images. The estimates do not depend on it (up to the network's rounding).
        on_image: called after each image is scored, in order, with its index, the image
            resized to the input (its camera scaled) and, for the first setting, each
            strategy's correspondences of that image; an exception raised there stops the
            evaluation.

    Returns:
        One :class:`Evaluation` per config, in order.

    Raises:
        ValueError: no or repeated strategies, no config, ``batch_size < 1``, no test image, or
            no instance of ``objects`` in them.
    """
    names = [str(parse_strategy(s)) for s in strategies]
    if not names:
        raise ValueError("strategies: give at least one fusion strategy (e.g. 'B-10')")
    if len(set(names)) != len(names):
        raise ValueError(f"strategies: duplicates in {list(strategies)}")
    if not configs:
        raise ValueError("configs: give at least one FusionConfig")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    device = torch.device(device)
    model = model.to(device).eval()
    keypoints_3d = torch.from_numpy(np.stack([o.keypoints for o in objects]))
    obj_ids = [o.obj_id for o in objects]
    # the keypoint diagnostics depend on the output alone: gathered once, reported per threshold
    diagnostics = KeypointDiagnostics(objects, input_size, configs[0].conf_threshold)
    evaluations = [
        Evaluation(
            objects=list(objects),
            strategies={name: StrategyResults() for name in names},
            keypoints=diagnostics if i == 0 else None,
            bop_rows={name: [] for name in names} if bop_rows else None,
        )
        for i in range(len(configs))
    ]
    needs_truth = any(parse_strategy(name).spec.needs_ground_truth for name in names)
    progress = tqdm(total=len(samples), desc="evaluate", dynamic_ncols=True)
    for first in range(0, len(samples), batch_size):
        batch = [samples[i] for i in range(first, min(first + batch_size, len(samples)))]
        small = [resize_sample(sample, *input_size) for sample in batch]
        inference = infer(model, torch.stack([image_to_tensor(s.image) for s in small]), device)
        scored = estimate_all(
            inference.output,
            keypoints_3d,
            np.stack([s.K for s in small]),
            input_size,
            names,
            configs=configs,
            obj_ids=obj_ids,
            single_instance=single_instance,
            ground_truth=[oracle_truth(s, objects, canonical_symmetric) for s in batch] if needs_truth else None,
            seed=seed,
        )
        targets = [_grid_targets(s, objects, canonical_symmetric) for s in small]
        for evaluation, estimates in zip(evaluations, scored):
            evaluation.add(batch, inference, targets, estimates)
        if on_image is not None:
            for b, resized in enumerate(small):
                on_image(first + b, resized, {name: scored[0].selections[name][b] for name in names})
        progress.update(len(batch))
    progress.close()
    for evaluation, config in zip(evaluations[1:], configs[1:]):
        evaluation.keypoints = copy.copy(diagnostics)  # shares the gathered errors, not the threshold
        evaluation.keypoints.conf_threshold = config.conf_threshold
    if evaluations[0].images == 0:
        raise ValueError("samples: no test image to evaluate")
    if not evaluations[0].strategies[names[0]].results:
        raise ValueError(
            "the test images hold no instance of the network's objects: "
            "do the dataset's objects match the network's (is --data the right dataset)?"
        )
    return evaluations

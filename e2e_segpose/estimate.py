"""Run the network, then estimate: images -> network output (once) -> poses of every fusion strategy.

- :func:`infer` runs the network once on a batch (timed) and moves its output to the CPU once;
- :func:`estimate_all` runs instance detection once per fusion setting (timed) and then each strategy
  on the same instances (each timed apart): ``NF``, ``HC``, ``B-n`` and ``oracle`` select
  correspondences (:mod:`e2e_segpose.fusion.selection`) for RANSAC-EPnP
  (:mod:`e2e_segpose.fusion.ransac`); ``wpnp`` refines the ``B-n`` RANSAC poses with the
  weighted PnP (:mod:`e2e_segpose.wpnp`), ``wpnp-oracle`` the same with the weights of the true
  keypoint errors;
- :func:`estimate_poses` is :func:`estimate_all` for one strategy and one setting: the poses alone.

This is the strategy dispatch: it sits above :mod:`e2e_segpose.fusion` and
:mod:`e2e_segpose.wpnp`, and nothing below imports it. Arrays enter as NumPy or torch and are
checked and turned into float64 CPU tensors once; the fusion runs on the CPU without gradients
(the fusion's stages themselves keep the autograd graph of the network output they are given).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from e2e_segpose.fusion.checks import as_tensor, batch_cameras, check_obj_ids, check_output
from e2e_segpose.fusion.ground_truth import match_ground_truth, project_ground_truth
from e2e_segpose.fusion.instances import detect_instances
from e2e_segpose.fusion.ransac import ransac_poses
from e2e_segpose.fusion.selection import image_correspondences
from e2e_segpose.fusion.types import (
    Correspondences,
    FusionConfig,
    InstanceCells,
    PoseEstimate,
    Strategy,
    parse_strategy,
)
from e2e_segpose.model import SegPoseNet, SegPoseOutput
from e2e_segpose.wpnp import refine_estimates

__all__ = ["NetworkPass", "infer", "Estimates", "estimate_all", "estimate_poses"]


# --------------------------------------------------------------------------------------------
# run the network


@dataclass(frozen=True)
class NetworkPass:
    """The network's output for a batch, on the CPU.

    Attributes:
        output: detached, on the CPU, in float32 or wider.
        network_ms: wall time of the forward pass, milliseconds (the device synchronised
            before and after).
    """

    output: SegPoseOutput
    network_ms: float


def _synchronise(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _on_cpu(output: SegPoseOutput) -> SegPoseOutput:
    """``output`` detached on the CPU in float32 or wider, as ordinary tensors (copied from inference mode)."""
    return output.map_tensors(
        lambda t: t.detach().to("cpu", torch.promote_types(t.dtype, torch.float32), copy=t.is_inference())
    )


def infer(network: SegPoseNet, images: torch.Tensor, device: torch.device | str) -> NetworkPass:
    """Run ``network`` (on ``device``, in the mode it is in) once on ``images (B, 3, H, W)``.

    Raises:
        ValueError: ``images`` is not a ``(B, 3, H, W)`` float tensor.
    """
    if not (isinstance(images, torch.Tensor) and images.is_floating_point() and images.ndim == 4):
        got = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
        raise ValueError(f"images must be a float tensor of shape (B, 3, H, W), got {got}")
    device = torch.device(device)
    images = images.to(device)
    with torch.inference_mode():
        _synchronise(device)
        tic = time.perf_counter()
        output = network(images)
        _synchronise(device)
        network_ms = 1000.0 * (time.perf_counter() - tic)
    return NetworkPass(output=_on_cpu(output), network_ms=network_ms)


# --------------------------------------------------------------------------------------------
# estimate_all: detection once, then every strategy


@dataclass
class Estimates:
    """What :func:`estimate_all` found in a batch with one :class:`FusionConfig`.

    Attributes:
        instances: per image, the detected instances (shared by the strategies).
        detection_seconds: wall time of their detection (shared by the configs that detect
            alike, :attr:`FusionConfig.detection`: each of them reports it).
        selections: strategy name -> per image, the correspondences of each instance (``wpnp``:
            its ``B-n`` start; ``oracle``: the matched instances only).
        poses: strategy name -> per image, the :class:`PoseEstimate` of each instance that got one.
        seconds: strategy name -> wall time of its selection and PnP, detection excluded.
    """

    instances: list[list[InstanceCells]]
    detection_seconds: float
    selections: dict[str, list[list[Correspondences]]]
    poses: dict[str, list[list[PoseEstimate]]]
    seconds: dict[str, float]


def estimate_all(
    output: SegPoseOutput,
    keypoints_3d: torch.Tensor | np.ndarray,
    camera_K: torch.Tensor | np.ndarray,
    image_size: tuple[float, float],
    strategies: Sequence[str | Strategy] = ("B-10",),
    *,
    configs: Sequence[FusionConfig | None] = (None,),
    obj_ids: Sequence[int] | None = None,
    single_instance: bool = False,
    ground_truth: Sequence[Sequence[object]] | None = None,
    seed: int = 0,
) -> list[Estimates]:
    """Poses of every strategy under every config, detecting the instances once per config.

    Configs that agree on :attr:`FusionConfig.detection` share one detection (the other
    settings are read by the selection and RANSAC only).

    Args:
        output: network output for ``B`` images, ``K`` classes, ``N`` keypoints (any device;
            moved to the CPU unless there already).
        keypoints_3d: ``(K, N, 3)`` keypoints of the K classes in network order, metres.
        camera_K: ``(3, 3)`` or ``(B, 3, 3)`` intrinsics of the ``image_size`` image(s).
        image_size: ``(W, H)`` of the image the poses refer to, pixels (the network input may
            be a resized version of it).
        strategies: ``"NF"``, ``"HC"``, ``"B-n"`` (any n >= 1), ``"oracle"``, ``"wpnp"``
            (``"wpnp-n"``), ``"wpnp-oracle"``, case-insensitive, or :class:`Strategy`; no repeats.
        configs: the fusion settings (None: the authors').
        obj_ids: ``K`` object ids of the classes (default ``1..K``).
        single_instance: at most one instance per class; with the default config this is
            exactly the authors' fusion.
        ground_truth: read by ``oracle`` and ``wpnp-oracle`` only (and required by them): per image,
            the ground-truth instances, each an object with ``obj_id``, ``R (3, 3)``, ``t (3,)`` attributes (e.g.
            ``Sample.instances``) or a tuple ``(obj_id, R, t)``. Instances of unknown objects
            are ignored.
        seed: RANSAC seed (the same for every instance).

    Returns:
        One :class:`Estimates` per config, its dicts keyed by the strategies' names
        (``str(parse_strategy(s))``) in the given order.

    Raises:
        ValueError: bad shapes, an unknown or repeated strategy, no config, or ``oracle`` or
            ``wpnp-oracle`` without ``ground_truth``.
    """
    parsed = [parse_strategy(s) for s in strategies]
    names = [str(s) for s in parsed]
    if len(set(names)) != len(names):
        raise ValueError(f"strategies: duplicates in {names}")
    if not configs:
        raise ValueError("configs: give at least one FusionConfig (None for the authors')")
    batch, num_classes, num_kp = check_output(output)
    kp3d = as_tensor(keypoints_3d, "keypoints_3d", (num_classes - 1, num_kp, 3), "cpu").double()
    cameras = batch_cameras(camera_K, batch)
    ids = check_obj_ids(obj_ids, num_classes - 1)
    needs_truth = any(s.spec.needs_ground_truth for s in parsed)
    gt_2d = project_ground_truth(ground_truth, batch, kp3d, cameras, ids) if needs_truth else [None] * batch
    output = _on_cpu(output)
    detected: dict[tuple[float, float, float, int], tuple[list[list[InstanceCells]], float]] = {}
    results = []
    with torch.no_grad():
        for config in configs:
            config = config or FusionConfig()
            if config.detection not in detected:
                tic = time.perf_counter()
                instances = detect_instances(output, image_size, single_instance=single_instance, config=config)
                detected[config.detection] = instances, time.perf_counter() - tic
            estimates = Estimates(*detected[config.detection], selections={}, poses={}, seconds={})
            for strategy, name in zip(parsed, names):
                tic = time.perf_counter()
                selections = [
                    image_correspondences(insts, kp3d, strategy, ids, ground_truth_2d=gt_2d[b], config=config)
                    for b, insts in enumerate(estimates.instances)
                ]
                posed = [
                    ransac_poses(corrs, cameras[b], seed=seed, config=config) for b, corrs in enumerate(selections)
                ]
                if strategy.spec.refined:
                    truth = _matched_truth(estimates.instances, gt_2d, ids) if strategy.spec.truth_weights else None
                    estimates.poses[name] = _refined(posed, kp3d, cameras, config, truth)
                else:
                    estimates.poses[name] = [[estimate for estimate, _ in image] for image in posed]
                estimates.seconds[name] = time.perf_counter() - tic
                estimates.selections[name] = selections
            results.append(estimates)
    return results


def _matched_truth(
    instances: Sequence[Sequence[InstanceCells]],
    ground_truth_2d: Sequence[Sequence[tuple[int, torch.Tensor]]],
    obj_ids: Sequence[int],
) -> list[dict[int, torch.Tensor]]:
    """Per image, ``id(instance) -> (N, 2)`` true keypoints of the detected instances matched to a
    ground-truth instance (:func:`~e2e_segpose.fusion.ground_truth.match_ground_truth`)."""
    matched = []
    for image, truth in zip(instances, ground_truth_2d):
        pairs = zip(image, match_ground_truth(image, truth, obj_ids))
        matched.append({id(inst): kp for inst, kp in pairs if kp is not None})
    return matched


def _refined(
    posed: Sequence[Sequence[tuple[PoseEstimate, Correspondences]]],
    keypoints_3d: torch.Tensor,
    cameras: torch.Tensor,
    config: FusionConfig,
    truth: Sequence[dict[int, torch.Tensor]] | None = None,
) -> list[list[PoseEstimate]]:
    """The ``wpnp`` refinement of every image's RANSAC poses, all images in one batched call.

    Args:
        posed: per image, its RANSAC-EPnP estimates with the correspondences they came from.
        keypoints_3d: ``(K, N, 3)`` float64 class keypoints, metres.
        cameras: ``(B, 3, 3)`` float64 intrinsics, one per image.
        config: the fusion settings (its ``wpnp_*`` fields set the refinement).
        truth: ``wpnp-oracle``: per image, the true keypoints of its matched instances
            (:func:`_matched_truth`); the others keep their RANSAC pose.

    Returns:
        Per image, its estimates refined (:func:`e2e_segpose.wpnp.refine_estimates`).
    """
    flat = [(estimate, corr.instance) for image in posed for estimate, corr in image]
    counts = [len(image) for image in posed]
    image_of = torch.repeat_interleave(torch.arange(len(posed)), torch.tensor(counts, dtype=torch.long))
    truth_2d = None
    if truth is not None:
        truth_2d = [truth[b].get(id(corr.instance)) for b, image in enumerate(posed) for _, corr in image]
    refined = iter(refine_estimates(flat, keypoints_3d, cameras[image_of], config, truth_2d))
    return [[next(refined) for _ in range(count)] for count in counts]


def estimate_poses(
    output: SegPoseOutput,
    keypoints_3d: torch.Tensor | np.ndarray,
    camera_K: torch.Tensor | np.ndarray,
    image_size: tuple[float, float],
    strategy: str | Strategy = "B-10",
    *,
    obj_ids: Sequence[int] | None = None,
    single_instance: bool = False,
    ground_truth: Sequence[Sequence[object]] | None = None,
    seed: int = 0,
    config: FusionConfig | None = None,
) -> list[list[PoseEstimate]]:
    """Poses of all detected instances of a batch with one strategy (on the CPU, without gradients).

    The arguments are :func:`estimate_all`'s, with one ``strategy`` and one ``config``.

    Returns:
        Per image, a list of :class:`PoseEstimate`.

    Raises:
        ValueError: bad shapes, an unknown strategy, or ``oracle`` or ``wpnp-oracle`` without ``ground_truth``.
    """
    [estimates] = estimate_all(
        output,
        keypoints_3d,
        camera_K,
        image_size,
        [strategy],
        configs=[config],
        obj_ids=obj_ids,
        single_instance=single_instance,
        ground_truth=ground_truth,
        seed=seed,
    )
    [poses] = estimates.poses.values()
    return poses

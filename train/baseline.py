"""Baseline (paper-faithful) training: SegPoseNet with L = L_seg + beta L_pos + gamma L_conf.

The recipe (Sec. 4 of Hu et al. 2019): SGD with momentum 0.9 and weight decay 5e-4, learning
rate 1e-3 divided by 10 after 50 %, 75 % and 90 % of the epochs, batches of 8, the usual
augmentations plus random erasing. Median-frequency class weights are computed once from the
training set's grid labels and stored in the checkpoint (and ``class_weights.json``).

Under ``torchrun`` the same recipe trains on N processes (one per GPU) with
``DistributedDataParallel`` (:mod:`e2e_segpose.train.distributed`): ``[optim] batch_size`` is per
process, so a step takes N x batch_size images, and the learning rate is the recipe's (not
scaled with N).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.data.targets import class_pixel_frequencies, median_frequency_weights
from e2e_segpose.data.workers import quiet_worker, starting_workers
from e2e_segpose.files import atomic_write_bytes
from e2e_segpose.losses import SegPoseLoss
from e2e_segpose.model import SegPoseNet, SegPoseOutput, load_checkpoint
from e2e_segpose.model.checkpoint import Camera, Checkpoint, ObjectRecord
from e2e_segpose.objects import ObjectModel
from e2e_segpose.recipe import OptimConfig, Recipe
from e2e_segpose.train import distributed
from e2e_segpose.train.dataset import TrainingBatch, TrainingSet, collate, training_split
from e2e_segpose.train.loop import CHECKPOINT_NAME, TrainingRun, fit, refuse_overwrite

__all__ = [
    "train_baseline",
    "training_forward",
    "prepare_model",
    "step_decay",
    "make_optimizer",
    "paper_loss",
    "training_run",
    "epoch_loader",
    "training_class_weights",
    "initial_weights",
    "first_camera",
]


def step_decay(optim: OptimConfig) -> Callable[[int], float]:
    """The paper's schedule: ``lr * lr_factor ** (number of milestones passed)``."""
    milestones = optim.milestone_epochs()
    return lambda epoch: optim.lr * optim.lr_factor ** sum(epoch >= m for m in milestones)


def make_optimizer(parameters, optim: OptimConfig) -> torch.optim.Optimizer:
    """The recipe's optimiser: SGD with momentum and weight decay (the paper), or Adam."""
    params = list(parameters)
    if optim.optimizer == "adam":
        return torch.optim.Adam(params, lr=optim.lr, betas=(optim.momentum, 0.999), weight_decay=optim.weight_decay)
    return torch.optim.SGD(params, lr=optim.lr, momentum=optim.momentum, weight_decay=optim.weight_decay)


def training_forward(model: torch.nn.Module, images: torch.Tensor, optim: OptimConfig) -> SegPoseOutput:
    """``model(images)`` as the recipe trains it: channels-last memory and bfloat16 autocast if asked.

    ``model`` is a ``SegPoseNet``, or one in ``DistributedDataParallel`` (:func:`~e2e_segpose.train.distributed.wrap`).

    The outputs come back in float32 whatever the precision, so the losses are float32. Both
    settings change speed, not the network: the weights stay float32 and load as any others.
    """
    if optim.channels_last:
        images = images.contiguous(memory_format=torch.channels_last)
    with torch.autocast(images.device.type, dtype=torch.bfloat16, enabled=optim.precision == "bf16"):
        output = model(images)
    return output.float()


def prepare_model(model: SegPoseNet, optim: OptimConfig) -> SegPoseNet:
    """``model`` in the memory format the recipe trains in (channels-last if ``optim.channels_last``)."""
    return model.to(memory_format=torch.channels_last) if optim.channels_last else model


def paper_loss(recipe: Recipe, class_weights: torch.Tensor) -> SegPoseLoss:
    """``L_seg + beta L_pos + gamma L_conf`` with the recipe's ``[loss]`` settings."""
    loss = recipe.loss
    return SegPoseLoss(class_weights, beta=loss.beta, gamma=loss.gamma, tau=loss.tau, focal_gamma=loss.focal_gamma)


def training_run(checkpoint: Checkpoint, out_dir: Path, title: str) -> TrainingRun:
    """The :class:`TrainingRun` of ``checkpoint``'s network under its recipe: the recipe's optimiser,
    schedule, epochs, clipping and seed."""
    recipe = checkpoint.recipe
    return TrainingRun(
        checkpoint=checkpoint,
        optimizer=make_optimizer(checkpoint.network.parameters(), recipe.optim),
        lr_at=step_decay(recipe.optim),
        epochs=recipe.optim.epochs,
        out_dir=out_dir,
        grad_clip=recipe.optim.grad_clip,
        seed=recipe.seed,
        title=title,
    )


def training_class_weights(dataset: TrainingSet, cache: Path) -> torch.Tensor:
    """Median-frequency weights ``(K+1,)`` from the (un-augmented) training images, cached in ``cache``."""
    names = [o.name for o in dataset.objects]
    if cache.is_file():
        stored = json.loads(cache.read_text())
        if stored.get("objects") == names:
            return torch.tensor(stored["weights"], dtype=torch.float32)
    frequencies = class_pixel_frequencies(
        (dataset.prepare_unaugmented(i) for i in tqdm(range(len(dataset)), desc="class frequencies", leave=False)),
        dataset.objects,
    )
    weights = median_frequency_weights(frequencies)
    record = {"objects": names, "frequencies": np.asarray(frequencies).tolist()}
    record["weights"] = np.asarray(weights).tolist()
    atomic_write_bytes(cache, json.dumps(record, indent=2).encode("utf-8"))
    return torch.as_tensor(np.asarray(weights), dtype=torch.float32)


class _QuietLoader(torch.utils.data.DataLoader):
    """A ``DataLoader`` whose worker processes leave Ctrl-C to this process (:mod:`e2e_segpose.data.workers`)."""

    def __iter__(self) -> Iterator[TrainingBatch]:
        with starting_workers():  # the workers start here; a Ctrl-C waits until they ignore it
            return super().__iter__()


def epoch_loader(
    dataset: TrainingSet, recipe: Recipe, *, pin_memory: bool = False
) -> Callable[[int], torch.utils.data.DataLoader]:
    """``epoch -> DataLoader`` with the epoch's augmentation seed and a seeded shuffle.

    The shuffle is seeded with ``seed * 100_003 + epoch``; in a process group each process takes
    its shard of that order (:func:`~e2e_segpose.train.distributed.shard_sampler`), so that the
    ``k``-th batches of N processes are together the ``k``-th batch of one process with N times
    the batch size. The last batch is dropped when incomplete (unless it is the only one).
    Its worker processes (``[optim] num_workers``) ignore Ctrl-C and die with this process
    (:func:`~e2e_segpose.data.workers.quiet_worker`): the ``KeyboardInterrupt`` is raised here
    alone, and the loader stops its workers as it is dropped. ``pin_memory`` puts the batches in
    page-locked memory, for faster copies to a GPU.
    """

    def make(epoch: int) -> torch.utils.data.DataLoader:
        dataset.epoch = epoch
        sampler = distributed.shard_sampler(len(dataset), recipe.seed * 100_003, epoch)
        return _QuietLoader(
            dataset,
            batch_size=recipe.optim.batch_size,
            sampler=sampler,
            drop_last=len(sampler) >= recipe.optim.batch_size,
            collate_fn=collate,
            num_workers=recipe.optim.num_workers,
            worker_init_fn=quiet_worker,
            pin_memory=pin_memory,
        )

    return make


def train_baseline(
    recipe: Recipe,
    data_root: str | Path,
    out_dir: str | Path,
    *,
    resume: bool = False,
    device: str | None = None,
    init: str | Path | None = None,
) -> list[dict[str, float]]:
    """Train a ``SegPoseNet`` on the BOP split ``data_root/<recipe.data.split>``; returns the history.

    Writes ``checkpoint.pt``, ``history.csv``, ``loss.png``, ``recipe.json`` and
    ``class_weights.json`` in ``out_dir`` (see :mod:`train.loop`).

    ``init`` starts from the weights of another of our checkpoints (a warm start: fresh
    optimiser and schedule, epochs counted from 1) instead of a random initialisation; its
    architecture must be the recipe's and its objects the dataset's, in the same order. Its path
    is kept in the checkpoint (``Checkpoint.init``). When ``resume`` continues an existing run, its
    own checkpoint holds the weights and ``init`` is not read again.

    In a ``torchrun`` launch each process trains on its device (:func:`~e2e_segpose.train.distributed.process_group`)
    with batches of ``[optim] batch_size``; the main process computes and writes the class weights,
    which the others then read.

    Raises:
        FileNotFoundError: the recipe's split is missing (:func:`~e2e_segpose.train.dataset.training_split`).
        ValueError: no images, no visible instance, objects without the recipe's keypoints, images of
            another size than the recipe's (:func:`~e2e_segpose.train.dataset.check_training_data`),
            or under ``torchrun`` a ``--device`` that does not fit it or a split with fewer images
            than processes x batch_size (:func:`~e2e_segpose.train.distributed.check_shard_batch`).
    """
    with distributed.process_group(device) as dev:
        return _train(recipe, Path(data_root), Path(out_dir), resume=resume, dev=dev, init=init)


def _train(
    recipe: Recipe, data_root: Path, out_dir: Path, *, resume: bool, dev: torch.device, init: str | Path | None
) -> list[dict[str, float]]:
    """:func:`train_baseline` on device ``dev``, in this process's place of the process group (if any).

    What can refuse the run (the data, the recipe's network, ``init``, a finished run without
    ``resume``) is checked before the first file is written in ``out_dir``.
    """
    refuse_overwrite(out_dir, resume)
    torch.manual_seed(recipe.seed)
    samples = training_split(recipe, data_root)
    objects = samples.objects
    bad = [o.name for o in objects if o.num_keypoints != recipe.model.num_keypoints]
    if bad:
        raise ValueError(
            f"objects {bad} do not have recipe [model] num_keypoints = {recipe.model.num_keypoints} keypoints"
        )
    dataset = TrainingSet(samples, objects, recipe)
    distributed.check_shard_batch(len(dataset), recipe.optim.batch_size)
    model = SegPoseNet(len(objects), recipe.model.num_keypoints, backbone=recipe.model.backbone)
    continuing = resume and (out_dir / CHECKPOINT_NAME).is_file()
    if init is not None and not continuing:
        initial_weights(model, init, objects)

    out_dir.mkdir(parents=True, exist_ok=True)
    class_weights = distributed.main_first(lambda: training_class_weights(dataset, out_dir / "class_weights.json"))
    model = prepare_model(model.to(dev), recipe.optim)
    criterion = paper_loss(recipe, class_weights.to(dev))
    forward_model = distributed.wrap(model, dev)

    def step(batch: TrainingBatch) -> dict[str, torch.Tensor]:
        batch = batch.to(dev, non_blocking=True)
        terms = criterion(training_forward(forward_model, batch.images, recipe.optim), batch.cls, batch.kp2d)
        return {"loss": terms.total, "loss_seg": terms.seg, "loss_pos": terms.pos, "loss_conf": terms.conf}

    start = Checkpoint(
        model,
        recipe,
        [ObjectRecord.of(o) for o in objects],
        class_weights=class_weights.tolist(),
        camera=first_camera(samples),
        init=None if init is None else str(init),
    )
    run = training_run(start, out_dir, title=f"train {recipe.name}")
    return fit(run, epoch_loader(dataset, recipe, pin_memory=dev.type == "cuda"), step, resume=resume)


def initial_weights(model: SegPoseNet, checkpoint: str | Path, objects: Sequence[ObjectModel]) -> None:
    """Copy the weights of ``checkpoint`` into ``model`` (a warm start).

    Raises:
        FileNotFoundError: ``checkpoint`` does not exist.
        ValueError: its architecture differs from ``model``'s, or its objects (ids, in class
            order) from ``objects``.
    """
    source = load_checkpoint(checkpoint)
    theirs = source.network.architecture
    if theirs != model.architecture:
        raise ValueError(f"--init {checkpoint}: architecture {theirs} differs from the recipe's {model.architecture}")
    their_ids = [rec.obj_id for rec in source.objects]
    ours = [o.obj_id for o in objects]
    if their_ids != ours:
        raise ValueError(f"--init {checkpoint}: its objects {their_ids} differ from the dataset's {ours}")
    model.load_state_dict(source.network.state_dict())


def first_camera(samples: BopDataset) -> Camera:
    """The first image's camera and size, kept so ``segpose predict`` has a default camera."""
    sample = samples[0]
    return Camera(sample.K, *sample.size)

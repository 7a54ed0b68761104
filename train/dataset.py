"""The training set: BOP samples, resized to the recipe's input, augmented, with grid targets."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

from e2e_segpose.data.augment import Augmenter
from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.data.checks import check_image_size, warn_unmodelled_ids
from e2e_segpose.data.resize import resize_sample
from e2e_segpose.data.sample import Sample
from e2e_segpose.data.targets import make_grid_targets
from e2e_segpose.data.tensors import image_to_tensor
from e2e_segpose.objects import ObjectModel
from e2e_segpose.recipe import Recipe
from e2e_segpose.trained import check_symmetric_ids

__all__ = ["TrainingSet", "TrainingBatch", "collate", "training_split", "check_training_data"]


def _synth_hint(recipe: Recipe) -> str:
    """The ``segpose synth`` flags that write a split this recipe trains on."""
    data = recipe.data
    return f"segpose synth --split {data.split} --width {data.image_width} --height {data.image_height}"


def training_split(recipe: Recipe, data_root: str | Path) -> BopDataset:
    """The recipe's training split ``data_root/<[data] split>``, checked by :func:`check_training_data`;
    its objects' symmetry flags are the recipe's ``[data] symmetric_ids`` where it sets them.

    Raises:
        FileNotFoundError: the split folder is missing (the message lists the splits present and
            the ``segpose synth`` flags that write the recipe's).
        ValueError: see :func:`check_training_data`.
    """
    root = Path(data_root)
    split_dir = root / recipe.data.split
    if not split_dir.is_dir():
        present = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name != "models") if root.is_dir() else []
        raise FileNotFoundError(
            f"recipe {recipe.name!r} trains on split {recipe.data.split!r}, but {split_dir} does not exist "
            f"(splits present: {', '.join(present) or 'none'}); synthetic data for it: {_synth_hint(recipe)}"
        )
    ids = recipe.data.symmetric_ids
    samples = BopDataset(root, recipe.data.split, symmetric_ids=None if ids is None else set(ids))
    check_training_data(samples, samples.objects, recipe)
    return samples


def check_training_data(samples: BopDataset, objects: Sequence[ObjectModel], recipe: Recipe) -> None:
    """Refuse a split that gives nothing to learn or does not fit the recipe, before anything is written.

    Warns once per annotated object id without a model in ``objects`` (those instances are left out).

    Raises:
        ValueError: no image; no annotated instance of ``objects``, or none with a visible pixel
            (``visib_fract > 0``); the recipe's ``symmetric_ids`` name no object of the data; the first
            image is not the recipe's ``image_width x image_height`` (the message gives the
            ``segpose synth`` flags that fit).
    """
    where = samples.split_dir
    if len(samples) == 0:
        raise ValueError(f"no training images in {where}")
    ids = {o.obj_id for o in objects}
    if recipe.data.symmetric_ids is not None:
        check_symmetric_ids(recipe.data.symmetric_ids, ids)
    warn_unmodelled_ids(samples.annotated_ids(), ids, str(where))
    annotated = sum(n for obj_id, n in samples.annotated_ids().items() if obj_id in ids)
    if annotated == 0:
        raise ValueError(f"{where}: scene_gt.json lists no instance of the objects {sorted(ids)}: nothing to learn")
    if not any(obj_id in ids for obj_id in samples.annotated_ids(visible=True)):
        raise ValueError(
            f"{where}: none of its {annotated} instances has a visible pixel (every visib_fract is 0 in "
            "scene_gt_info.json): nothing to learn"
        )
    first = samples[0]
    expected = (recipe.data.image_width, recipe.data.image_height)
    if first.size != expected:
        raise ValueError(
            f"{where}: images are {first.size[0]}x{first.size[1]}, but recipe {recipe.name!r} expects "
            f"{expected[0]}x{expected[1]} ([data] image_width / image_height); synthetic data for it: "
            f"{_synth_hint(recipe)}"
        )


@dataclass
class TrainingBatch:
    """A batch for the losses.

    Attributes:
        images: ``(B, 3, H, W)`` float32 in [0, 1].
        cls: ``(B, S_h, S_w)`` int64 cell labels (0 = background).
        instance: ``(B, S_h, S_w)`` int64 instance index per cell (-1 = background).
        kp2d: ``(B, S_h, S_w, N, 2)`` float32 target keypoints in regression units.
        K: ``(B, 3, 3)`` float64 cameras at the input resolution.
        indices: ``(B,)`` int64 dataset indices.
        inst_class: ``(B, I)`` int64 network class of each annotated instance (index as in
            ``instance``); 0 for objects the network does not know and for padding.
        inst_R: ``(B, I, 3, 3)`` float64 ground-truth rotations (identity for padding).
        inst_t: ``(B, I, 3)`` float64 ground-truth translations, metres.
    """

    images: torch.Tensor
    cls: torch.Tensor
    instance: torch.Tensor
    kp2d: torch.Tensor
    K: torch.Tensor
    indices: torch.Tensor
    inst_class: torch.Tensor
    inst_R: torch.Tensor
    inst_t: torch.Tensor

    def to(self, device: torch.device | str, non_blocking: bool = False) -> "TrainingBatch":
        """Every tensor on ``device``; ``non_blocking`` copies from pinned memory asynchronously."""
        return TrainingBatch(
            **{f.name: getattr(self, f.name).to(device, non_blocking=non_blocking) for f in fields(self)}
        )


class TrainingSet(torch.utils.data.Dataset):
    """Wraps a sequence of samples (e.g. a ``BopDataset``) for training.

    Item ``i`` of epoch ``e`` is augmented with ``np.random.default_rng([seed, e, i])``, so a run
    is reproducible for a seed and a resumed run sees the same data as an uninterrupted one.
    """

    def __init__(
        self, samples: Sequence[Sample], objects: Sequence[ObjectModel], recipe: Recipe, augment: bool = True
    ):
        self.samples = samples
        self.objects = list(objects)
        self.recipe = recipe
        self.augmenter = Augmenter(recipe.augment) if augment else None
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.samples)

    def prepare_unaugmented(self, index: int) -> Sample:
        """Sample ``index`` checked against the recipe's image size and resized to the input size."""
        data = self.recipe.data
        sample = check_image_size(self.samples[index], (data.image_width, data.image_height))
        return resize_sample(sample, data.input_width, data.input_height)

    def prepare(self, index: int) -> Sample:
        """:meth:`prepare_unaugmented`, then augmented with the item's seeded generator (if enabled)."""
        sample = self.prepare_unaugmented(index)
        if self.augmenter is not None:
            sample = self.augmenter(sample, np.random.default_rng([self.recipe.seed, self.epoch, index]))
        return sample

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        sample = self.prepare(index)
        targets = make_grid_targets(sample, self.objects, canonical_symmetric=self.recipe.data.canonical_symmetric)
        classes = {o.obj_id: k + 1 for k, o in enumerate(self.objects)}
        return {
            "images": image_to_tensor(sample.image),
            "cls": torch.from_numpy(targets.cls),
            "instance": torch.from_numpy(targets.instance),
            "kp2d": torch.from_numpy(targets.kp2d),
            "K": torch.from_numpy(np.asarray(sample.K, dtype=np.float64)),
            "indices": torch.tensor(index),
            "inst_class": torch.tensor([classes.get(inst.obj_id, 0) for inst in sample.instances], dtype=torch.int64),
            "inst_R": torch.from_numpy(
                np.array([inst.R for inst in sample.instances], dtype=np.float64).reshape(-1, 3, 3)
            ),
            "inst_t": torch.from_numpy(
                np.array([inst.t for inst in sample.instances], dtype=np.float64).reshape(-1, 3)
            ),
        }


_PADDED = ("inst_class", "inst_R", "inst_t")
"""Per-instance fields, padded to the batch's largest instance count: zeros, identity rotations."""


def _pad(values: list[torch.Tensor], key: str) -> torch.Tensor:
    size = max(v.shape[0] for v in values)
    padded = []
    for v in values:
        missing = size - v.shape[0]
        fill = (
            torch.eye(3, dtype=v.dtype).repeat(missing, 1, 1)
            if key == "inst_R"
            else v.new_zeros((missing, *v.shape[1:]))
        )
        padded.append(torch.cat([v, fill]))
    return torch.stack(padded)


def collate(items: list[dict[str, torch.Tensor]]) -> TrainingBatch:
    """Stack items of :class:`TrainingSet` into a :class:`TrainingBatch` (instances padded)."""
    return TrainingBatch(
        **{
            key: _pad([it[key] for it in items], key) if key in _PADDED else torch.stack([it[key] for it in items])
            for key in items[0]
        }
    )

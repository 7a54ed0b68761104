"""A trained checkpoint made ready for inference: network, its objects in class order, recipe."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from e2e_segpose.model import SegPoseNet, load_checkpoint
from e2e_segpose.objects import ObjectModel

__all__ = ["TrainedModel", "load_trained", "match_objects", "object_records", "select_device"]


@dataclass
class TrainedModel:
    """A network with what it was trained on.

    Attributes:
        network: the ``SegPoseNet``.
        objects: its objects, class ``k`` = ``objects[k - 1]``.
        recipe: the training recipe (plain dict, as stored in the checkpoint).
        camera: ``{"K": 3x3 list, "width": int, "height": int}`` of the training images, if known.
    """

    network: SegPoseNet
    objects: list[ObjectModel]
    recipe: dict[str, Any]
    camera: dict[str, Any] | None

    @property
    def input_size(self) -> tuple[int, int]:
        """Network input ``(W, H)`` from the recipe."""
        data = self.recipe["data"]
        return int(data["input_width"]), int(data["input_height"])

    @property
    def canonical_symmetric(self) -> bool:
        """Whether the keypoint targets were made from canonical poses (recipe ``[data] canonical_symmetric``)."""
        return bool(self.recipe["data"].get("canonical_symmetric", False))

    @property
    def image_size(self) -> tuple[int, int]:
        """Expected image ``(W, H)`` from the recipe."""
        data = self.recipe["data"]
        return int(data["image_width"]), int(data["image_height"])


def select_device(device: str | None = None) -> torch.device:
    """``device`` if given, else CUDA when available, else CPU."""
    return torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))


def object_records(objects: Sequence[ObjectModel]) -> list[dict[str, Any]]:
    """What a checkpoint keeps of its objects, in class order: ``obj_id``, ``name``,
    ``symmetric``, ``diameter`` (m) and ``keypoints`` (N x 3 list, m), enough to predict poses
    without the meshes."""
    return [
        {"obj_id": o.obj_id, "name": o.name, "symmetric": o.symmetric, "diameter": o.diameter, "keypoints": o.keypoints.tolist()}
        for o in objects
    ]


def match_objects(
    checkpoint_objects: Sequence[dict[str, Any]],
    dataset_objects: Sequence[ObjectModel],
    symmetric_ids: Sequence[int] | None = None,
) -> list[ObjectModel]:
    """The dataset's models of the checkpoint's objects, in the checkpoint's class order.

    ``symmetric_ids`` (a recipe's ``[data] symmetric_ids``) overrides the models' symmetry flags.

    Raises:
        ValueError: a checkpoint object is missing from the dataset, naming it.
    """
    by_id = {o.obj_id: o for o in dataset_objects}
    missing = [f"{rec['obj_id']} ({rec.get('name', '?')})" for rec in checkpoint_objects if rec["obj_id"] not in by_id]
    if missing:
        raise ValueError(
            f"the dataset's objects {sorted(by_id)} lack the checkpoint's object(s) {missing}: "
            "the checkpoint was trained on other objects"
        )
    chosen = [by_id[rec["obj_id"]] for rec in checkpoint_objects]
    if symmetric_ids is not None:
        chosen = [replace(o, symmetric=o.obj_id in set(symmetric_ids)) for o in chosen]
    return chosen


def load_trained(checkpoint: str | Path, dataset_objects: Sequence[ObjectModel], device: str = "cpu") -> TrainedModel:
    """Load one of our checkpoints and pair its classes with ``dataset_objects``."""
    network, meta = load_checkpoint(checkpoint, map_location=device)
    recipe = meta.get("recipe") or {}
    if "data" not in recipe:
        raise ValueError(f"{checkpoint} holds no training recipe; was it written by segpose train?")
    objects = match_objects(meta["objects"], dataset_objects, recipe["data"].get("symmetric_ids"))
    return TrainedModel(network=network, objects=objects, recipe=recipe, camera=(meta.get("extra") or {}).get("camera"))

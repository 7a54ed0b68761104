"""A checkpoint paired with a dataset: its network, the dataset's models of its objects, its recipe."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from e2e_segpose.model import SegPoseNet, load_checkpoint
from e2e_segpose.model.checkpoint import ObjectRecord
from e2e_segpose.objects import ObjectModel
from e2e_segpose.recipe import Recipe

__all__ = [
    "MODEL_TOLERANCE",
    "TrainedModel",
    "check_same_model",
    "check_symmetric_ids",
    "load_trained",
    "match_objects",
]

MODEL_TOLERANCE = 0.05
"""Largest relative difference, as a fraction of the diameter, between a checkpoint's object and the
dataset's model of the same id: of the diameters, and of any keypoint's position."""


@dataclass
class TrainedModel:
    """A network with the models of the objects it was trained on.

    Attributes:
        network: the checkpoint's ``SegPoseNet`` as :meth:`SegPoseNet.for_inference` gives it (eval mode,
            batch norm folded; it cannot train).
        objects: the dataset's models of its objects, class ``k`` = ``objects[k - 1]``.
        recipe: the training recipe (``recipe.data``: input and image sizes, canonical targets).
    """

    network: SegPoseNet
    objects: list[ObjectModel]
    recipe: Recipe


def check_same_model(record: ObjectRecord, model: ObjectModel) -> None:
    """Raise ``ValueError`` naming the object unless ``model`` has ``record``'s diameter and keypoints
    within :data:`MODEL_TOLERANCE` of the diameter (the meshes under one id were exchanged otherwise)."""
    where = f"object {record.obj_id} ({record.name})"
    if abs(model.diameter - record.diameter) > MODEL_TOLERANCE * record.diameter:
        raise ValueError(
            f"{where}: the dataset's model has diameter {model.diameter * 1000:.4g} mm, the checkpoint's "
            f"{record.diameter * 1000:.4g} mm: the dataset's models are not the ones the network was trained on"
        )
    if model.keypoints.shape != record.keypoints.shape:
        raise ValueError(
            f"{where}: the dataset's model has keypoints {model.keypoints.shape}, the checkpoint's "
            f"{record.keypoints.shape}"
        )
    offset = float(np.linalg.norm(model.keypoints - record.keypoints, axis=1).max())
    if offset > MODEL_TOLERANCE * record.diameter:
        raise ValueError(
            f"{where}: the dataset's model has keypoints up to {offset * 1000:.4g} mm from the checkpoint's "
            f"(tolerance {MODEL_TOLERANCE:g} of the diameter): the dataset's models are not the ones the "
            "network was trained on"
        )


def check_symmetric_ids(symmetric_ids: Iterable[int], obj_ids: Iterable[int]) -> None:
    """Raise ``ValueError`` naming the recipe's ``[data] symmetric_ids`` that are none of ``obj_ids``."""
    known = set(obj_ids)
    unknown = sorted(set(symmetric_ids) - known)
    if unknown:
        raise ValueError(
            f"recipe [data] symmetric_ids {unknown} name no object of the data (its objects: {sorted(known)})"
        )


def match_objects(
    records: Sequence[ObjectRecord],
    dataset_objects: Sequence[ObjectModel],
    symmetric_ids: Sequence[int] | None = None,
) -> list[ObjectModel]:
    """The dataset's models of a checkpoint's objects ``records``, in the checkpoint's class order.

    ``symmetric_ids`` (a recipe's ``[data] symmetric_ids``) overrides the models' symmetry flags.

    Raises:
        ValueError: a checkpoint object is missing from the dataset, or its model there differs from the
            checkpoint's (:func:`check_same_model`), naming it; ``symmetric_ids`` names an id the
            dataset lacks.
    """
    by_id = {o.obj_id: o for o in dataset_objects}
    missing = [f"{rec.obj_id} ({rec.name})" for rec in records if rec.obj_id not in by_id]
    if missing:
        raise ValueError(
            f"the dataset's objects {sorted(by_id)} lack the checkpoint's object(s) {missing}: "
            "the checkpoint was trained on other objects"
        )
    chosen = [by_id[rec.obj_id] for rec in records]
    for rec, model in zip(records, chosen):
        check_same_model(rec, model)
    if symmetric_ids is not None:
        check_symmetric_ids(symmetric_ids, by_id)
        chosen = [replace(o, symmetric=o.obj_id in set(symmetric_ids)) for o in chosen]
    return chosen


def load_trained(checkpoint: str | Path, dataset_objects: Sequence[ObjectModel], device: str = "cpu") -> TrainedModel:
    """Load one of our checkpoints for inference and pair its classes with ``dataset_objects``."""
    loaded = load_checkpoint(checkpoint, map_location=device)
    objects = match_objects(loaded.objects, dataset_objects, loaded.recipe.data.symmetric_ids)
    return TrainedModel(network=loaded.network.for_inference(), objects=objects, recipe=loaded.recipe)

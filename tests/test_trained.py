"""A checkpoint paired with a dataset: class order, symmetry overrides, objects the dataset lacks."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from e2e_segpose.model import SegPoseNet, save_checkpoint
from e2e_segpose.model.checkpoint import Checkpoint, ObjectRecord
from e2e_segpose.recipe import Recipe
from e2e_segpose.trained import load_trained, match_objects


def test_match_objects_orders_by_checkpoint_and_overrides_symmetry(objects):
    records = [ObjectRecord.of(objects[4]), ObjectRecord.of(objects[0])]
    chosen = match_objects(records, objects, symmetric_ids=[5])
    assert [o.obj_id for o in chosen] == [5, 1] and chosen[0].symmetric and not chosen[1].symmetric
    assert objects[0].symmetry_axis is not None and chosen[1].symmetry_axis is None  # not symmetric: no axis
    ghost = ObjectRecord(9, "ghost", False, 0.1, objects[0].keypoints)
    with pytest.raises(ValueError, match="9 \\(ghost\\)"):
        match_objects([ghost], objects)


def test_load_trained_pairs_the_classes_with_the_dataset_under_the_recipe(objects, tmp_path):
    recipe = Recipe.from_dict({"model": {"backbone": "tiny"}, "data": {"symmetric_ids": [1], "input_width": 320}})
    records = [ObjectRecord.of(o) for o in (objects[2], objects[0])]
    path = save_checkpoint(tmp_path / "c.pt", Checkpoint(SegPoseNet(2, backbone="tiny"), recipe, records))
    trained = load_trained(path, objects)
    assert [o.obj_id for o in trained.objects] == [3, 1] and [o.symmetric for o in trained.objects] == [False, True]
    assert trained.recipe == recipe and trained.recipe.data.input_size == (320, 608)
    assert not trained.network.training and trained.network.num_objects == 2
    assert all(p.device == torch.device("cpu") for p in trained.network.parameters())


def test_match_objects_refuses_meshes_swapped_under_the_same_ids(objects):
    records = [ObjectRecord.of(objects[0]), ObjectRecord.of(objects[4])]
    swapped = [replace(objects[4], obj_id=1), replace(objects[0], obj_id=5)]
    with pytest.raises(ValueError, match=r"^object 1 \(.*\): the dataset's model has diameter .* the checkpoint's"):
        match_objects(records, swapped)
    moved = replace(objects[0], keypoints=objects[0].keypoints * 1.2)  # same diameter, other keypoints
    with pytest.raises(ValueError, match=r"^object 1 \(.*\): the dataset's model has keypoints up to"):
        match_objects(records[:1], [moved])


def test_match_objects_refuses_symmetric_ids_that_name_no_object(objects):
    with pytest.raises(ValueError, match=r"symmetric_ids \[42\] name no object of the data"):
        match_objects([ObjectRecord.of(objects[0])], objects, symmetric_ids=[1, 42])


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_without_cuda_is_blamed_on_the_device_not_the_checkpoint(objects, tmp_path):
    from e2e_segpose.predict import Predictor

    path = save_checkpoint(
        tmp_path / "c.pt", Checkpoint(SegPoseNet(1, backbone="tiny"), Recipe(), [ObjectRecord.of(objects[0])])
    )
    for load in (
        lambda: load_trained(path, objects, device="cuda"),
        lambda: Predictor.from_checkpoint(path, device="cuda"),
    ):
        with pytest.raises(ValueError, match="^device: 'cuda' asks for CUDA, which is not available") as caught:
            load()
        assert "damaged" not in str(caught.value)

"""Training refuses data that gives nothing to learn or does not fit the recipe, and writes nothing."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from e2e_segpose.cli import main
from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.recipe import Recipe
from e2e_segpose.train.dataset import check_training_data


@pytest.fixture
def copy_root(tiny_root, tmp_path) -> Path:
    root = tmp_path / "data"
    shutil.copytree(tiny_root, root)
    return root


def _rewrite(path: Path, edit) -> None:
    table = json.loads(path.read_text())
    for entries in table.values():
        edit(entries)
    path.write_text(json.dumps(table))


def _scenes(root: Path) -> list[Path]:
    return [p for p in (root / "train").iterdir() if p.is_dir()]


def _train(recipe: Path, root: Path, out: Path, capsys) -> str:
    assert main(["train", str(recipe), "--data", str(root), "--out", str(out)]) == 2
    assert not out.exists()
    return capsys.readouterr().err


def test_a_split_without_instances_is_refused(copy_root, tmp_path, tiny_recipe_file, capsys):
    for scene in _scenes(copy_root):
        for name in ("scene_gt.json", "scene_gt_info.json"):
            _rewrite(scene / name, lambda entries: entries.clear())
    err = _train(tiny_recipe_file(tmp_path / "r.toml"), copy_root, tmp_path / "out", capsys)
    assert "scene_gt.json lists no instance" in err


def test_a_split_without_visible_pixels_is_refused(copy_root, tmp_path, tiny_recipe_file, capsys):
    for scene in _scenes(copy_root):
        _rewrite(scene / "scene_gt_info.json", lambda entries: [e.update(visib_fract=0.0) for e in entries])
    err = _train(tiny_recipe_file(tmp_path / "r.toml"), copy_root, tmp_path / "out", capsys)
    assert "has a visible pixel" in err


def test_synth_defaults_and_recipes_that_do_not_fit_name_the_synth_flags(copy_root, tmp_path, capsys):
    err = _train(Path("demo"), copy_root, tmp_path / "out", capsys)  # 128x96 images, the recipe wants 320x240
    assert "are 128x96" in err and "segpose synth --split train --width 320 --height 240" in err
    err = _train(Path("lmo"), copy_root, tmp_path / "out", capsys)  # no train_pbr split
    assert "split 'train_pbr'" in err and "splits present: train" in err and "segpose synth --split train_pbr" in err


def test_an_rgb_of_another_size_is_named_with_its_size_and_the_splits(copy_root, tmp_path, tiny_recipe_file, capsys):
    rgb = sorted(_scenes(copy_root)[0].glob("rgb/*"))[-1]  # not the first image, which the recipe check reads
    assert cv2.imwrite(str(rgb), np.zeros((192, 256, 3), np.uint8))
    err = _train(tiny_recipe_file(tmp_path / "r.toml"), copy_root, tmp_path / "out", capsys)
    [line] = [line for line in err.replace("\r", "\n").splitlines() if "error" in line]  # not progress bars
    first = sorted(rgb.parent.iterdir())[0]
    assert line == (
        f"segpose train: error: rgb {rgb} is 256x192 (width x height), but the split's first image {first} is "
        "128x96: every image of a split has one size"
    )


def test_annotations_without_a_model_are_reported_once_per_id(copy_root, tiny_recipe):
    gt = _scenes(copy_root)[0] / "scene_gt.json"
    _rewrite(gt, lambda entries: entries[0].update(obj_id=99))  # one instance per image
    samples = BopDataset(copy_root, "train")
    count = samples.annotated_ids()[99]
    with pytest.warns(UserWarning, match=f"{count} instance\\(s\\) of obj_id 99 have no model") as caught:
        check_training_data(samples, samples.objects, tiny_recipe())
    assert len([w for w in caught if "obj_id 99" in str(w.message)]) == 1


def test_recipe_symmetric_ids_set_the_symmetry_flags_of_the_training_objects(tiny_root):
    from e2e_segpose.train.dataset import training_split

    data = {"image_width": 128, "image_height": 96}
    found = {o.obj_id: o.symmetric for o in training_split(Recipe.from_dict({"data": data}), tiny_root).objects}
    flipped = next(obj_id for obj_id, symmetric in found.items() if not symmetric)
    recipe = Recipe.from_dict({"data": {**data, "symmetric_ids": [flipped]}})
    assert {o.obj_id: o.symmetric for o in training_split(recipe, tiny_root).objects} == {
        obj_id: obj_id == flipped for obj_id in found
    }


def test_recipe_symmetric_ids_must_name_objects_of_the_data(tiny_root):
    samples = BopDataset(tiny_root, "train")
    recipe = Recipe.from_dict({"data": {"symmetric_ids": [77], "image_width": 128, "image_height": 96}})
    with pytest.raises(ValueError, match=r"symmetric_ids \[77\] name no object of the data"):
        check_training_data(samples, samples.objects, recipe)

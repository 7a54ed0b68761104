"""BOP models folders: BOP-shipped PLY files and symmetries, write / read round trips, bad input."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.data.bop_models import read_models, write_models
from e2e_segpose.symmetry import SymmetryAxis

from bop_layouts import write_lmo


@pytest.fixture
def lmo(tmp_path, rng) -> tuple[Path, dict]:
    return write_lmo(tmp_path, rng)


def test_lmo_models_metres_and_symmetries(lmo):
    root, _ = lmo
    models = BopDataset(root, "test").objects
    assert [m.obj_id for m in models] == [1, 5, 6, 10, 11]
    assert [m.symmetric for m in models] == [False, False, False, True, True]
    assert models[0].diameter == pytest.approx(0.102099)
    np.testing.assert_allclose(models[0].keypoints.max(axis=0), [0.031, 0.020, 0.040], atol=1e-9)
    assert models[0].mesh.visual.kind == "vertex"
    np.testing.assert_array_equal(models[1].mesh.visual.vertex_colors[0, :3], [50, 100, 200])
    paper = read_models(root / "models", symmetric_ids={10, 11, 5})
    assert [m.symmetric for m in paper] == [False, True, False, True, True]
    named = BopDataset(root, "test", names={1: "ape", 5: "can"}).objects
    assert [m.name for m in named[:3]] == ["ape", "can", "obj_000006"]


def test_models_round_trip(tmp_path, objects):
    write_models(objects, tmp_path / "models")
    info = json.loads((tmp_path / "models" / "models_info.json").read_text())
    assert sorted(info) == ["1", "2", "3", "4", "5", "6"]
    assert info["1"]["symmetries_continuous"] == [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    assert "symmetries_continuous" not in info["3"]
    back = read_models(tmp_path / "models")
    for a, b in zip(objects, back):
        assert (a.obj_id, a.symmetric) == (b.obj_id, b.symmetric)
        assert (a.symmetry_axis is None) == (b.symmetry_axis is None)
        assert b.diameter == pytest.approx(a.diameter, rel=1e-12)
        np.testing.assert_allclose(b.mesh.vertices, a.mesh.vertices, atol=1e-6)
        np.testing.assert_array_equal(b.mesh.faces, a.mesh.faces)
        np.testing.assert_array_equal(b.mesh.visual.vertex_colors, a.mesh.visual.vertex_colors)
        np.testing.assert_allclose(b.keypoints, a.keypoints, atol=1e-6)
        assert info[str(a.obj_id)]["diameter"] == pytest.approx(a.diameter * 1000)
        np.testing.assert_allclose(info[str(a.obj_id)]["min_x"], a.mesh.vertices[:, 0].min() * 1000)


def test_symmetry_axis_round_trip_in_millimetres(tmp_path, objects):
    """A continuous symmetry about a tilted axis off the origin survives write and read (offset in mm)."""
    axis = SymmetryAxis(direction=np.array([0.0, 0.6, 0.8]), origin=np.array([0.01, -0.02, 0.005]))
    tilted = replace(objects[0], symmetry_axis=axis)
    write_models([tilted], tmp_path / "models")
    info = json.loads((tmp_path / "models" / "models_info.json").read_text())
    np.testing.assert_allclose(info["1"]["symmetries_continuous"][0]["offset"], [10.0, -20.0, 5.0])
    [back] = read_models(tmp_path / "models")
    np.testing.assert_allclose(back.symmetry_axis.direction, axis.direction)
    np.testing.assert_allclose(back.symmetry_axis.origin, axis.origin)
    [plain] = read_models(tmp_path / "models", symmetric_ids=set())  # a recipe that says "not symmetric"
    assert plain.symmetry_axis is None
    info["1"]["symmetries_continuous"] = [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]
    (tmp_path / "models" / "models_info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="symmetries_continuous"):
        read_models(tmp_path / "models")


def test_textured_model_round_trip(tmp_path):
    from PIL import Image

    from e2e_segpose.objects import ObjectModel

    box = trimesh.creation.box((0.1, 0.05, 0.02))
    uv = np.random.default_rng(0).random((len(box.vertices), 2))
    texture = Image.fromarray(np.arange(48, dtype=np.uint8).reshape(4, 4, 3))
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=texture)
    write_models([ObjectModel.from_mesh(box, 7, num_points=20)], tmp_path)
    back = read_models(tmp_path)[0]
    assert (tmp_path / "obj_000007.png").is_file()
    assert back.mesh.visual.kind == "texture"
    np.testing.assert_allclose(back.mesh.visual.uv, uv, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(back.mesh.visual.material.image.convert("RGB")), np.asarray(texture))


def test_object_names_survive_a_models_round_trip(tmp_path, objects):
    write_models(objects[:2], tmp_path / "models")
    assert [o.name for o in read_models(tmp_path / "models")] == [o.name for o in objects[:2]]
    assert [o.name for o in read_models(tmp_path / "models", names={1: "tin"})] == ["tin", objects[1].name]


def test_bad_models_name_the_file(lmo):
    root, _ = lmo
    info = root / "models" / "models_info.json"
    text = info.read_text()
    info.write_text(text[:-20])
    with pytest.raises(ValueError, match="models_info.json"):
        read_models(root / "models")
    info.write_text(json.dumps({"1": {"diameter": -3}}))
    with pytest.raises(ValueError, match=r"models_info.json.*diameter"):
        read_models(root / "models")
    info.write_text(json.dumps({"one": {"diameter": 3}}))
    with pytest.raises(ValueError, match="models_info.json"):
        read_models(root / "models")
    info.write_text(json.dumps({"2": {"diameter": 3}}))
    with pytest.raises(FileNotFoundError, match="obj_000002.ply"):
        read_models(root / "models")
    with pytest.raises(FileNotFoundError, match="nowhere"):
        read_models(root / "nowhere")


def test_every_listed_symmetry_is_read_and_written(lmo, tmp_path):
    """Discrete transforms (translation mm -> m) and every continuous axis: two make a full symmetry."""
    root, _ = lmo
    info_path = root / "models" / "models_info.json"
    info = json.loads(info_path.read_text())
    shifted = [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 20, 0, 0, 0, 1]  # 180 degrees about x, then 20 mm along z
    info["10"]["symmetries_discrete"].append(shifted)
    info["11"]["symmetries_continuous"].append({"axis": [1, 0, 0], "offset": [0, 0, 0]})
    info_path.write_text(json.dumps(info))
    models = {m.obj_id: m for m in read_models(root / "models")}
    eggbox, sphere = models[10].symmetry, models[11].symmetry
    assert eggbox.discrete.shape == (2, 4, 4) and not eggbox.full and not eggbox.axes
    np.testing.assert_allclose(eggbox.discrete[1, :3, 3], [0.0, 0.0, 0.02])
    assert sphere.full and len(sphere.axes) == 2 and models[11].symmetry_axis is sphere.axes[0]
    write_models(list(models.values()), tmp_path / "copy")
    again = {m.obj_id: m for m in read_models(tmp_path / "copy")}
    np.testing.assert_allclose(again[10].symmetry.discrete, eggbox.discrete)
    assert again[11].symmetry.full and models[1].symmetry is None

"""BOP lengths in the wrong unit are refused with the file, the object and the likely unit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from e2e_segpose.cli import main
from e2e_segpose.data.bop_dataset import BopDataset
from e2e_segpose.data.bop_models import read_models

from bop_layouts import write_lmo

BOX_HALF_MM = np.array([30.0, 20.0, 40.0])
BOX_DIAMETER_MM = float(2 * np.linalg.norm(BOX_HALF_MM))


def write_box_models(models_dir: Path, mesh_scale: float, info_scale: float) -> Path:
    """One box (object 1) with its PLY and its diameter in ``mm * mesh_scale`` and ``mm * info_scale``."""
    models_dir.mkdir(parents=True)
    box = trimesh.creation.box(2 * BOX_HALF_MM * mesh_scale)
    (models_dir / "obj_000001.ply").write_bytes(box.export(file_type="ply"))
    (models_dir / "models_info.json").write_text(json.dumps({"1": {"diameter": BOX_DIAMETER_MM * info_scale}}))
    return models_dir


def test_millimetre_models_are_read(tmp_path):
    [model] = read_models(write_box_models(tmp_path / "models", 1.0, 1.0))
    assert model.diameter == pytest.approx(BOX_DIAMETER_MM / 1000)


@pytest.mark.parametrize(
    ("mesh_scale", "info_scale", "message"),
    [
        (0.001, 0.001, r"models_info\.json: object 1 has diameter 0\.\d+ mm.*in metres\?"),  # both in metres
        (1000.0, 1.0, r"obj_000001\.ply: the mesh of object 1 spans .* mm.*scaled by 1000\?"),  # PLY x1000
        (1.0, 0.001, r"models_info\.json: object 1 has diameter 0\.\d+ mm.*in metres\?"),  # diameters in metres
        (0.001, 1.0, r"obj_000001\.ply: the mesh of object 1 spans 0\.\d+ mm.*in metres\?"),  # PLY in metres
        (1.0, 3.0, r"obj_000001\.ply: .* diameter of .* mm \(ratio 3"),  # diameter and mesh disagree
    ],
)
def test_models_in_another_unit_are_refused(tmp_path, mesh_scale, info_scale, message):
    with pytest.raises(ValueError, match=message):
        read_models(write_box_models(tmp_path / "models", mesh_scale, info_scale))


@pytest.mark.parametrize(("factor", "what"), [(1000.0, "z = [0-9.]+ m projects to 0\\.\\d+ px"), (0.001, "projects")])
def test_translations_in_another_unit_are_refused(tmp_path, rng, factor, what):
    root, _ = write_lmo(tmp_path, rng)
    gt_path = root / "test" / "000002" / "scene_gt.json"
    gt = json.loads(gt_path.read_text())
    for instances in gt.values():
        for inst in instances:
            inst["cam_t_m2c"] = [v * factor for v in inst["cam_t_m2c"]]
    gt_path.write_text(json.dumps(gt))
    with pytest.raises(ValueError, match=f"scene_gt.json: image 3 instance 0 \\(obj_id 1\\) .*{what}"):
        BopDataset(root, "test")


def test_an_instance_behind_the_camera_is_refused(tmp_path, rng):
    root, _ = write_lmo(tmp_path, rng)
    gt_path = root / "test" / "000002" / "scene_gt.json"
    gt = json.loads(gt_path.read_text())
    gt["7"][1]["cam_t_m2c"][2] *= -1
    gt_path.write_text(json.dumps(gt))
    with pytest.raises(ValueError, match=r"image 7 instance 1 \(obj_id 1\) is behind the camera"):
        BopDataset(root, "test")


def test_synth_refuses_metre_models_and_writes_nothing(tmp_path, capsys):
    models = write_box_models(tmp_path / "models", 0.001, 0.001)
    out = tmp_path / "out"
    assert main(["synth", "--models", str(models), "--out", str(out), "--n", "1", "--quiet"]) == 2
    assert "in metres?" in capsys.readouterr().err
    assert not out.exists() or not any(out.rglob("*"))

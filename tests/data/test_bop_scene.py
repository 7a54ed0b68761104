"""read_scene: a scene folder's JSONs are checked, and every problem names the file."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from e2e_segpose.data.bop_scene import read_scene

from bop_layouts import write_lmo


@pytest.fixture
def lmo(tmp_path, rng) -> tuple[Path, dict]:
    return write_lmo(tmp_path, rng)


def test_bad_json_names_the_file(lmo):
    root, _ = lmo
    scene = root / "test" / "000002"
    (scene / "scene_gt.json").write_text('{"3": [{"obj_id": 1, "cam_R_m2c": [1, 0')
    with pytest.raises(ValueError, match="scene_gt.json"):
        read_scene(scene)
    (scene / "scene_gt.json").write_text('{"3": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1]}]}')
    with pytest.raises(ValueError, match=r"scene_gt.json.*cam_R_m2c"):
        read_scene(scene)
    (scene / "scene_gt.json").write_text(
        '{"3": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 1]}]}'
    )
    with pytest.raises(ValueError, match=r"scene_gt.json.*cam_t_m2c"):
        read_scene(scene)


def test_bad_camera_and_info_files(lmo):
    root, _ = lmo
    scene = root / "test" / "000002"
    camera = json.loads((scene / "scene_camera.json").read_text())
    camera["7"]["cam_K"] = camera["7"]["cam_K"][:8]
    (scene / "scene_camera.json").write_text(json.dumps(camera))
    with pytest.raises(ValueError, match=r"scene_camera.json.*cam_K"):
        read_scene(scene)
    (scene / "scene_camera.json").unlink()
    with pytest.raises(FileNotFoundError, match="scene_camera.json"):
        read_scene(scene)


def test_bad_gt_info_names_the_file(lmo):
    root, _ = lmo
    scene = root / "test" / "000002"
    path = scene / "scene_gt_info.json"
    info = json.loads(path.read_text())
    del info["3"][1]["visib_fract"]
    path.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="scene_gt_info.json"):
        read_scene(scene)
    info["3"] = info["3"][:1]
    path.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="scene_gt_info.json"):
        read_scene(scene)

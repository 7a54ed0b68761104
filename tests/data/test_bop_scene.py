"""read_scene: a scene folder's JSONs are checked, and every problem names the file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from e2e_segpose.data.bop_dataset import BopDataset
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


def _with_rotation(scene: Path, im_id: str, k: int, R) -> None:
    path = scene / "scene_gt.json"
    gt = json.loads(path.read_text())
    gt[im_id][k]["cam_R_m2c"] = [float(v) for v in np.reshape(R, 9)]
    path.write_text(json.dumps(gt))


CHANGES = {"scaled": lambda R: 3 * R, "reflected": lambda R: -R, "sheared": lambda R: R @ np.diag([1.0, 1.0, 1.01])}


@pytest.mark.parametrize("change", CHANGES.values(), ids=CHANGES.keys())
def test_a_cam_R_that_is_no_rotation_names_the_file_image_and_object(lmo, change):
    root, truth = lmo
    scene = root / "test" / "000002"
    R = np.reshape(truth[7]["gts"][1]["cam_R_m2c"], (3, 3))  # image 7, instance 1: obj_id 1
    _with_rotation(scene, "7", 1, change(R))
    message = r"scene_gt.json: image 7 instance 1 \(obj_id 1\) cam_R_m2c is not a rotation"
    with pytest.raises(ValueError, match=message):
        read_scene(scene)


@pytest.mark.parametrize("digits", [8, 6])
def test_rotations_rounded_as_bop_prints_them_are_read(lmo, digits):
    root, truth = lmo
    scene = root / "test" / "000002"
    path = scene / "scene_gt.json"
    gt = json.loads(path.read_text())
    for instances in gt.values():
        for instance in instances:
            instance["cam_R_m2c"] = [float(f"{v:.{digits}g}") for v in instance["cam_R_m2c"]]
    path.write_text(json.dumps(gt))
    records = {r.im_id: r for r in read_scene(scene)}
    for im_id, record in records.items():
        for got, want in zip(record.gts, gt[str(im_id)]):
            np.testing.assert_array_equal(got.R, np.reshape(want["cam_R_m2c"], (3, 3)))


def test_the_bop_reader_names_the_file_and_image_of_a_bad_camera(tmp_path, rng):
    root, _ = write_lmo(tmp_path, rng)
    path = root / "test" / "000002" / "scene_camera.json"
    cameras = json.loads(path.read_text())
    cameras["7"]["cam_K"][0] = 0.0
    path.write_text(json.dumps(cameras))
    with pytest.raises(ValueError, match=r"scene_camera\.json: image 7 cam_K must be a pinhole camera.*fx = 0"):
        BopDataset(root, "test")

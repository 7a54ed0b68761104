"""BOP I/O: round trips, the real lmo / ycbv layouts (written here by hand), and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from e2e_segpose.data.bop import (
    BopDataset,
    atomic_write_bytes,
    read_models,
    remove_temp_files,
    write_models,
    write_sample,
    write_split,
)
from e2e_segpose.data.sample import Instance, Sample
from e2e_segpose.geometry import random_rotation

LMO_K = [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0]
YCBV_UW_K = [1066.778, 0.0, 312.9869, 0.0, 1067.487, 241.3109, 0.0, 0.0, 1.0]
YCBV_CMU_K = [1077.836, 0.0, 323.7872, 0.0, 1078.189, 279.6921, 0.0, 0.0, 1.0]


# ---------------------------------------------------------------------------------------------
# Hand-written BOP files (independent of the writers under test)
# ---------------------------------------------------------------------------------------------


def _dump(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2))


def _ascii_ply(path: Path, half_mm: tuple[float, float, float], colour: tuple[int, int, int]) -> None:
    """A box as BOP ships its models: ASCII PLY in mm with normals and vertex colours."""
    box = trimesh.creation.box(np.array(half_mm) * 2)
    lines = [
        "ply", "format ascii 1.0", "comment created by hand", f"element vertex {len(box.vertices)}",
        "property float x", "property float y", "property float z",
        "property float nx", "property float ny", "property float nz",
        "property uchar red", "property uchar green", "property uchar blue",
        f"element face {len(box.faces)}", "property list uchar int vertex_indices", "end_header",
    ]  # fmt: skip
    normals = box.vertex_normals
    lines += [
        " ".join(f"{v:.6f}" for v in (*p, *n)) + " " + " ".join(map(str, colour)) for p, n in zip(box.vertices, normals)
    ]
    lines += ["3 " + " ".join(map(str, f)) for f in box.faces]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def _png(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), array)


def _pose(rng, depth_mm: float) -> tuple[list[float], list[float]]:
    R = random_rotation(rng)
    t = [float(rng.uniform(-100, 100)), float(rng.uniform(-80, 80)), depth_mm]
    return [float(v) for v in R.reshape(9)], t


def _write_scene(
    scene_dir: Path, images: dict[int, tuple[list[float], list[int]]], rng, ext: str = "png", size=(480, 640)
) -> dict:
    """A scene in BOP layout; ``images`` maps im_id -> (cam_K, obj_ids). Returns the truth."""
    camera, gt, info, truth = {}, {}, {}, {}
    for im_id, (K, obj_ids) in images.items():
        camera[str(im_id)] = {"cam_K": K, "depth_scale": 0.1}
        gts, infos, masks = [], [], []
        for k, obj_id in enumerate(obj_ids):
            R, t = _pose(rng, float(rng.uniform(600, 1100)))
            gts.append({"cam_R_m2c": R, "cam_t_m2c": t, "obj_id": obj_id})
            mask = np.zeros(size, np.uint8)
            cv2.circle(
                mask, (int(rng.integers(50, size[1] - 50)), int(rng.integers(50, size[0] - 50))), 30 + 5 * k, 255, -1
            )
            infos.append(
                {"bbox_obj": [1, 2, 3, 4], "bbox_visib": [1, 2, 3, 4], "px_count_all": 4000, "px_count_valid": 3900,
                 "px_count_visib": int((mask > 0).sum()), "visib_fract": round(0.2 + 0.15 * k, 3)}
            )  # fmt: skip
            _png(scene_dir / "mask_visib" / f"{im_id:06d}_{k:06d}.png", mask)
            _png(scene_dir / "mask" / f"{im_id:06d}_{k:06d}.png", mask)
            masks.append(mask > 0)
        coarse = rng.integers(0, 256, size=(size[0] // 16, size[1] // 16, 3), dtype=np.uint8)
        image = cv2.resize(coarse, size[::-1], interpolation=cv2.INTER_LINEAR)  # smooth: JPEG keeps it close
        path = scene_dir / "rgb" / f"{im_id:06d}.{ext}"
        path.parent.mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(path), image[..., ::-1])
        _png(scene_dir / "depth" / f"{im_id:06d}.png", np.full(size, 7000, np.uint16))
        gt[str(im_id)], info[str(im_id)] = gts, infos
        truth[im_id] = {"K": np.reshape(K, (3, 3)), "gts": gts, "infos": infos, "masks": masks, "image": image}
    _dump(scene_dir / "scene_camera.json", camera)
    _dump(scene_dir / "scene_gt.json", gt)
    _dump(scene_dir / "scene_gt_info.json", info)
    return truth


def _models(models_dir: Path, info: dict[int, dict]) -> None:
    for obj_id in info:
        _ascii_ply(models_dir / f"obj_{obj_id:06d}.ply", (30.0 + obj_id, 20.0, 40.0), (10 * obj_id, 100, 200))
    _dump(models_dir / "models_info.json", {str(k): v for k, v in info.items()})


@pytest.fixture
def lmo(tmp_path, rng) -> tuple[Path, dict]:
    root = tmp_path / "lmo"
    flip = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
    _models(
        root / "models",
        {
            1: {
                "diameter": 102.099,
                "min_x": -37.9343,
                "min_y": -38.7996,
                "min_z": -45.8845,
                "size_x": 75.8686,
                "size_y": 77.5992,
                "size_z": 91.769,
            },
            5: {"diameter": 201.404},
            6: {"diameter": 154.546},
            10: {"diameter": 164.628, "symmetries_discrete": [flip]},
            11: {"diameter": 175.889, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
        },
    )
    truth = _write_scene(root / "test" / "000002", {3: (LMO_K, [1, 5, 6]), 7: (LMO_K, [6, 1, 5, 11])}, rng)
    _dump(root / "test_targets_bop19.json", [{"im_id": 7, "inst_count": 1, "obj_id": 1, "scene_id": 2}])
    return root, truth


def _check_image(sample: Sample, truth: dict, keep=None) -> None:
    np.testing.assert_array_equal(sample.image, truth["image"])
    np.testing.assert_array_equal(sample.K, truth["K"])
    expected = [k for k, g in enumerate(truth["gts"]) if keep is None or g["obj_id"] in keep]
    assert [inst.obj_id for inst in sample.instances] == [truth["gts"][k]["obj_id"] for k in expected]
    for inst, k in zip(sample.instances, expected):
        np.testing.assert_array_equal(inst.R, np.reshape(truth["gts"][k]["cam_R_m2c"], (3, 3)))
        np.testing.assert_allclose(inst.t, np.array(truth["gts"][k]["cam_t_m2c"]) / 1000.0, rtol=1e-15)
        np.testing.assert_array_equal(inst.mask_visib, truth["masks"][k])
        assert inst.visib_fract == truth["infos"][k]["visib_fract"]


def test_reads_the_lmo_layout(lmo):
    root, truth = lmo
    ds = BopDataset(root, "test")
    assert len(ds) == 2 and ds.image_ids == [(2, 3), (2, 7)]
    for sample, im_id in zip(ds, (3, 7)):
        assert sample.image.shape == (480, 640, 3) and (sample.scene_id, sample.im_id) == (2, im_id)
        _check_image(sample, truth[im_id])
    assert ds[-1].im_id == 7
    with pytest.raises(IndexError):
        ds[2]


def test_lmo_object_filter_targets_and_visibility(lmo):
    root, truth = lmo
    ds = BopDataset(root, "test", obj_ids=[1, 6])
    _check_image(ds[0], truth[3], keep={1, 6})
    _check_image(ds[1], truth[7], keep={1, 6})
    bop19 = BopDataset(root, "test", targets=root / "test_targets_bop19.json")
    assert bop19.image_ids == [(2, 7)]
    visible = BopDataset(root, "test", min_visib_fract=0.4)
    assert [i.visib_fract for i in visible[1].instances] == [0.5, 0.65]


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


@pytest.fixture
def ycbv(tmp_path, rng) -> tuple[Path, dict]:
    root = tmp_path / "ycbv"
    _models(root / "models", {1: {"diameter": 172.063}, 2: {"diameter": 269.573}})
    _models(root / "models_fine", {1: {"diameter": 172.1}, 2: {"diameter": 269.6}})
    _dump(
        root / "camera_uw.json",
        {"fx": 1066.778, "fy": 1067.487, "cx": 312.9869, "cy": 241.3109, "width": 640, "height": 480},
    )
    _dump(
        root / "camera_cmu.json",
        {"fx": 1077.836, "fy": 1078.189, "cx": 323.7872, "cy": 279.6921, "width": 640, "height": 480},
    )
    truth = {
        "test": _write_scene(root / "test" / "000048", {1: (YCBV_UW_K, [1, 2])}, rng),
        "real_uw": _write_scene(root / "train_real" / "000000", {1: (YCBV_UW_K, [2]), 2: (YCBV_UW_K, [1, 2])}, rng),
        "real_cmu": _write_scene(root / "train_real" / "000060", {1: (YCBV_CMU_K, [1])}, rng),
        "pbr": _write_scene(root / "train_pbr" / "000000", {0: (YCBV_UW_K, [2, 1])}, rng, ext="jpg"),
    }
    return root, truth


def test_reads_the_ycbv_layout(ycbv):
    root, truth = ycbv
    test = BopDataset(root, "test")
    assert test.image_ids == [(48, 1)]
    _check_image(test[0], truth["test"][1])
    real = BopDataset(root, "train_real")
    assert real.image_ids == [(0, 1), (0, 2), (60, 1)]
    _check_image(real[1], truth["real_uw"][2])
    _check_image(real[2], truth["real_cmu"][1])  # the other camera, per image
    assert real[2].K[0, 0] == 1077.836 and real[0].K[0, 0] == 1066.778


def test_ycbv_jpg_images_and_model_folders(ycbv):
    root, truth = ycbv
    pbr = BopDataset(root, "train_pbr")[0]
    expected = truth["pbr"][0]
    assert pbr.image.shape == (480, 640, 3)
    assert np.abs(pbr.image.astype(int) - expected["image"]).mean() < 3  # lossy JPEG
    assert [i.obj_id for i in pbr.instances] == [2, 1]
    np.testing.assert_array_equal(pbr.instances[1].mask_visib, expected["masks"][1])
    assert BopDataset(root, "test").objects[0].diameter == pytest.approx(0.172063)
    assert BopDataset(root, "test", models_subdir="models_fine").objects[0].diameter == pytest.approx(0.1721)


# ---------------------------------------------------------------------------------------------
# Writers
# ---------------------------------------------------------------------------------------------


def _random_sample(rng, scene_id: int, im_id: int, obj_ids: list[int], size=(30, 40)) -> Sample:
    instances = [
        Instance(
            obj_id=o,
            R=random_rotation(rng),
            t=np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.4, 1.5)]),
            mask_visib=rng.random(size) < 0.3,
            visib_fract=float(rng.uniform(0, 1)),
        )
        for o in obj_ids
    ]
    K = np.array(
        [
            [rng.uniform(400, 600), 0.0, rng.uniform(10, 30)],
            [0.0, rng.uniform(400, 600), rng.uniform(10, 20)],
            [0.0, 0.0, 1.0],
        ]
    )
    return Sample(rng.integers(0, 256, size=(*size, 3), dtype=np.uint8), K, instances, scene_id, im_id)


def test_write_then_read_round_trip(tmp_path, rng):
    samples = [
        _random_sample(rng, s, i, ids) for s, i, ids in [(1, 4, [3, 1]), (0, 2, [2]), (0, 0, [1, 2, 3]), (1, 0, [])]
    ]
    write_split(tmp_path / "train", samples)
    (tmp_path / "train" / "notes").mkdir()  # not a scene folder: ignored
    ds = BopDataset(tmp_path, "train")
    assert ds.image_ids == [(0, 0), (0, 2), (1, 0), (1, 4)]
    by_id = {(s.scene_id, s.im_id): s for s in samples}
    for got in ds:
        want = by_id[(got.scene_id, got.im_id)]
        np.testing.assert_array_equal(got.image, want.image)
        np.testing.assert_array_equal(got.K, want.K)
        assert len(got.instances) == len(want.instances)
        for a, b in zip(got.instances, want.instances):
            assert a.obj_id == b.obj_id and a.visib_fract == b.visib_fract
            np.testing.assert_array_equal(a.R, b.R)
            np.testing.assert_allclose(a.t, b.t, rtol=1e-15, atol=0)
            np.testing.assert_array_equal(a.mask_visib, b.mask_visib)
    info = json.loads((tmp_path / "train" / "000000" / "scene_gt_info.json").read_text())
    assert info["2"][0]["px_count_visib"] == int(by_id[(0, 2)].instances[0].mask_visib.sum())
    # adding one image to an existing scene keeps the others
    extra = _random_sample(rng, 0, 9, [4])
    write_sample(tmp_path / "train", extra)
    assert BopDataset(tmp_path, "train").image_ids == [(0, 0), (0, 2), (0, 9), (1, 0), (1, 4)]


def test_models_round_trip(tmp_path, objects):
    write_models(objects, tmp_path / "models")
    info = json.loads((tmp_path / "models" / "models_info.json").read_text())
    assert sorted(info) == ["1", "2", "3", "4", "5", "6"]
    assert info["1"]["symmetries_continuous"] == [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    assert "symmetries_continuous" not in info["3"]
    back = read_models(tmp_path / "models")
    for a, b in zip(objects, back):
        assert (a.obj_id, a.symmetric) == (b.obj_id, b.symmetric)
        assert b.diameter == pytest.approx(a.diameter, rel=1e-12)
        np.testing.assert_allclose(b.mesh.vertices, a.mesh.vertices, atol=1e-6)
        np.testing.assert_array_equal(b.mesh.faces, a.mesh.faces)
        np.testing.assert_array_equal(b.mesh.visual.vertex_colors, a.mesh.visual.vertex_colors)
        np.testing.assert_allclose(b.keypoints, a.keypoints, atol=1e-6)
        assert info[str(a.obj_id)]["diameter"] == pytest.approx(a.diameter * 1000)
        np.testing.assert_allclose(info[str(a.obj_id)]["min_x"], a.mesh.vertices[:, 0].min() * 1000)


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


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------


def test_bad_json_names_the_file(lmo):
    root, _ = lmo
    scene = root / "test" / "000002"
    (scene / "scene_gt.json").write_text('{"3": [{"obj_id": 1, "cam_R_m2c": [1, 0')
    with pytest.raises(ValueError, match="scene_gt.json"):
        BopDataset(root, "test")
    (scene / "scene_gt.json").write_text('{"3": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1]}]}')
    with pytest.raises(ValueError, match=r"scene_gt.json.*cam_R_m2c"):
        BopDataset(root, "test")
    (scene / "scene_gt.json").write_text(
        '{"3": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 1]}]}'
    )
    with pytest.raises(ValueError, match=r"scene_gt.json.*cam_t_m2c"):
        BopDataset(root, "test")


def test_bad_camera_and_info_files(lmo):
    root, _ = lmo
    scene = root / "test" / "000002"
    camera = json.loads((scene / "scene_camera.json").read_text())
    camera["7"]["cam_K"] = camera["7"]["cam_K"][:8]
    _dump(scene / "scene_camera.json", camera)
    with pytest.raises(ValueError, match=r"scene_camera.json.*cam_K"):
        BopDataset(root, "test")
    (scene / "scene_camera.json").unlink()
    with pytest.raises(FileNotFoundError, match="scene_camera.json"):
        BopDataset(root, "test")


def test_bad_gt_info_names_the_file(lmo):
    root, _ = lmo
    path = root / "test" / "000002" / "scene_gt_info.json"
    info = json.loads(path.read_text())
    del info["3"][1]["visib_fract"]
    _dump(path, info)
    with pytest.raises(ValueError, match="scene_gt_info.json"):
        BopDataset(root, "test")
    info["3"] = info["3"][:1]
    _dump(path, info)
    with pytest.raises(ValueError, match="scene_gt_info.json"):
        BopDataset(root, "test")


def test_missing_and_corrupt_images_name_the_file(lmo):
    root, _ = lmo
    rgb = root / "test" / "000002" / "rgb"
    good = (rgb / "000003.png").read_bytes()
    (rgb / "000003.png").write_bytes(good[: len(good) // 2])  # truncated
    ds = BopDataset(root, "test")
    with pytest.raises(ValueError, match="000003.png"):
        ds[0]
    (rgb / "000003.png").write_bytes(b"not an image at all")
    with pytest.raises(ValueError, match="000003.png"):
        ds[0]
    ds[1]  # the other image is fine
    (rgb / "000003.png").unlink()
    with pytest.raises(FileNotFoundError, match="000003"):
        BopDataset(root, "test")


def test_truncated_jpeg_is_rejected(ycbv):
    root, _ = ycbv
    path = root / "train_pbr" / "000000" / "rgb" / "000000.jpg"
    path.write_bytes(path.read_bytes()[:5000])
    with pytest.raises(ValueError, match="000000.jpg"):
        BopDataset(root, "train_pbr")[0]


def test_bad_masks_name_the_file(lmo):
    root, _ = lmo
    masks = root / "test" / "000002" / "mask_visib"
    _png(masks / "000003_000001.png", np.zeros((240, 320), np.uint8))
    with pytest.raises(ValueError, match="000003_000001.png"):
        BopDataset(root, "test")[0]
    (masks / "000003_000001.png").unlink()
    with pytest.raises(FileNotFoundError, match="000003_000001.png"):
        BopDataset(root, "test")[0]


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


def test_missing_split_and_empty_split(tmp_path):
    with pytest.raises(FileNotFoundError, match="test"):
        BopDataset(tmp_path, "test")
    (tmp_path / "test").mkdir()
    with pytest.raises(ValueError, match="no scene folders"):
        BopDataset(tmp_path, "test")


def test_writer_checks_shapes_and_names_the_field(tmp_path, rng):
    sample = _random_sample(rng, 0, 0, [1])
    bad_image = Sample(sample.image.astype(np.float32), sample.K, sample.instances)
    with pytest.raises(ValueError, match=r"samples\[0\].image"):
        write_split(tmp_path, [bad_image])
    with pytest.raises(ValueError, match=r"samples\[1\].K"):
        write_split(tmp_path, [sample, Sample(sample.image, np.eye(4), [])])
    sample.instances[0].mask_visib = np.zeros((3, 3), bool)
    with pytest.raises(ValueError, match=r"instances\[0\].mask_visib"):
        write_split(tmp_path, [sample])
    sample.instances[0].mask_visib = np.zeros((30, 40), bool)
    sample.instances[0].t = np.zeros(4)
    with pytest.raises(ValueError, match=r"instances\[0\]"):
        write_split(tmp_path, [sample])


def test_atomic_writes_leave_no_partial_file(tmp_path):
    target = tmp_path / "a.json"
    atomic_write_bytes(target, b"old")
    with pytest.raises(TypeError):
        atomic_write_bytes(target, "not bytes")  # type: ignore[arg-type]
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
    (tmp_path / ".a.json.tmp-123-abc").write_bytes(b"partial")
    assert remove_temp_files(tmp_path) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_object_names_survive_a_models_round_trip(tmp_path, objects):
    from e2e_segpose.data.bop import read_models, write_models

    write_models(objects[:2], tmp_path / "models")
    assert [o.name for o in read_models(tmp_path / "models")] == [o.name for o in objects[:2]]
    assert [o.name for o in read_models(tmp_path / "models", names={1: "tin"})] == ["tin", objects[1].name]

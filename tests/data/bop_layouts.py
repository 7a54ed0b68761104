"""Hand-written BOP datasets in the ``lmo`` and ``ycbv`` layouts (independent of the writers under test).

Shared by the tests of the BOP readers, which import it by name as the suite imports
``conftest`` (a second ``conftest.py`` here would replace the top-level one in ``sys.modules``):
:func:`write_lmo` writes one test scene of Occluded-LINEMOD's shape (five models, two images, a
BOP'19 targets file), :func:`write_ycbv` YCB-Video's splits with two cameras, JPEG
``train_pbr`` images and a second model folder. Both return ``(root, truth)``.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import trimesh

from e2e_segpose.geometry import random_rotation

LMO_K = [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0]
YCBV_UW_K = [1066.778, 0.0, 312.9869, 0.0, 1067.487, 241.3109, 0.0, 0.0, 1.0]
YCBV_CMU_K = [1077.836, 0.0, 323.7872, 0.0, 1078.189, 279.6921, 0.0, 0.0, 1.0]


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
        " ".join(f"{v:.6f}" for v in (*p, *n)) + " " + " ".join(map(str, colour))
        for p, n in zip(box.vertices, normals)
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


def write_lmo(tmp_path: Path, rng: np.random.Generator) -> tuple[Path, dict]:
    """``tmp_path/lmo``: models 1, 5, 6, 10 (discrete symmetry), 11 (continuous); test scene 2, images 3 and 7."""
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


def write_ycbv(tmp_path: Path, rng: np.random.Generator) -> tuple[Path, dict]:
    """``tmp_path/ycbv``: ``test``, ``train_real`` (two cameras) and ``train_pbr`` (JPEG) splits."""
    root = tmp_path / "ycbv"
    _models(root / "models", {1: {"diameter": 172.063}, 2: {"diameter": 119.573}})
    _models(root / "models_fine", {1: {"diameter": 172.1}, 2: {"diameter": 119.6}})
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

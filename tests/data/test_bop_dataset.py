"""BopDataset: the lmo / ycbv layouts (hand-written in bop_layouts.py), write_split round trips, bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from e2e_segpose.data.bop_dataset import BopDataset, write_split
from e2e_segpose.data.sample import Instance, Sample
from e2e_segpose.geometry import random_rotation

from bop_layouts import write_lmo, write_ycbv


@pytest.fixture
def lmo(tmp_path, rng) -> tuple[Path, dict]:
    return write_lmo(tmp_path, rng)


@pytest.fixture
def ycbv(tmp_path, rng) -> tuple[Path, dict]:
    return write_ycbv(tmp_path, rng)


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
# Writing a split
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
    write_split(tmp_path / "train", [extra])
    assert BopDataset(tmp_path, "train").image_ids == [(0, 0), (0, 2), (0, 9), (1, 0), (1, 4)]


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


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------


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
    assert cv2.imwrite(str(masks / "000003_000001.png"), np.zeros((240, 320), np.uint8))
    with pytest.raises(ValueError, match="000003_000001.png"):
        BopDataset(root, "test")[0]
    (masks / "000003_000001.png").unlink()
    with pytest.raises(FileNotFoundError, match="000003_000001.png"):
        BopDataset(root, "test")[0]


def test_an_rgb_of_another_size_than_the_split_is_named_not_its_masks(tmp_path, rng):
    """One 640x480 rgb in a 320x240 split (its masks 320x240, as the split's): the error names that rgb,
    its size and the split's, whether or not the first image was read before."""
    write_split(tmp_path / "train", [_random_sample(rng, 0, i, [1], size=(240, 320)) for i in range(3)])
    rgb = tmp_path / "train" / "000000" / "rgb"
    assert cv2.imwrite(str(rgb / "000001.png"), np.zeros((480, 640, 3), np.uint8))
    message = (
        f"rgb {rgb / '000001.png'} is 640x480 (width x height), but the split's first image {rgb / '000000.png'} "
        "is 320x240: every image of a split has one size"
    )
    for read_before in ([], [0]):
        ds = BopDataset(tmp_path, "train")
        for i in read_before:
            assert ds[i].size == (320, 240)
        with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
            ds[1]
        assert ds[2].size == (320, 240)


def test_missing_split_and_empty_split(tmp_path):
    with pytest.raises(FileNotFoundError, match="test"):
        BopDataset(tmp_path, "test")
    (tmp_path / "test").mkdir()
    with pytest.raises(ValueError, match="no scene folders"):
        BopDataset(tmp_path, "test")

"""``Predictor`` on inputs it must refuse or accept, and the Fig. 3 row's pose panel (legend, hidden objects)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from e2e_segpose.geometry import intrinsics_matrix
from e2e_segpose.model import SegPoseNet
from e2e_segpose.model.checkpoint import ObjectRecord
from e2e_segpose.objects import bbox_corners
from e2e_segpose.predict import Predictor
from e2e_segpose.visualize import figure_row

K = intrinsics_matrix(300.0, 300.0, 63.5, 47.5)


@pytest.fixture(scope="module")
def predictor(objects):
    """An untrained tiny network for 128x96 images, run at a 64x64 input (so inputs are resized)."""
    torch.manual_seed(0)
    network = SegPoseNet(num_objects=2, backbone="tiny").eval()
    records = [ObjectRecord.of(o) for o in objects[:2]]
    return Predictor(network, records, (64, 64), K, (128, 96), torch.device("cpu"))


@pytest.mark.parametrize(
    "image, words",
    [
        (np.zeros((96, 128), np.uint8), "(96, 128) uint8"),  # grey: the input's shape, not the resized (64, 64)
        (np.zeros((96, 128, 4), np.uint8), "(96, 128, 4) uint8"),
        (np.zeros((96, 128, 3), np.int64), "(96, 128, 3) int64"),  # not the int32 OpenCV would make of it
        (torch.zeros(96, 128, 3, dtype=torch.uint8), "got a Tensor (convert it with .cpu().numpy())"),
        (np.zeros((50, 70, 3), np.uint8), "image is 70x50, but the camera is for 128x96 images"),
    ],
    ids=["grey", "rgba", "int64", "tensor", "other-size"],
)
def test_a_bad_image_is_refused_with_its_own_shape(predictor, image, words):
    with pytest.raises(ValueError, match="image") as info:
        predictor.predict(image)
    assert words in str(info.value)


def test_oracle_selects_with_the_ground_truth_given(predictor, objects):
    truth = [(objects[0].obj_id, np.eye(3), np.array([0.0, 0.0, 0.5]))]
    poses = predictor.predict(np.full((96, 128, 3), 128, np.uint8), "oracle", ground_truth=truth)
    assert isinstance(poses, list)  # without the ground truth reaching the fusion: "oracle needs ground_truth"


@pytest.mark.parametrize("strategy", ["oracle", "wpnp-oracle"])
def test_an_empty_ground_truth_reaches_the_fusion_as_an_image_without_instances(predictor, strategy, monkeypatch):
    """``[]``: an image without annotated instances (``test_estimate.py`` checks what the oracle
    strategies then give); ``None``: not known, which they refuse."""
    import e2e_segpose.predict as module

    seen = []
    real = module.estimate_all
    monkeypatch.setattr(module, "estimate_all", lambda *a, **k: seen.append(k["ground_truth"]) or real(*a, **k))
    image = np.full((96, 128, 3), 128, np.uint8)
    assert predictor.predict(image, strategy, ground_truth=[]) == []
    assert seen == [[[]]]
    with pytest.raises(ValueError, match="ground_truth"):
        predictor.predict(image, strategy)  # not given at all: refused, not an empty answer
    assert seen[-1] is None


def _pose_panel(path) -> np.ndarray:
    """``(H, W/4, 3)`` the right quarter of a figure row: the pose panel and what lies under it."""
    pixels = np.asarray(Image.open(path).convert("RGB")).astype(int)
    return pixels[:, 3 * pixels.shape[1] // 4 :]


def _count(pixels: np.ndarray, colour: tuple[int, int, int]) -> int:
    return int((np.abs(pixels - np.array(colour)).max(axis=-1) < 60).sum())


def _figure(path, objects, ground_truth=()):
    image = np.full((96, 128, 3), 128, np.uint8)  # grey: no pure red or green of its own
    outlines = {o.obj_id: bbox_corners(o.keypoints) for o in objects[:2]}
    return figure_row(image, np.zeros((12, 16), int), 3, [], [], outlines, K, path, ground_truth=ground_truth)


def test_the_pose_panel_has_a_legend_even_with_nothing_to_outline(tmp_path, objects):
    panel = _pose_panel(_figure(tmp_path / "empty.png", objects))
    assert _count(panel, (255, 0, 0)) > 20  # the estimate's red in the key
    assert _count(panel, (0, 255, 0)) == 0  # no ground truth given, none in the key


def test_a_fully_hidden_object_is_outlined_dashed(tmp_path, objects):
    pose = (objects[0].obj_id, np.eye(3), np.array([0.0, 0.0, 0.6]))
    solid = _count(_pose_panel(_figure(tmp_path / "seen.png", objects, [pose])), (0, 255, 0))
    dashed = _count(_pose_panel(_figure(tmp_path / "hidden.png", objects, [(*pose, False)])), (0, 255, 0))
    assert solid > 100 and dashed < 0.85 * solid

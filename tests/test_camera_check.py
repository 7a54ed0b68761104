"""One pinhole camera check (geometry.check_camera_matrix) at every door: fusion, Predictor, CLI (the BOP
reader's in tests/data/test_bop_scene.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from e2e_segpose.cli import main
from e2e_segpose.estimate import estimate_poses
from e2e_segpose.fusion.checks import batch_cameras
from e2e_segpose.geometry import check_camera_matrix, intrinsics_matrix
from e2e_segpose.model import SegPoseNet, save_checkpoint
from e2e_segpose.model.checkpoint import Checkpoint, ObjectRecord
from e2e_segpose.predict import Predictor
from e2e_segpose.recipe import Recipe

from synthetic_outputs import BOX, SyntheticOutput

K = intrinsics_matrix(572.4, 573.6, 325.3, 242.0)
MIRRORED = intrinsics_matrix(-572.4, 573.6, 325.3, 242.0)


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (np.eye(2), r"K must be a \(3, 3\) camera matrix, got shape \(2, 2\)"),
        (np.zeros((3, 3)), "focal lengths fx = 0 and fy = 0 must be positive"),
        (MIRRORED, "fx = -572.4 .* must be positive"),
        (np.full((3, 3), np.nan), "K must be finite"),
        (K * [[1, 1, 1], [1, 1, 1], [1, 1, 2]], r"rows below the diagonal"),  # K[2, 2] = 2
        ("abc", "K must be"),
    ],
)
def test_check_camera_matrix_refuses_what_is_not_a_pinhole_camera(bad, message):
    with pytest.raises(ValueError, match=message):
        check_camera_matrix(bad)


def test_check_camera_matrix_accepts_skew_batches_and_tensors():
    skewed = K.copy()
    skewed[0, 1] = 0.5
    assert check_camera_matrix(skewed).dtype == np.float64
    assert check_camera_matrix(torch.from_numpy(np.stack([K, skewed])).float(), batched=True).shape == (2, 3, 3)
    with pytest.raises(ValueError, match=r"camera_K\[1\] must be a pinhole camera"):
        batch_cameras(np.stack([K, MIRRORED]), 2)
    with pytest.raises(ValueError, match=r"shape \(2, 3, 3\)"):
        check_camera_matrix(np.stack([K, K]))  # not batched


@pytest.fixture(scope="module")
def checkpoint(objects, tmp_path_factory):
    recipe = Recipe.from_dict({"model": {"backbone": "tiny"}, "data": {"input_width": 64, "input_height": 64}})
    path = tmp_path_factory.mktemp("ckpt") / "c.pt"
    return save_checkpoint(path, Checkpoint(SegPoseNet(1, backbone="tiny"), recipe, [ObjectRecord.of(objects[0])]))


@pytest.mark.parametrize(
    ("camera", "size", "message"),
    [
        (np.eye(2), (640, 480), r"K must be a \(3, 3\) camera matrix"),
        (MIRRORED, (640, 480), "fx = -572.4"),
        (np.zeros((3, 3)), (640, 480), "fx = 0"),
        (K, (640, 0), r"image_size must be \(W, H\), two positive integers"),
    ],
)
def test_predictor_refuses_a_bad_camera(checkpoint, camera, size, message):
    with pytest.raises(ValueError, match=message):
        Predictor.from_checkpoint(checkpoint, K=camera, image_size=size)


def test_estimate_poses_refuses_an_image_size_given_as_height_width():
    scene = SyntheticOutput(1, len(BOX), grid=(30, 40), image_size=(320, 240))
    assert estimate_poses(scene.output(), BOX[None], K, (320, 240)) == [[]]  # nothing painted, accepted
    with pytest.raises(ValueError, match=r"image_size \(W, H\) = \(240, 320\) is portrait .* 30 x 40 cells"):
        estimate_poses(scene.output(), BOX[None], K, (240, 320))


@pytest.mark.parametrize("text", ["0,500,320,240", "-500,500,320,240", "500,nan,320,240"])
def test_the_command_line_camera_uses_the_same_check(tmp_path, capsys, text):
    out = tmp_path / "s"
    assert main(["synth", "--out", str(out), "--n", "1", "--camera", text]) == 2
    assert "argument --camera" in capsys.readouterr().err
    assert not out.exists()

"""Argument checks of the fusion: each error names the argument."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from e2e_segpose.fusion.checks import as_numpy, as_tensor, batch_cameras, check_obj_ids, check_output, pixel_scale
from e2e_segpose.model.output import SegPoseOutput

from synthetic_outputs import CAMERA, handcrafted_output


def test_output_shapes_are_checked():
    out = handcrafted_output()
    assert check_output(out) == (1, 5, 2)
    with pytest.raises(ValueError, match="output.conf_logits"):
        check_output(SegPoseOutput(out.seg_logits, out.kp_offsets, out.conf_logits[:, :1]))
    with pytest.raises(ValueError, match="output must be a SegPoseOutput"):
        check_output(out.seg_logits)


def test_cameras_sizes_and_ids():
    cameras = batch_cameras(CAMERA, 3)
    assert cameras.shape == (3, 3, 3) and cameras.dtype == torch.float64
    torch.testing.assert_close(cameras[2], torch.from_numpy(CAMERA))
    assert batch_cameras(torch.from_numpy(np.stack([CAMERA] * 2)).float(), 2).dtype == torch.float64
    with pytest.raises(ValueError, match="camera_K"):
        batch_cameras(CAMERA[:2], 1)
    with pytest.raises(ValueError, match="image_size"):
        pixel_scale((640, float("nan")), torch.zeros(1))
    assert pixel_scale((640, 480), torch.zeros(1, dtype=torch.float64)).tolist() == [640.0, 480.0]
    assert check_obj_ids(None, 3) == [1, 2, 3]
    with pytest.raises(ValueError, match="obj_ids"):
        check_obj_ids([4, 5], 3)


def test_arrays_must_be_finite_and_shaped():
    with pytest.raises(ValueError, match="keypoints_3d must be finite"):
        as_tensor(np.full((2, 3), np.nan), "keypoints_3d", (2, 3), "cpu")
    assert as_tensor(np.zeros((2, 3)), "x", (2, 3), "cpu").dtype == torch.float64
    assert as_tensor(torch.zeros(2, 3), "x", (2, 3), "cpu").dtype == torch.float32  # float tensors keep their dtype
    with pytest.raises(ValueError, match="camera_K must have shape"):
        as_numpy(torch.eye(4), "camera_K", (3, 3))

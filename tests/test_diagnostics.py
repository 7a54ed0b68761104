"""Keypoint diagnostics against hand-computed errors on a non-square 2x4 grid."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from e2e_segpose.data.targets import GridTargets
from e2e_segpose.diagnostics import KeypointDiagnostics, write_keypoint_table
from e2e_segpose.model import SegPoseOutput
from e2e_segpose.synth.embedded import embedded_objects

# a 32x16 input: 2x4 cells of 8 px; one regression unit is 3.2 px in x and 1.6 px in y
W, H = 32, 16
UNIT_PX = torch.tensor([W / 10, H / 10])


def _targets() -> GridTargets:
    cls = np.zeros((2, 4), dtype=np.int64)
    cls[0, 0], cls[1, 3] = 1, 2
    kp2d = np.zeros((2, 4, 1, 2), dtype=np.float32)
    kp2d[0, 0, 0] = np.array([10.0, 12.0]) / UNIT_PX.numpy()  # cell (0, 0) has its centre at (4, 4) px
    kp2d[1, 3, 0] = np.array([28.0, 12.0]) / UNIT_PX.numpy()  # exactly the centre of cell (1, 3)
    return GridTargets(cls=cls, instance=np.where(cls > 0, cls - 1, -1), kp2d=kp2d)


def _output(offset_px: tuple[float, float], conf: tuple[float, float]) -> SegPoseOutput:
    seg = torch.zeros(1, 3, 2, 4)
    seg[0, 1, 0, 0] = 5.0  # class 1 right
    seg[0, 1, 1, 3] = 5.0  # the class-2 cell called class 1: wrong
    offsets = torch.zeros(1, 1, 2, 2, 4)
    offsets[0, 0, :, 0, 0] = torch.tensor(offset_px) / UNIT_PX
    logits = torch.zeros(1, 1, 2, 4)
    logits[0, 0, 0, 0] = torch.logit(torch.tensor(conf[0]))
    logits[0, 0, 1, 3] = torch.logit(torch.tensor(conf[1]))
    return SegPoseOutput(seg_logits=seg, kp_offsets=offsets, conf_logits=logits)


def test_errors_confidences_and_segmentation_equal_hand_computed_values(tmp_path):
    objects = embedded_objects()[:2]
    diagnostics = KeypointDiagnostics(objects, (W, H), conf_threshold=0.5)
    # class 1: the prediction lands at (4 + 3, 4 + 4) px against (10, 12): error (3, 4) -> 5 px
    diagnostics.add(_output((3.0, 4.0), (0.7, 0.2)), [_targets()])
    first, second, average = diagnostics.rows()
    assert first["object"] == objects[0].name and first["cells"] == 1
    assert first["kp err px"] == pytest.approx(5.0) and first["kp err px median"] == pytest.approx(5.0)
    assert first["cell-centre err px"] == pytest.approx(10.0)  # (6, 8) px
    assert first["<=5px"] == 1.0 and first["seg acc"] == 1.0
    assert first["conf mean"] == pytest.approx(0.7) and first["conf>0.5"] == 1.0
    assert (
        second["kp err px"] == pytest.approx(0.0, abs=1e-9) and second["seg acc"] == 0.0 and second["conf>0.5"] == 0.0
    )
    assert average["cells"] == 2 and average["kp err px"] == pytest.approx(2.5)

    # a second image: the prediction lands at (4 - 9, 4 - 8) px against (10, 12), error (15, 16) px
    diagnostics.add(_output((-9.0, -8.0), (0.9, 0.9)), [_targets()])
    first = diagnostics.rows()[0]
    assert first["kp err px"] == pytest.approx((5.0 + np.hypot(15.0, 16.0)) / 2)
    assert first["<=10px"] == 0.5 and first["cells"] == 2

    write_keypoint_table(diagnostics.rows(), tmp_path)
    assert (tmp_path / "keypoints.csv").read_text().startswith("object,cells,seg acc,kp err px")
    assert (tmp_path / "keypoints.md").read_text().count("\n") == 2 + 3


def test_mismatched_targets_are_refused():
    diagnostics = KeypointDiagnostics(embedded_objects()[:2], (W, H))
    with pytest.raises(ValueError, match="one per image"):
        diagnostics.add(_output((0.0, 0.0), (0.5, 0.5)), [])
    other_grid = GridTargets(
        cls=np.zeros((4, 2), dtype=np.int64), instance=np.full((4, 2), -1), kp2d=np.zeros((4, 2, 1, 2))
    )
    with pytest.raises(ValueError, match="does not match"):
        diagnostics.add(_output((0.0, 0.0), (0.5, 0.5)), [other_grid])
    more_keypoints = GridTargets(
        cls=np.zeros((2, 4), dtype=np.int64), instance=np.full((2, 4), -1), kp2d=np.zeros((2, 4, 8, 2))
    )
    with pytest.raises(ValueError, match="1 keypoints"):
        diagnostics.add(_output((0.0, 0.0), (0.5, 0.5)), [more_keypoints])
    with pytest.raises(ValueError, match="no object"):
        write_keypoint_table(diagnostics.rows(), "unused")

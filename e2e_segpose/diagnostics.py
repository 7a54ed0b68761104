"""Keypoint diagnostics: how close the network's per-cell keypoints and confidences are to the truth.

The pose tables say *whether* fusion worked; this table says *why not*. B-n and HC keep only the
candidates whose confidence exceeds the fusion threshold, and RANSAC-EPnP needs candidates within
its inlier threshold, so a network whose keypoints are tens of pixels off, or whose confidences
never pass the threshold, cannot give good poses whatever the fusion. Per object class, over the
ground-truth foreground cells of the test images (labelled as in training,
:func:`e2e_segpose.data.targets.make_grid_targets`), with distances in input pixels:

- ``cells``: foreground cells; ``seg acc``: the fraction whose argmax class is right;
- ``kp err px`` (mean and median): ``||c + h_i(c) - g_i||_2`` over cells and keypoints;
- ``cell-centre err px``: the same error for zero offsets (every keypoint at its cell centre). A
  network that learnt nothing about keypoints scores about this; one that learnt only where the
  object is scores a little below it;
- ``<=5px`` / ``<=10px``: fractions of predicted keypoints that close to the truth;
- ``conf mean``, ``conf>thr``: mean confidence and the fraction above ``conf_threshold``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from e2e_segpose.data.targets import GridTargets
from e2e_segpose.files import atomic_write_bytes, atomic_write_csv
from e2e_segpose.fusion.types import FusionConfig
from e2e_segpose.metrics import markdown_table, table_number
from e2e_segpose.model.output import KEYPOINT_SCALE, SegPoseOutput, cell_centres
from e2e_segpose.objects import ObjectModel

__all__ = ["KeypointDiagnostics", "write_keypoint_table"]

_CLOSE_PX = (5.0, 10.0)


class KeypointDiagnostics:
    """Accumulates per-class keypoint errors and confidences over test images.

    Args:
        objects: the network's objects, in class order (class ``k`` is ``objects[k - 1]``).
        input_size: network input ``(W, H)`` in pixels (regression units -> pixels).
        conf_threshold: the fusion's keypoint-confidence threshold (default: the authors').

    Attributes:
        skipped: images the caller could not make grid targets for (counted, not added).
    """

    def __init__(
        self,
        objects: Sequence[ObjectModel],
        input_size: tuple[int, int],
        conf_threshold: float = FusionConfig.conf_threshold,
    ) -> None:
        self.objects = list(objects)
        self.input_size = (int(input_size[0]), int(input_size[1]))
        self.conf_threshold = float(conf_threshold)
        self.skipped = 0
        classes = range(1, len(self.objects) + 1)
        self._errors: dict[int, list[np.ndarray]] = {k: [] for k in classes}
        self._centre_errors: dict[int, list[np.ndarray]] = {k: [] for k in classes}
        self._confidences: dict[int, list[np.ndarray]] = {k: [] for k in classes}
        self._seg_hits: dict[int, list[np.ndarray]] = {k: [] for k in classes}

    def add(self, output: SegPoseOutput, targets: Sequence[GridTargets]) -> None:
        """Add a batch: ``output`` of ``B`` images and their ``B`` grid targets.

        Raises:
            ValueError: the number of targets, their grid or their keypoint count differs from
                ``output``'s.
        """
        b, n, _, s_h, s_w = output.kp_offsets.shape
        if len(targets) != b:
            raise ValueError(f"targets: expected {b} (one per image of the output), got {len(targets)}")
        for target in targets:
            if target.grid_size != (s_h, s_w) or target.kp2d.shape[2] != n:
                raise ValueError(
                    f"targets: grid {target.grid_size} with {target.kp2d.shape[2]} keypoints does not match the "
                    f"output's grid {(s_h, s_w)} with {n} keypoints"
                )
        size = torch.tensor(self.input_size, dtype=torch.float64)  # normalised [0, 1] -> px, (2,)
        predicted = (
            output.keypoints().detach().to("cpu", torch.float64).permute(0, 3, 4, 1, 2) * size
        )  # (B, S_h, S_w, N, 2)
        centres_px = (cell_centres(s_h, s_w, dtype=torch.float64) / KEYPOINT_SCALE).permute(1, 2, 0)[
            :, :, None, :
        ] * size
        confidences = output.confidences().detach().to("cpu", torch.float64).permute(0, 2, 3, 1)  # (B, S_h, S_w, N)
        seg_class = output.seg_logits.detach().argmax(dim=1).cpu()  # (B, S_h, S_w)
        for i, target in enumerate(targets):
            truth = (
                torch.from_numpy(np.asarray(target.kp2d, dtype=np.float64)) / KEYPOINT_SCALE * size
            )  # (S_h, S_w, N, 2)
            cls = torch.from_numpy(np.asarray(target.cls))
            for k in cls.unique().tolist():
                if k == 0 or k not in self._errors:
                    continue
                cells = cls == k
                self._errors[k].append((predicted[i][cells] - truth[cells]).norm(dim=-1).numpy().ravel())
                self._centre_errors[k].append(
                    (centres_px.expand_as(truth)[cells] - truth[cells]).norm(dim=-1).numpy().ravel()
                )
                self._confidences[k].append(confidences[i][cells].numpy().ravel())
                self._seg_hits[k].append((seg_class[i][cells] == k).numpy())

    def rows(self) -> list[dict[str, float | int | str]]:
        """One row per object (objects without a foreground cell are left out), then ``"average"``
        (the mean over objects, ``cells`` summed)."""
        rows = []
        for k, model in enumerate(self.objects, start=1):
            if not self._errors[k]:
                continue
            errors = np.concatenate(self._errors[k])
            confidences = np.concatenate(self._confidences[k])
            row: dict[str, float | int | str] = {
                "object": model.name,
                "cells": int(sum(len(h) for h in self._seg_hits[k])),
                "seg acc": float(np.concatenate(self._seg_hits[k]).mean()),
                "kp err px": float(errors.mean()),
                "kp err px median": float(np.median(errors)),
                "cell-centre err px": float(np.concatenate(self._centre_errors[k]).mean()),
            }
            for close in _CLOSE_PX:
                row[f"<={close:g}px"] = float((errors <= close).mean())
            row["conf mean"] = float(confidences.mean())
            row[f"conf>{self.conf_threshold:g}"] = float((confidences > self.conf_threshold).mean())
            rows.append(row)
        if rows:
            average: dict[str, float | int | str] = {"object": "average"}
            for key in list(rows[0])[1:]:
                values = [row[key] for row in rows]
                average[key] = int(sum(values)) if key == "cells" else float(np.mean(values))
            rows.append(average)
        return rows


def write_keypoint_table(rows: Sequence[dict[str, float | int | str]], out_dir: str | Path) -> None:
    """Write ``rows`` of :meth:`KeypointDiagnostics.rows` as ``keypoints.csv`` and ``keypoints.md``."""
    if not rows:
        raise ValueError("rows: no object had a foreground cell in the test images")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    header = list(rows[0])
    atomic_write_csv(out / "keypoints.csv", rows)
    table = markdown_table(header, [[table_number(v) for v in row.values()] for row in rows])
    atomic_write_bytes(out / "keypoints.md", table.encode("utf-8"))

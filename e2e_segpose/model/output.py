"""``SegPoseOutput``: what the two-stream network returns for a batch of images."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

__all__ = ["SegPoseOutput", "cell_centres", "KEYPOINT_SCALE"]

KEYPOINT_SCALE = 10.0
"""Regression coordinates span [0, KEYPOINT_SCALE] over the input width and height (the paper's [0, 10])."""


def cell_centres(grid_h: int, grid_w: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Cell centres in regression units, ``(2, S_h, S_w)``: x then y.

    Cell ``(i, j)`` has centre ``((j + 0.5) / S_w * 10, (i + 0.5) / S_h * 10)``.
    """
    xs = (torch.arange(grid_w, device=device, dtype=dtype) + 0.5) / grid_w * KEYPOINT_SCALE
    ys = (torch.arange(grid_h, device=device, dtype=dtype) + 0.5) / grid_h * KEYPOINT_SCALE
    return torch.stack([xs[None, :].expand(grid_h, grid_w), ys[:, None].expand(grid_h, grid_w)])


@dataclass
class SegPoseOutput:
    """Raw network outputs on an ``S_h x S_w`` grid (stride 8).

    Attributes:
        seg_logits: ``(B, K+1, S_h, S_w)`` class logits, class 0 = background.
        kp_offsets: ``(B, N, 2, S_h, S_w)`` keypoint offsets (x, y) from the cell centre, in
            regression units (the input width and height each span 10 units).
        conf_logits: ``(B, N, S_h, S_w)`` keypoint confidence logits (sigmoid gives s in [0, 1]).
        pnp_logits: ``(B, N, 2, S_h, S_w)`` the weight head's log-weights per keypoint and axis
            (x, y), or ``None`` (a network without the head).
        pnp_scale_logits: ``(B, S_h, S_w)`` the weight head's log-scale, or ``None``.
    """

    seg_logits: torch.Tensor
    kp_offsets: torch.Tensor
    conf_logits: torch.Tensor
    pnp_logits: torch.Tensor | None = None
    pnp_scale_logits: torch.Tensor | None = None

    def map_tensors(self, function) -> "SegPoseOutput":
        """The output with ``function`` applied to each of its tensors (``None`` stays ``None``)."""
        return SegPoseOutput(
            *(
                None if t is None else function(t)
                for t in (self.seg_logits, self.kp_offsets, self.conf_logits, self.pnp_logits, self.pnp_scale_logits)
            )
        )

    @property
    def grid_size(self) -> tuple[int, int]:
        """``(S_h, S_w)``."""
        return int(self.seg_logits.shape[-2]), int(self.seg_logits.shape[-1])

    def images(self, indices: Sequence[int]) -> "SegPoseOutput":
        """The outputs of the images ``indices`` of the batch, in that order."""
        rows = torch.as_tensor(list(indices), dtype=torch.long, device=self.seg_logits.device)
        return self.map_tensors(lambda t: t.index_select(0, rows))

    def float(self) -> "SegPoseOutput":
        """The same outputs as float32 tensors (e.g. after a bfloat16 autocast forward pass)."""
        return self.map_tensors(lambda t: t.float())

    def seg_probs(self) -> torch.Tensor:
        """Softmax class probabilities ``(B, K+1, S_h, S_w)``."""
        return self.seg_logits.softmax(dim=1)

    def confidences(self) -> torch.Tensor:
        """Keypoint confidences ``(B, N, S_h, S_w)`` in [0, 1]."""
        return self.conf_logits.sigmoid()

    def keypoints(self) -> torch.Tensor:
        """Absolute keypoint predictions ``(B, N, 2, S_h, S_w)``, normalised to [0, 1] of input W and H."""
        s_h, s_w = self.grid_size
        centres = cell_centres(s_h, s_w, device=self.kp_offsets.device, dtype=self.kp_offsets.dtype)
        return (self.kp_offsets + centres) / KEYPOINT_SCALE

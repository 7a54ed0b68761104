"""Argument checks of the fusion's entry points; each ``ValueError`` names the argument.

Arrays are checked once where they enter (:func:`e2e_segpose.estimate.estimate_all`, or a stage
called on its own) and leave as torch tensors: the fusion computes in torch, and NumPy appears
only at the OpenCV boundary (:func:`as_numpy`, used by :mod:`e2e_segpose.fusion.ransac`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from e2e_segpose.geometry import check_camera_matrix
from e2e_segpose.model.output import SegPoseOutput

__all__ = [
    "check_output",
    "pixel_scale",
    "check_ground_truth",
    "check_obj_ids",
    "as_numpy",
    "as_tensor",
    "batch_cameras",
]


def check_output(output: SegPoseOutput) -> tuple[int, int, int]:
    """Check the shapes of a :class:`SegPoseOutput`; returns ``(B, K+1, N)``."""
    if not isinstance(output, SegPoseOutput):
        raise ValueError(f"output must be a SegPoseOutput, got {type(output).__name__}")
    seg, off, conf = output.seg_logits, output.kp_offsets, output.conf_logits
    if seg.ndim != 4 or seg.shape[1] < 2:
        raise ValueError(f"output.seg_logits must have shape (B, K+1, S_h, S_w) with K >= 1, got {tuple(seg.shape)}")
    b, c, s_h, s_w = seg.shape
    if off.ndim != 5 or off.shape[0] != b or off.shape[2] != 2 or off.shape[3:] != (s_h, s_w):
        raise ValueError(f"output.kp_offsets must have shape ({b}, N, 2, {s_h}, {s_w}), got {tuple(off.shape)}")
    n = off.shape[1]
    if tuple(conf.shape) != (b, n, s_h, s_w):
        raise ValueError(f"output.conf_logits must have shape {(b, n, s_h, s_w)}, got {tuple(conf.shape)}")
    if (output.pnp_logits is None) != (output.pnp_scale_logits is None):
        raise ValueError("output.pnp_logits and output.pnp_scale_logits come together (the weight head) or not at all")
    if output.pnp_logits is not None:
        if tuple(output.pnp_logits.shape) != (b, n, 2, s_h, s_w):
            raise ValueError(
                f"output.pnp_logits must have shape {(b, n, 2, s_h, s_w)}, got {tuple(output.pnp_logits.shape)}"
            )
        if tuple(output.pnp_scale_logits.shape) != (b, s_h, s_w):
            raise ValueError(
                f"output.pnp_scale_logits must have shape {(b, s_h, s_w)}, got {tuple(output.pnp_scale_logits.shape)}"
            )
    return b, c, n


def pixel_scale(
    image_size: tuple[float, float], like: torch.Tensor, grid_size: tuple[int, int] | None = None
) -> torch.Tensor:
    """``(2,)`` tensor ``(W, H)`` on ``like``'s device and dtype, after checking ``image_size``.

    With the network's ``grid_size = (S_h, S_w)``, an image that is portrait where the grid is
    landscape (or the reverse) is refused: ``image_size`` was most likely given as ``(H, W)``.
    A square image or grid cannot tell, and passes.

    Built by two fills on the device rather than copied from the host, so that it does not wait
    for the device's queued work.
    """
    if len(image_size) != 2 or not all(math.isfinite(v) and v > 0 for v in map(float, image_size)):
        raise ValueError(f"image_size must be (W, H) with positive sizes, got {image_size!r}")
    if grid_size is not None:
        (width, height), (s_h, s_w) = map(float, image_size), grid_size
        if (width - height) * (s_w - s_h) < 0:
            raise ValueError(
                f"image_size (W, H) = {tuple(image_size)} is {'portrait' if height > width else 'landscape'} "
                f"but the network's grid of {s_h} x {s_w} cells (rows x columns) is not: pass (W, H), not (H, W)"
            )
    return torch.stack([like.new_full((), float(image_size[0])), like.new_full((), float(image_size[1]))])


def check_ground_truth(ground_truth: Sequence[object] | None, batch: int) -> None:
    """The ground truth of the oracle strategies: one entry per image of the batch."""
    if ground_truth is None:
        raise ValueError("ground_truth: the oracle strategies (oracle, wpnp-oracle) need every image's ground truth")
    if len(ground_truth) != batch:
        raise ValueError(f"ground_truth must have one entry per image ({batch}), got {len(ground_truth)}")


def check_obj_ids(obj_ids: Sequence[int] | None, num_objects: int) -> list[int]:
    """The object id of each class, ``1..K`` by default."""
    if obj_ids is None:
        return list(range(1, num_objects + 1))
    ids = [int(i) for i in obj_ids]
    if len(ids) != num_objects:
        raise ValueError(f"obj_ids must have one id per object class ({num_objects}), got {len(ids)}")
    return ids


def as_numpy(value: np.ndarray | torch.Tensor, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """Finite float64 array of the given shape."""
    array = value.detach().cpu().double().numpy() if isinstance(value, torch.Tensor) else np.asarray(value, np.float64)
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite")
    return array


def as_tensor(
    value: np.ndarray | torch.Tensor, name: str, shape: tuple[int, ...], device: torch.device | str
) -> torch.Tensor:
    """Finite float tensor of the given shape on ``device`` (float64 unless already a float tensor)."""
    if not (isinstance(value, torch.Tensor) and value.is_floating_point()):
        value = torch.as_tensor(np.asarray(value, dtype=np.float64))
    if tuple(value.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(value.shape)}")
    if not torch.isfinite(value).all():
        raise ValueError(f"{name} must be finite")
    return value.to(device)


def batch_cameras(camera_K: np.ndarray | torch.Tensor, batch: int) -> torch.Tensor:
    """``(B, 3, 3)`` float64 CPU pinhole intrinsics from ``(3, 3)`` or ``(B, 3, 3)``
    (:func:`e2e_segpose.geometry.check_camera_matrix`)."""
    shape = tuple(camera_K.shape) if hasattr(camera_K, "shape") else np.shape(camera_K)
    if shape == (3, 3):
        cameras = as_tensor(camera_K, "camera_K", (3, 3), "cpu").double().expand(batch, 3, 3)
    else:
        cameras = as_tensor(camera_K, "camera_K", (batch, 3, 3), "cpu").double()
    check_camera_matrix(cameras, "camera_K", batched=True)
    return cameras

"""Conversions between the data layer's NumPy images and the network's tensors."""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["image_to_tensor"]


def image_to_tensor(image: np.ndarray) -> torch.Tensor:
    """``(H, W, 3)`` uint8 RGB -> ``(3, H, W)`` float32 in [0, 1] (no mean/std normalisation, as the authors)."""
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        got = f"{getattr(image, 'shape', None)} {getattr(image, 'dtype', type(image).__name__)}"
        raise ValueError(f"image must be a (H, W, 3) uint8 RGB array, got {got}")
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).float().div_(255.0)

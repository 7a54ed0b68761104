"""Resizing a sample to the network input size, keeping ``K`` and masks consistent."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from e2e_segpose.data.sample import Sample

__all__ = ["resize_intrinsics", "resize_sample"]


def resize_intrinsics(K: np.ndarray, scale_x: float, scale_y: float) -> np.ndarray:
    """Camera matrix ``(3, 3)`` after scaling the image by ``(scale_x, scale_y)``.

    With pixel centres at integer coordinates, a pixel ``u`` maps to ``(u + 0.5) * s - 0.5``,
    so ``f' = f * s`` and ``c' = (c + 0.5) * s - 0.5``.
    """
    A = np.array([[scale_x, 0.0, 0.5 * scale_x - 0.5], [0.0, scale_y, 0.5 * scale_y - 0.5], [0.0, 0.0, 1.0]])
    return A @ np.asarray(K, dtype=np.float64)


def resize_sample(sample: Sample, width: int, height: int) -> Sample:
    """The sample resized to ``width x height``: image bilinear, visible masks nearest, ``K`` updated."""
    w0, h0 = sample.size
    if (w0, h0) == (width, height):
        return sample
    image = cv2.resize(sample.image, (width, height), interpolation=cv2.INTER_LINEAR)
    instances = [
        replace(
            inst,
            mask_visib=cv2.resize(
                inst.mask_visib.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST
            ).astype(bool),
        )
        for inst in sample.instances
    ]
    K = resize_intrinsics(sample.K, width / w0, height / h0)
    return replace(sample, image=image, K=K, instances=instances)

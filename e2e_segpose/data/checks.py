"""Checks of the data layer's inputs: camera matrices, poses, samples and image sizes.

Each raises ``ValueError`` naming the argument or field it rejects.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from e2e_segpose.data.sample import Sample
from e2e_segpose.geometry import check_camera_matrix

__all__ = [
    "check_intrinsics",
    "check_pose",
    "check_sample",
    "check_image_size",
    "SizeCheckedSamples",
    "warn_unmodelled_ids",
]


def check_intrinsics(K: np.ndarray, name: str = "K") -> np.ndarray:
    """Return ``K`` as a float64 ``(3, 3)`` pinhole camera matrix, or raise ValueError naming ``name``
    (:func:`e2e_segpose.geometry.check_camera_matrix`)."""
    return check_camera_matrix(K, name)


def check_pose(R: np.ndarray, t: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Return ``R (3, 3)`` and ``t (3,)`` as float64, or raise ValueError naming ``name``."""
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    if R.shape != (3, 3) or t.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise ValueError(f"{name}: R must be finite (3, 3) and t finite (3,), got {R.shape} and {t.shape}")
    return R, t


def check_sample(sample: Sample, name: str = "sample") -> None:
    """Raise ValueError (naming the field) unless ``sample`` is well-formed for writing."""
    image = sample.image
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        got = f"{getattr(image, 'dtype', None)} {getattr(image, 'shape', None)}"
        raise ValueError(f"{name}.image must be uint8 (H, W, 3), got {got}")
    check_intrinsics(sample.K, f"{name}.K")
    hw = image.shape[:2]
    for k, inst in enumerate(sample.instances):
        where = f"{name}.instances[{k}]"
        check_pose(inst.R, inst.t, where)
        mask = np.asarray(inst.mask_visib)
        if mask.shape != hw:
            raise ValueError(f"{where}.mask_visib must have the image's shape {hw}, got {mask.shape}")
        if not 0.0 <= inst.visib_fract <= 1.0:
            raise ValueError(f"{where}.visib_fract must be in [0, 1], got {inst.visib_fract}")
        if int(inst.obj_id) != inst.obj_id or inst.obj_id < 1:
            raise ValueError(f"{where}.obj_id must be a positive integer, got {inst.obj_id}")


def check_image_size(sample: Sample, expected: tuple[int, int]) -> Sample:
    """Return ``sample`` if its image is ``expected = (W, H)``, else raise ``ValueError`` naming it."""
    if sample.size != tuple(expected):
        raise ValueError(
            f"image scene {sample.scene_id} / im {sample.im_id} is {sample.size[0]}x{sample.size[1]}, but the recipe "
            f"expects {expected[0]}x{expected[1]} ([data] image_width / image_height)"
        )
    return sample


class SizeCheckedSamples(Sequence[Sample]):
    """The first ``limit`` samples of ``samples`` (all if ``None``), each checked by :func:`check_image_size`."""

    def __init__(self, samples: Sequence[Sample], expected: tuple[int, int], limit: int | None = None):
        if limit is not None and limit < 0:
            raise ValueError(f"limit (--max-images) must be >= 0, got {limit}")
        self.samples = samples
        self.expected = expected
        self.length = len(samples) if limit is None else min(limit, len(samples))

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> Sample:  # type: ignore[override]
        if not -self.length <= index < self.length:
            raise IndexError(index)
        return check_image_size(self.samples[index % self.length], self.expected)


def warn_unmodelled_ids(counts: Mapping[int, int], known: Iterable[int], where: str) -> list[int]:
    """Warn once per annotated object id that is not among ``known``: its instances are left out.

    Args:
        counts: ``obj_id -> number of annotated instances`` (e.g. ``BopDataset.annotated_ids()``).
        known: the ids of the objects in use (the network's, the training's).
        where: what holds the annotations (a split folder), for the message.

    Returns:
        The unknown ids, sorted.
    """
    known = set(known)
    unknown = sorted(set(counts) - known)
    for obj_id in unknown:
        warnings.warn(
            f"{where}: {counts[obj_id]} instance(s) of obj_id {obj_id} have no model among the objects in use "
            f"{sorted(known)}; they are left out",
            UserWarning,
            stacklevel=2,
        )
    return unknown

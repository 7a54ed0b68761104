"""Grid targets for the two network streams and median-frequency class weights.

The network predicts on a stride-``s`` grid (``s = 8``): an ``H x W`` image gives an
``S_h x S_w = (H / s) x (W / s)`` grid, cell ``(i, j)`` covering pixels
``[i s, (i + 1) s) x [j s, (j + 1) s)``.

**Cell labelling rule (majority).** Only instances whose ``obj_id`` is in the ``objects`` list
the network is built for take part; the others (and every pixel outside the visible masks) are
background. Because ``Instance.mask_visib`` is occlusion-aware, an occluder labels the parts of
the objects it hides, as the paper asks, and an *unknown* occluder hides objects behind it but is
itself background. Per cell, let ``coverage`` be the fraction of the cell's ``s * s`` pixels that
belong to the union of the known instances' visible masks. The cell is background when
``coverage < min_coverage`` (default ``0.5``: the objects must cover at least half of the cell);
otherwise it is labelled with the known instance owning the most of its pixels (ties go to the
instance that comes first in ``sample.instances``). ``min_coverage = 1 / s**2`` gives the
"any visible pixel" reading instead.

**Keypoint targets.** A foreground cell carries the projections of its instance's ``N`` 3D
keypoints, in the paper's regression units: ``(x / W * 10, y / H * 10)`` with pixel centres at
integer coordinates, so the cell centre ``((j + 0.5) s, (i + 0.5) s)`` in pixels is
``((j + 0.5) / S_w * 10, (i + 0.5) / S_h * 10)`` as in :func:`e2e_segpose.model.output.cell_centres`.

**Class frequencies (median frequency balancing, Eigen & Fergus 2015; Badrinarayanan et al.,
SegNet 2017).** ``freq(c) = (pixels of class c) / (total pixels of the images in which c is
present)``, counted on full-resolution pixel label maps; ``weight(c) = median(freq) / freq(c)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from e2e_segpose.data.sample import Sample
from e2e_segpose.geometry import project, transform_points
from e2e_segpose.model.output import KEYPOINT_SCALE
from e2e_segpose.objects import ObjectModel
from e2e_segpose.symmetry import canonical_poses

__all__ = [
    "GridTargets",
    "make_grid_targets",
    "pixel_class_map",
    "class_pixel_frequencies",
    "median_frequency_weights",
    "DEFAULT_STRIDE",
    "DEFAULT_MIN_COVERAGE",
]

DEFAULT_STRIDE = 8
"""Output stride of the network (grid cell size in input pixels)."""

DEFAULT_MIN_COVERAGE = 0.5
"""Fraction of a cell's pixels the known visible objects must cover for the cell to be foreground."""


@dataclass
class GridTargets:
    """Per-cell training targets of one image.

    Attributes:
        cls: ``(S_h, S_w)`` int64 class labels; 0 = background, ``k`` = 1 + index of the object
            in the ``objects`` list the network is built for.
        instance: ``(S_h, S_w)`` int64 index into ``sample.instances`` of the cell's instance,
            -1 on background.
        kp2d: ``(S_h, S_w, N, 2)`` float32 projected keypoints (x, y) of the cell's instance in
            regression units (``[0, 10]`` over the input width and height); zeros on background.
    """

    cls: np.ndarray
    instance: np.ndarray
    kp2d: np.ndarray

    @property
    def grid_size(self) -> tuple[int, int]:
        """``(S_h, S_w)``."""
        return int(self.cls.shape[0]), int(self.cls.shape[1])

    @property
    def foreground(self) -> np.ndarray:
        """``(S_h, S_w)`` bool mask of the object cells (the mask M of the regression losses)."""
        return self.cls > 0


def _class_of_obj_id(objects: Sequence[ObjectModel]) -> dict[int, int]:
    """Map ``obj_id -> class`` (1 + index in ``objects``); ValueError on duplicate ids."""
    classes = {obj.obj_id: k + 1 for k, obj in enumerate(objects)}
    if len(classes) != len(objects):
        raise ValueError(f"objects must have distinct obj_id, got {[o.obj_id for o in objects]}")
    return classes


def _check_image(sample: Sample) -> tuple[int, int]:
    """Validate ``sample.image`` ``(H, W, 3)`` and return ``(H, W)``."""
    image = np.asarray(sample.image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"sample.image must have shape (H, W, 3), got {image.shape}")
    return int(image.shape[0]), int(image.shape[1])


def _known_masks(sample: Sample, classes: dict[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The visible masks of the instances whose object the network knows.

    Returns:
        ``masks (I, H, W)`` bool, ``index (I,)`` int64 positions in ``sample.instances`` and
        ``cls (I,)`` int64 class labels.
    """
    h, w = _check_image(sample)
    index, labels, masks = [], [], []
    for i, inst in enumerate(sample.instances):
        mask = np.asarray(inst.mask_visib)
        if mask.shape != (h, w):
            raise ValueError(f"sample.instances[{i}].mask_visib must have shape {(h, w)}, got {mask.shape}")
        if inst.obj_id in classes:
            index.append(i)
            labels.append(classes[inst.obj_id])
            masks.append(mask.astype(bool, copy=False))
    stacked = np.stack(masks) if masks else np.zeros((0, h, w), dtype=bool)
    return stacked, np.asarray(index, dtype=np.int64), np.asarray(labels, dtype=np.int64)


def _project_keypoints(
    sample: Sample, index: np.ndarray, models: Sequence[ObjectModel], canonical_symmetric: bool
) -> np.ndarray:
    """Project the keypoints of ``models[i]`` with the pose of ``sample.instances[index[i]]``: ``(I, N, 2)`` pixels.

    With ``canonical_symmetric``, an object with a ``symmetry`` is posed canonically
    (:func:`e2e_segpose.symmetry.canonical_symmetric_pose`) first.

    Raises:
        ValueError: a keypoint lies at or behind the camera plane (depth <= 0).
    """
    insts = [sample.instances[i] for i in index]
    R = np.stack([np.asarray(inst.R, dtype=np.float64).reshape(3, 3) for inst in insts])  # (I, 3, 3)
    t = np.stack([np.asarray(inst.t, dtype=np.float64).reshape(3) for inst in insts])  # (I, 3)
    if canonical_symmetric:
        R, t = canonical_poses(R, t, [model.symmetry for model in models])
    keypoints = np.stack([model.keypoints for model in models])  # (I, N, 3)
    cam = transform_points(R, t, keypoints)
    behind = (cam[..., 2] <= 0).any(axis=1)
    if behind.any():
        first = index[behind.argmax()]
        raise ValueError(f"sample.instances[{first}] has keypoints at or behind the camera (depth <= 0)")
    return project(cam, np.asarray(sample.K, dtype=np.float64))


def _cell_owners(masks: np.ndarray, stride: int, min_coverage: float) -> tuple[np.ndarray, np.ndarray]:
    """The majority rule on visible masks ``(I, H, W)``.

    Returns:
        ``foreground (S_h, S_w)`` bool (union coverage >= ``min_coverage``) and ``winner (S_h, S_w)``
        int64, the position in ``masks`` of the instance owning most of each cell's pixels.
    """
    num, h, w = masks.shape
    s_h, s_w = h // stride, w // stride
    counts = masks.reshape(num, s_h, stride, s_w, stride).sum(axis=(2, 4))  # (I, S_h, S_w)
    covered = masks.any(axis=0).reshape(s_h, stride, s_w, stride).sum(axis=(1, 3))  # (S_h, S_w)
    winner = counts.argmax(axis=0) if num else np.zeros((s_h, s_w), dtype=np.int64)
    return covered >= min_coverage * stride * stride, winner


def make_grid_targets(
    sample: Sample,
    objects: Sequence[ObjectModel],
    stride: int = DEFAULT_STRIDE,
    min_coverage: float = DEFAULT_MIN_COVERAGE,
    canonical_symmetric: bool = False,
) -> GridTargets:
    """Per-cell class, instance and keypoint targets of ``sample`` (rule in the module docstring).

    Args:
        sample: image ``(H, W, 3)`` with ``H`` and ``W`` multiples of ``stride``, camera ``K (3, 3)``
            and instances with ``mask_visib (H, W)``.
        objects: the objects the network is built for, in class order; all must have the same
            number ``N`` of keypoints.
        stride: grid cell size in pixels.
        min_coverage: in ``(0, 1]``; cells whose visible known-object coverage is below it are
            background.
        canonical_symmetric: project the keypoints of objects with a ``symmetry`` from their
            canonical pose (:func:`e2e_segpose.symmetry.canonical_symmetric_pose`), so that they follow from
            the image; off, the annotated pose (the paper).

    Returns:
        :class:`GridTargets` on the ``(H / stride, W / stride)`` grid.

    Raises:
        ValueError: bad image size or mask shape, ``stride`` / ``min_coverage`` out of range,
            empty ``objects``, duplicate ``obj_id`` or differing keypoint counts in ``objects``,
            bad ``sample.K``,
            or a labelled instance with keypoints behind the camera.
    """
    if len(objects) == 0:
        raise ValueError("objects must not be empty")
    if int(stride) != stride or stride < 1:
        raise ValueError(f"stride must be a positive integer, got {stride}")
    if not 0.0 < min_coverage <= 1.0:
        raise ValueError(f"min_coverage must be in (0, 1], got {min_coverage}")
    num_kps = [o.num_keypoints for o in objects]
    if len(set(num_kps)) > 1:
        raise ValueError(f"objects must all have the same number of keypoints, got {num_kps}")
    if np.shape(sample.K) != (3, 3):
        raise ValueError(f"sample.K must have shape (3, 3), got {np.shape(sample.K)}")
    stride = int(stride)
    h, w = _check_image(sample)
    if h % stride or w % stride:
        raise ValueError(f"sample.image size {w}x{h} is not a multiple of the stride {stride}")
    classes = _class_of_obj_id(objects)
    masks, index, labels = _known_masks(sample, classes)
    foreground, winner = _cell_owners(masks, stride, min_coverage)
    n = num_kps[0]

    used = np.unique(winner[foreground])  # instances that label at least one cell
    pixels = np.zeros((len(masks), n, 2))
    if len(used):
        models = [objects[labels[u] - 1] for u in used]
        pixels[used] = _project_keypoints(sample, index[used], models, canonical_symmetric)
    units = pixels / np.array([w, h], dtype=np.float64) * KEYPOINT_SCALE

    # one extra leading row for background so a single gather fills the whole grid
    table_kp = np.concatenate([np.zeros((1, n, 2)), units]).astype(np.float32)
    table_cls = np.concatenate([[0], labels]).astype(np.int64)
    table_inst = np.concatenate([[-1], index]).astype(np.int64)
    slot = np.where(foreground, winner + 1, 0)
    return GridTargets(cls=table_cls[slot], instance=table_inst[slot], kp2d=table_kp[slot])


def pixel_class_map(sample: Sample, objects: Sequence[ObjectModel]) -> np.ndarray:
    """Full-resolution class labels ``(H, W)`` int64 from the known instances' visible masks.

    0 = background; a pixel covered by several visible masks (which should not happen) takes the
    first such instance in ``sample.instances``.
    """
    masks, _, labels = _known_masks(sample, _class_of_obj_id(objects))
    if len(masks) == 0:
        return np.zeros(masks.shape[1:], dtype=np.int64)
    return np.where(masks.any(axis=0), labels[masks.argmax(axis=0)], 0)


def class_pixel_frequencies(samples: Iterable[Sample], objects: Sequence[ObjectModel]) -> np.ndarray:
    """Pixel-wise class frequencies ``(K+1,)`` float64 over a data set (one pass over ``samples``).

    ``freq(c) = sum of class-c pixels / sum of the pixel counts of the images containing c``;
    0 for a class that never occurs.
    """
    num_classes = len(objects) + 1
    class_pixels = np.zeros(num_classes, dtype=np.int64)
    present_pixels = np.zeros(num_classes, dtype=np.int64)
    for sample in samples:
        counts = np.bincount(pixel_class_map(sample, objects).ravel(), minlength=num_classes)
        class_pixels += counts
        present_pixels += np.where(counts > 0, counts.sum(), 0)
    return np.divide(class_pixels, present_pixels, out=np.zeros(num_classes), where=present_pixels > 0)


def median_frequency_weights(freqs: np.ndarray) -> np.ndarray:
    """Median-frequency balancing weights ``(K+1,)``: ``median(freqs) / freqs``.

    The median is taken over the classes that occur (``freq > 0``). A class that never occurs
    gets weight 1 (neutral: it is learned with the ordinary cross-entropy weight if it shows up in
    data the statistics did not see).

    Raises:
        ValueError: ``freqs`` is not 1-D, has negative or non-finite entries, or is all zero.
    """
    freqs = np.asarray(freqs, dtype=np.float64)
    if freqs.ndim != 1 or len(freqs) == 0:
        raise ValueError(f"freqs must have shape (K+1,), got {freqs.shape}")
    if not np.isfinite(freqs).all() or (freqs < 0).any():
        raise ValueError("freqs must be finite and non-negative")
    seen = freqs > 0
    if not seen.any():
        raise ValueError("freqs must have at least one positive entry")
    median = np.median(freqs[seen])
    return np.divide(median, freqs, out=np.ones_like(freqs), where=seen)

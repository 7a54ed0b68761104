"""Training-time augmentation of a :class:`~e2e_segpose.data.sample.Sample`.

The paper's set: random luminance, Gaussian noise, translation, scaling and random erasing
(Zhong et al., "Random Erasing Data Augmentation", 2017). Every operation takes an explicit
``np.random.Generator``, returns a new ``Sample`` and leaves its input untouched, so the same
seed always gives the same result.

Geometric consistency. Translation and scaling are one similarity about the image centre,
``A = T(c + d) S(s) T(-c)`` with ``c = ((W - 1) / 2, (H - 1) / 2)`` (pixel centres at integer
coordinates, the convention of ``K`` and of OpenCV's warps). The image is warped with
``cv2.warpAffine`` (bilinear, black outside), the visible masks with nearest neighbour, the
camera becomes ``K' = A @ K`` and the poses do not change, so the keypoints projected with ``K'``
land where the old projections moved to and stay on the warped masks.

Random erasing occludes: the erased rectangle is removed from every ``mask_visib`` and the
instance's ``visib_fract`` is scaled by the fraction of its visible pixels that survive. The
affine warp likewise scales ``visib_fract`` by ``(visible pixels after) / (s**2 * visible pixels
before)``, so parts pushed out of the frame count as invisible (as BOP's ``visib_fract`` does).

Operations (each a random draw plus a deterministic function that tests can call directly;
defaults in ``DEFAULT_AUGMENTATION``):

- ``affine``: :func:`random_affine` / :func:`warp_similarity`; ``max_translation`` (fraction of
  W and H), ``scale_range``.
- ``erasing``: :func:`random_erasing` / :func:`erase_rectangle`; ``area_range`` (fraction of
  the image), ``aspect_range`` (height / width).
- ``luminance``: :func:`random_luminance` / :func:`scale_luminance`; ``max_factor`` (brightness
  factor in ``[1 / m, m]``).
- ``noise``: :func:`gaussian_noise` / :func:`add_noise`; ``max_sigma`` (grey levels, 0..255).

:class:`Augmenter` applies them in that order, each with probability ``p``.
"""

from __future__ import annotations

import copy
from dataclasses import replace
from typing import Any, Mapping, Sequence

import cv2
import numpy as np

from e2e_segpose.data.sample import Instance, Sample

__all__ = [
    "similarity_matrix",
    "warp_similarity",
    "random_affine",
    "erase_rectangle",
    "random_erasing",
    "scale_luminance",
    "random_luminance",
    "add_noise",
    "gaussian_noise",
    "Augmenter",
    "augment",
    "DEFAULT_AUGMENTATION",
]

DEFAULT_AUGMENTATION: dict[str, dict[str, Any]] = {
    "affine": {"p": 0.5, "max_translation": 0.1, "scale_range": (0.8, 1.25)},
    "erasing": {"p": 0.5, "area_range": (0.02, 0.4), "aspect_range": (0.3, 1 / 0.3)},
    "luminance": {"p": 0.5, "max_factor": 1.5},
    "noise": {"p": 0.5, "max_sigma": 8.0},
}
"""Per-operation probability ``p`` and parameters; a recipe overrides any subset of them."""

_ERASING_ATTEMPTS = 100
"""Draws of a rectangle before random erasing gives up (Zhong et al. retry until one fits)."""


def _check_sample(sample: Sample) -> tuple[int, int]:
    """Validate image ``(H, W, 3)`` uint8, ``K (3, 3)`` and masks ``(H, W)``; return ``(H, W)``."""
    image = sample.image
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        got = (getattr(image, "shape", None), getattr(image, "dtype", type(image).__name__))
        raise ValueError(f"sample.image must be a (H, W, 3) uint8 array, got {got}")
    if np.shape(sample.K) != (3, 3):
        raise ValueError(f"sample.K must have shape (3, 3), got {np.shape(sample.K)}")
    h, w = image.shape[:2]
    for i, inst in enumerate(sample.instances):
        shape = np.shape(inst.mask_visib)
        if shape != (h, w):
            raise ValueError(f"sample.instances[{i}].mask_visib must have shape {(h, w)}, got {shape}")
    return h, w


def _check_rng(rng: np.random.Generator) -> None:
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")


def _check_range(name: str, value: Sequence[float], low: float, high: float) -> tuple[float, float]:
    """A ``(lo, hi)`` pair with ``low <= lo <= hi <= high``."""
    if len(value) != 2 or not (low <= value[0] <= value[1] <= high):
        raise ValueError(f"{name} must be a pair (lo, hi) with {low} <= lo <= hi <= {high}, got {value}")
    return float(value[0]), float(value[1])


def _with_masks(
    sample: Sample,
    image: np.ndarray,
    masks: Sequence[np.ndarray],
    area_scale: float = 1.0,
    K: np.ndarray | None = None,
) -> Sample:
    """A copy of ``sample`` with a new image, new visible masks and, optionally, a new ``K``.

    ``visib_fract`` is scaled by ``new visible pixels / (area_scale * old visible pixels)``
    (clipped to [0, 1]); it is kept as is for an instance that had no visible pixel.
    """
    instances: list[Instance] = []
    for inst, mask in zip(sample.instances, masks):
        old = int(np.count_nonzero(inst.mask_visib))
        fract = inst.visib_fract if old == 0 else inst.visib_fract * np.count_nonzero(mask) / (area_scale * old)
        instances.append(
            replace(
                inst,
                R=np.array(inst.R, dtype=np.float64),
                t=np.array(inst.t, dtype=np.float64),
                mask_visib=mask,
                visib_fract=float(np.clip(fract, 0.0, 1.0)),
            )
        )
    new_K = np.array(sample.K, dtype=np.float64) if K is None else K
    return replace(sample, image=image, K=new_K, instances=instances)


def _with_image(sample: Sample, image: np.ndarray) -> Sample:
    """A copy of ``sample`` with a new image (instances deep-copied, so the input stays untouched)."""
    K = np.array(sample.K, dtype=np.float64)
    return replace(sample, image=image, K=K, instances=copy.deepcopy(sample.instances))


def similarity_matrix(size: tuple[int, int], scale: float, shift: tuple[float, float]) -> np.ndarray:
    """The ``(3, 3)`` pixel affine that scales by ``scale`` about the image centre, then shifts.

    Args:
        size: image ``(W, H)``; the centre is ``((W - 1) / 2, (H - 1) / 2)``.
        scale: isotropic scale factor (> 0).
        shift: translation ``(dx, dy)`` in pixels.
    """
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"scale must be positive, got {scale}")
    cx, cy = (size[0] - 1) / 2.0, (size[1] - 1) / 2.0
    return np.array(
        [[scale, 0.0, cx - scale * cx + shift[0]], [0.0, scale, cy - scale * cy + shift[1]], [0.0, 0.0, 1.0]]
    )


def _warp(image: np.ndarray, A: np.ndarray, interpolation: int) -> np.ndarray:
    """``out(A @ p) = image(p)`` for the ``(3, 3)`` affine ``A``; same size, zeros outside."""
    h, w = image.shape[:2]
    return cv2.warpAffine(image, A[:2], (w, h), flags=interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def warp_similarity(sample: Sample, scale: float, shift: tuple[float, float]) -> Sample:
    """Scale ``sample`` about the image centre and shift it by ``shift = (dx, dy)`` pixels.

    A pixel at ``(x, y)`` moves to ``A @ (x, y, 1)`` with ``A = similarity_matrix(...)``; the
    output keeps the input size, the camera becomes ``A @ K`` and the poses are unchanged.
    """
    h, w = _check_sample(sample)
    A = similarity_matrix((w, h), scale, shift)
    image = _warp(sample.image, A, cv2.INTER_LINEAR)
    masks = [_warp(np.asarray(inst.mask_visib, dtype=np.uint8), A, cv2.INTER_NEAREST) > 0 for inst in sample.instances]
    return _with_masks(sample, image, masks, area_scale=scale * scale, K=A @ np.asarray(sample.K, dtype=np.float64))


def random_affine(
    sample: Sample,
    rng: np.random.Generator,
    max_translation: float = 0.1,
    scale_range: Sequence[float] = (0.8, 1.25),
) -> Sample:
    """Random translation and scaling (:func:`warp_similarity`).

    The shift is uniform in ``[-max_translation, max_translation]`` times ``(W, H)``; the scale is
    log-uniform in ``scale_range``.
    """
    _check_rng(rng)
    if not 0.0 <= max_translation <= 1.0:
        raise ValueError(f"max_translation must be in [0, 1], got {max_translation}")
    lo, hi = _check_range("scale_range", scale_range, 1e-3, 1e3)
    h, w = _check_sample(sample)
    scale = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    dx, dy = rng.uniform(-max_translation, max_translation, 2) * np.array([w, h])
    return warp_similarity(sample, scale, (float(dx), float(dy)))


def erase_rectangle(sample: Sample, x0: int, y0: int, fill: np.ndarray) -> Sample:
    """Replace the rectangle at column ``x0``, row ``y0`` by ``fill`` ``(h, w, 3)`` uint8.

    The rectangle occludes: it is removed from every ``mask_visib`` and ``visib_fract`` shrinks
    in proportion to the visible pixels lost.
    """
    h, w = _check_sample(sample)
    fill = np.asarray(fill)
    if fill.ndim != 3 or fill.shape[2] != 3 or fill.dtype != np.uint8:
        raise ValueError(f"fill must be a (h, w, 3) uint8 array, got {fill.shape} {fill.dtype}")
    rh, rw = fill.shape[:2]
    if not (0 <= x0 and 0 <= y0 and x0 + rw <= w and y0 + rh <= h):
        raise ValueError(f"rectangle {rw}x{rh} at ({x0}, {y0}) does not fit in the {w}x{h} image")
    image = sample.image.copy()
    image[y0 : y0 + rh, x0 : x0 + rw] = fill
    erased = np.zeros((h, w), dtype=bool)
    erased[y0 : y0 + rh, x0 : x0 + rw] = True
    masks = [np.asarray(inst.mask_visib, dtype=bool) & ~erased for inst in sample.instances]
    return _with_masks(sample, image, masks)


def random_erasing(
    sample: Sample,
    rng: np.random.Generator,
    area_range: Sequence[float] = (0.02, 0.4),
    aspect_range: Sequence[float] = (0.3, 1 / 0.3),
) -> Sample:
    """Random erasing (Zhong et al. 2017): one rectangle of random area and aspect, random pixels.

    As in the paper (defaults are its ``s_l, s_h = 0.02, 0.4`` and ``r_1 = 0.3``): the area is
    uniform in ``area_range`` (fraction of the image), the aspect ratio ``h / w`` uniform in
    ``aspect_range``, the fill uniform random grey levels per pixel and channel; the position is
    uniform among those where the rectangle fits. A draw that does not fit is retried; after
    ``_ERASING_ATTEMPTS`` misses the sample is returned unchanged (as a copy).
    """
    _check_rng(rng)
    a_lo, a_hi = _check_range("area_range", area_range, 0.0, 1.0)
    r_lo, r_hi = _check_range("aspect_range", aspect_range, 1e-3, 1e3)
    h, w = _check_sample(sample)
    for _ in range(_ERASING_ATTEMPTS):
        area = rng.uniform(a_lo, a_hi) * h * w
        aspect = rng.uniform(r_lo, r_hi)
        rh, rw = int(round(np.sqrt(area * aspect))), int(round(np.sqrt(area / aspect)))
        if 0 < rh <= h and 0 < rw <= w:
            x0, y0 = int(rng.integers(0, w - rw + 1)), int(rng.integers(0, h - rh + 1))
            fill = rng.integers(0, 256, (rh, rw, 3), dtype=np.uint8)
            return erase_rectangle(sample, x0, y0, fill)
    return _with_image(sample, sample.image.copy())


def scale_luminance(sample: Sample, factor: float) -> Sample:
    """Multiply the image by ``factor`` (rounded, clipped to 0..255).

    Scaling R, G and B alike scales the HSV value and keeps hue and saturation (the exposure
    augmentation of YOLO-style training).
    """
    _check_sample(sample)
    if not np.isfinite(factor) or factor < 0:
        raise ValueError(f"factor must be finite and non-negative, got {factor}")
    image = np.clip(np.rint(sample.image.astype(np.float32) * factor), 0, 255).astype(np.uint8)
    return _with_image(sample, image)


def random_luminance(sample: Sample, rng: np.random.Generator, max_factor: float = 1.5) -> Sample:
    """:func:`scale_luminance` by a factor log-uniform in ``[1 / max_factor, max_factor]``."""
    _check_rng(rng)
    if not np.isfinite(max_factor) or max_factor < 1:
        raise ValueError(f"max_factor must be >= 1, got {max_factor}")
    log_m = np.log(max_factor)
    return scale_luminance(sample, float(np.exp(rng.uniform(-log_m, log_m))))


def add_noise(sample: Sample, noise: np.ndarray) -> Sample:
    """Add ``noise`` ``(H, W, 3)`` (grey levels) to the image, rounded and clipped to 0..255."""
    h, w = _check_sample(sample)
    noise = np.asarray(noise)
    if noise.shape != (h, w, 3):
        raise ValueError(f"noise must have shape {(h, w, 3)}, got {noise.shape}")
    total = sample.image.astype(np.float32)
    total += noise
    return _with_image(sample, np.clip(np.rint(total, out=total), 0, 255, out=total).astype(np.uint8))


def gaussian_noise(sample: Sample, rng: np.random.Generator, max_sigma: float = 8.0) -> Sample:
    """Add i.i.d. Gaussian noise whose standard deviation is uniform in ``[0, max_sigma]`` grey levels."""
    _check_rng(rng)
    if not np.isfinite(max_sigma) or max_sigma < 0:
        raise ValueError(f"max_sigma must be finite and non-negative, got {max_sigma}")
    h, w = _check_sample(sample)
    sigma = rng.uniform(0.0, max_sigma)
    noise = rng.standard_normal((h, w, 3), dtype=np.float32)
    noise *= np.float32(sigma)
    return add_noise(sample, noise)


_OPERATIONS = {
    "affine": random_affine,
    "erasing": random_erasing,
    "luminance": random_luminance,
    "noise": gaussian_noise,
}


class Augmenter:
    """Apply affine, erasing, luminance and noise in that order, each with its probability.

    Args:
        config: ``{operation: {"p": probability, **parameters}}``; operations and keys left out
            keep their ``DEFAULT_AUGMENTATION`` values (set ``"p": 0`` to disable one). Sequences
            may be lists (as TOML recipes give them).

    Raises:
        ValueError: an unknown operation or parameter, or ``p`` outside [0, 1].
    """

    def __init__(self, config: Mapping[str, Mapping[str, Any]] | None = None) -> None:
        config = dict(config or {})
        unknown = set(config) - set(_OPERATIONS)
        if unknown:
            raise ValueError(f"unknown augmentation(s) {sorted(unknown)}; known: {sorted(_OPERATIONS)}")
        self.config: dict[str, dict[str, Any]] = {}
        for name, defaults in DEFAULT_AUGMENTATION.items():
            params = dict(config.get(name, {}))
            bad = set(params) - set(defaults)
            if bad:
                raise ValueError(
                    f"unknown parameter(s) {sorted(bad)} for augmentation {name!r}; known: {sorted(defaults)}"
                )
            merged = {**defaults, **params}
            if not 0.0 <= float(merged["p"]) <= 1.0:
                raise ValueError(f"augmentation {name!r}: p must be in [0, 1], got {merged['p']}")
            self.config[name] = merged

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        """A new, augmented sample; one uniform draw per operation decides whether it runs."""
        _check_rng(rng)
        _check_sample(sample)
        out = _with_image(sample, sample.image.copy())
        for name, params in self.config.items():
            if rng.uniform() < params["p"]:
                kwargs = {k: v for k, v in params.items() if k != "p"}
                out = _OPERATIONS[name](out, rng, **kwargs)
        return out

    def __repr__(self) -> str:
        return f"Augmenter({self.config!r})"


def augment(sample: Sample, rng: np.random.Generator, **params: Mapping[str, Any]) -> Sample:
    """One-shot :class:`Augmenter`: ``augment(sample, rng, affine={"p": 1.0}, noise={"p": 0.0})``."""
    return Augmenter(params)(sample, rng)

"""Backgrounds for synthetic images: procedural (default) or random crops of an image folder.

A background source is a callable ``source(rng, width, height) -> (height, width, 3) uint8``
RGB; given the same generator state it returns the same image, which keeps the synthetic
generator deterministic per image.

- :class:`ProceduralBackgrounds`: a smooth random colour gradient, value-noise texture at a
  random scale and a random number of random shapes (filled and outlined ellipses,
  rectangles, polygons, lines), so the network sees clutter, edges and texture, not flat
  colour. About a millisecond at 640 x 480.
- :class:`ImageBackgrounds`: any folder of images (e.g. PASCAL VOC ``JPEGImages``, as the
  paper): a random image, randomly scaled (it always covers the output), cropped and
  mirrored.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from e2e_segpose.data.image_io import IMAGE_EXTENSIONS, read_image

__all__ = ["BackgroundSource", "ProceduralBackgrounds", "ImageBackgrounds", "background_source"]

BACKGROUND_EXTENSIONS = IMAGE_EXTENSIONS + (".bmp", ".webp")


class BackgroundSource(Protocol):
    def __call__(self, rng: np.random.Generator, width: int, height: int) -> np.ndarray: ...


def _check_size(width: int, height: int) -> None:
    if width < 1 or height < 1:
        raise ValueError(f"background size must be positive, got {width} x {height}")


class ProceduralBackgrounds:
    """Random gradients, noise textures and shapes.

    Args:
        max_shapes: the number of shapes is drawn in ``[max_shapes // 4, max_shapes]``.
    """

    def __init__(self, max_shapes: int = 24) -> None:
        if max_shapes < 0:
            raise ValueError(f"max_shapes must be >= 0, got {max_shapes}")
        self.max_shapes = int(max_shapes)

    def __call__(self, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        _check_size(width, height)
        image = self._texture(rng, width, height)
        for _ in range(int(rng.integers(self.max_shapes // 4, self.max_shapes + 1))):
            self._shape(rng, image)
        return image

    @staticmethod
    def _texture(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        """Gradient plus value noise, ``(H, W, 3)`` uint8.

        Both live on a coarse grid (cell size 4 to 64 px): a bilinear blend of four random corner
        colours plus Gaussian noise (grey or coloured), upsampled bicubically in one pass.
        """
        cell = int(rng.choice([4, 8, 16, 32, 64]))
        gw, gh = width // cell + 2, height // cell + 2
        corners = rng.uniform(0, 255, size=(2, 2, 3)).astype(np.float32)
        coarse = cv2.resize(corners, (gw, gh), interpolation=cv2.INTER_LINEAR)
        noise = rng.normal(0.0, rng.uniform(5.0, 40.0), size=(gh, gw, 3)).astype(np.float32)
        if rng.random() < 0.5:  # luminance-only texture
            noise[..., 1:] = noise[..., :1]
        coarse = np.clip(coarse + noise, 0, 255).astype(np.uint8)
        fine = cv2.resize(coarse, (gw * cell, gh * cell), interpolation=cv2.INTER_CUBIC)
        return np.ascontiguousarray(fine[:height, :width])

    @staticmethod
    def _shape(rng: np.random.Generator, image: np.ndarray) -> None:
        """Draw one random shape in place on ``image (H, W, 3)`` uint8."""
        h, w = image.shape[:2]
        colour = tuple(int(c) for c in rng.integers(0, 256, size=3))
        thickness = -1 if rng.random() < 0.6 else int(rng.integers(1, 6))
        size = max(2, int(min(w, h) * rng.uniform(0.03, 0.3)))
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        kind = int(rng.integers(0, 4))
        if kind == 0:
            axes = (size, max(1, int(size * rng.uniform(0.2, 1.0))))
            cv2.ellipse(image, (cx, cy), axes, float(rng.uniform(0, 180)), 0, 360, colour, thickness, cv2.LINE_AA)
        elif kind == 1:
            x2, y2 = cx + int(rng.integers(-size, size + 1)), cy + int(rng.integers(-size, size + 1))
            cv2.rectangle(image, (cx, cy), (x2, y2), colour, thickness, cv2.LINE_AA)
        elif kind == 2:
            pts = (np.array([cx, cy]) + rng.integers(-size, size + 1, size=(int(rng.integers(3, 7)), 2))).astype(
                np.int32
            )
            if thickness < 0:
                cv2.fillPoly(image, [pts], colour, cv2.LINE_AA)
            else:
                cv2.polylines(image, [pts], True, colour, thickness, cv2.LINE_AA)
        else:
            x2, y2 = cx + int(rng.integers(-3 * size, 3 * size + 1)), cy + int(rng.integers(-3 * size, 3 * size + 1))
            cv2.line(image, (cx, cy), (x2, y2), colour, max(thickness, 1), cv2.LINE_AA)


class ImageBackgrounds:
    """Random crops of the images in ``folder`` (searched recursively, sorted by path).

    Raises:
        FileNotFoundError: ``folder`` does not exist.
        ValueError: it holds no image files; later, an image that cannot be decoded (the
            message names it).
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"backgrounds folder not found: {self.folder}")
        self.paths = sorted(
            p for p in self.folder.rglob("*") if p.suffix.lower() in BACKGROUND_EXTENSIONS and p.is_file()
        )
        if not self.paths:
            raise ValueError(f"no images ({', '.join(BACKGROUND_EXTENSIONS)}) in backgrounds folder {self.folder}")

    def __call__(self, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        _check_size(width, height)
        path = self.paths[int(rng.integers(len(self.paths)))]
        image = read_image(path)
        h, w = image.shape[:2]
        scale = max(width / w, height / h) * rng.uniform(1.0, 1.5)
        sw, sh = max(width, int(np.ceil(w * scale))), max(height, int(np.ceil(h * scale)))
        image = cv2.resize(image, (sw, sh), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        x0, y0 = int(rng.integers(0, sw - width + 1)), int(rng.integers(0, sh - height + 1))
        crop = image[y0 : y0 + height, x0 : x0 + width]
        return np.ascontiguousarray(crop[:, ::-1] if rng.random() < 0.5 else crop)


def background_source(folder: str | Path | None) -> BackgroundSource:
    """Procedural backgrounds for ``None``, else :class:`ImageBackgrounds` of ``folder``."""
    return ProceduralBackgrounds() if folder is None else ImageBackgrounds(folder)

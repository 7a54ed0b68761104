"""Image and mask files: read and encode in pairs (RGB images PNG / JPEG, masks 8-bit PNG of 0 / 255).

:func:`read_image` takes 8- and 16-bit, RGB and grey files and returns 8-bit RGB.

Readers decode the whole file at once, so a missing file raises ``FileNotFoundError`` and a
truncated or corrupt one ``ValueError``, both naming the file. Encoders return the file's bytes;
:func:`e2e_segpose.data.bop_scene.write_image_files` writes them atomically into a scene.
"""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

__all__ = ["IMAGE_EXTENSIONS", "SIXTEEN_BIT_MODES", "encode_image", "encode_mask", "read_image", "read_mask"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
"""RGB image extensions looked for in a BOP scene's ``rgb/``, in this order."""


def _open_image(path: Path) -> Image.Image:
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    data = path.read_bytes()
    try:
        im = Image.open(io.BytesIO(data))
        im.load()  # decode now: truncated or corrupt files fail here
    except UnidentifiedImageError:  # its message names the in-memory buffer, not the file
        raise ValueError(f"cannot decode image {path}: not an image file ({len(data)} bytes)") from None
    except Exception as exc:
        raise ValueError(f"cannot decode image {path}: {exc}") from exc
    return im


SIXTEEN_BIT_MODES = ("I;16", "I;16B", "I;16L", "I;16N", "I")
"""PIL modes of 16-bit (and 32-bit integer) grey images, which ``convert("RGB")`` would clip to white."""


def _sixteen_bit_grey(path: Path, im: Image.Image) -> np.ndarray:
    """A 16-bit grey image as ``(H, W, 3)`` uint8: the high byte of each value (as PIL reads 16-bit RGB)."""
    values = np.asarray(im).astype(np.int64)
    if values.min() < 0 or values.max() > 65535:
        raise ValueError(
            f"image {path}: integer grey values outside [0, 65535] (mode {im.mode}); expected 8 or 16 bits"
        )
    grey = (values >> 8).astype(np.uint8)
    return np.repeat(grey[:, :, None], 3, axis=2)


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` uint8 RGB.

    Grey, palette and RGBA images are converted; 16-bit images are scaled to 8 bits (their high
    byte), grey ones repeated over the three channels. Floating-point images are refused.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is not a decodable image, or holds floating-point or out-of-range values.
    """
    path = Path(path)
    im = _open_image(path)
    if im.mode in SIXTEEN_BIT_MODES:
        return _sixteen_bit_grey(path, im)
    if im.mode == "F":
        raise ValueError(f"image {path} holds floating-point values (mode F); expected 8- or 16-bit RGB or grey")
    return np.asarray(im.convert("RGB") if im.mode != "RGB" else im, dtype=np.uint8)


def encode_image(image: np.ndarray, image_format: str = "png", jpeg_quality: int = 95) -> bytes:
    """Encode ``(H, W, 3)`` uint8 RGB as PNG (lossless) or JPEG (``jpg``, like BOP's PBR splits)."""
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if image_format == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    elif image_format == "jpg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        raise ValueError(f"image_format must be 'png' or 'jpg', got {image_format!r}")
    if not ok:
        raise ValueError(f"could not encode a {image.shape} image as {image_format}")
    return buf.tobytes()


def read_mask(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a mask PNG as ``(H, W)`` bool (non-zero = inside); check its ``shape`` if given."""
    path = Path(path)
    im = _open_image(path)
    mask = np.asarray(im.convert("L") if im.mode not in ("L", "1") else im) > 0
    if shape is not None and mask.shape != tuple(shape):
        raise ValueError(f"mask {path} has size {mask.shape[::-1]} (W, H), expected {tuple(shape)[::-1]}")
    return mask


def encode_mask(mask: np.ndarray) -> bytes:
    """Encode an ``(H, W)`` bool mask as an 8-bit PNG of 0 / 255 (the BOP convention)."""
    params = [
        cv2.IMWRITE_PNG_COMPRESSION, 1,
        cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE,
        cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
    ]  # fmt: skip
    ok, buf = cv2.imencode(".png", np.asarray(mask, dtype=bool).view(np.uint8) * np.uint8(255), params)
    if not ok:
        raise ValueError(f"could not encode a {mask.shape} mask")
    return buf.tobytes()

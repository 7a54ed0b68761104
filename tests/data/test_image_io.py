"""Image files of other depths and channel counts read as 8-bit RGB, or are refused by name."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from PIL import Image

from e2e_segpose.data.image_io import read_image


def test_a_16_bit_grey_png_is_scaled_to_8_bits_and_repeated_over_rgb(tmp_path):
    grey16 = (np.arange(48, dtype=np.uint16).reshape(6, 8) * 1365).astype(np.uint16)
    path = tmp_path / "grey16.png"
    assert cv2.imwrite(str(path), grey16)
    image = read_image(path)
    assert image.shape == (6, 8, 3) and image.dtype == np.uint8
    np.testing.assert_array_equal(image, np.repeat((grey16 >> 8).astype(np.uint8)[:, :, None], 3, axis=2))
    assert 0 < image.mean() < 255  # not all white


def test_an_8_bit_grey_png_is_repeated_over_rgb(tmp_path):
    grey = np.arange(48, dtype=np.uint8).reshape(6, 8) * 5
    path = tmp_path / "grey.png"
    assert cv2.imwrite(str(path), grey)
    np.testing.assert_array_equal(read_image(path), np.repeat(grey[:, :, None], 3, axis=2))


def test_a_16_bit_rgb_png_keeps_its_colours_in_8_bits(tmp_path):
    rgb16 = np.zeros((4, 5, 3), np.uint16)
    rgb16[..., 0] = 65535  # red
    path = tmp_path / "rgb16.png"
    assert cv2.imwrite(str(path), rgb16[..., ::-1])
    np.testing.assert_array_equal(read_image(path)[0, 0], [255, 0, 0])


def test_a_floating_point_image_is_refused_by_name(tmp_path):
    path = tmp_path / "depth.tiff"
    Image.fromarray(np.ones((4, 5), np.float32)).save(path)
    with pytest.raises(ValueError, match=r"depth\.tiff holds floating-point values"):
        read_image(path)

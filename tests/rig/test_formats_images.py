"""rig.formats.images: the one reader of image files, against the pixels written."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rig.errors import FileFormatError
from rig.formats.images import read_image, read_mask, read_rgb


def test_colour_grey_16_bit_and_alpha(tmp_path) -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "c.png"), rgb[..., ::-1])
    assert np.array_equal(read_image(tmp_path / "c.png"), rgb)
    rgba = np.dstack([rgb[..., ::-1], np.full((5, 7), 9, np.uint8)])
    cv2.imwrite(str(tmp_path / "a.png"), rgba)
    assert np.array_equal(read_rgb(tmp_path / "a.png"), rgb)
    deep = rng.integers(0, 65536, (5, 7), dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), deep)
    assert read_image(tmp_path / "d.png").dtype == np.uint16
    out = read_rgb(tmp_path / "d.png")
    assert out.shape == (5, 7, 3) and np.array_equal(out[..., 1], (deep >> 8).astype(np.uint8))


def test_mask_threshold_and_size(tmp_path) -> None:
    m = np.zeros((4, 6), np.uint8)
    m[1:3, 2:5] = 200
    m[0, 0] = 127  # not above the threshold
    cv2.imwrite(str(tmp_path / "m.png"), m)
    assert np.array_equal(read_mask(tmp_path / "m.png"), m > 127)
    assert read_mask(tmp_path / "m.png", size=(6, 4)).sum() == 6
    with pytest.raises(FileFormatError, match=r"the mask is 6x4, the image 8x4"):
        read_mask(tmp_path / "m.png", camera="cam01", size=(8, 4))


def test_undecodable_files_name_the_file(tmp_path) -> None:
    (tmp_path / "x.png").write_bytes(b"not an image")
    for reader in (read_image, read_rgb, read_mask):
        with pytest.raises(FileFormatError, match="x.png"):
            reader(tmp_path / "x.png", camera="cam02")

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


def test_exif_orientation_is_ignored_by_every_reader(tmp_path) -> None:
    """A phone's portrait JPEG (EXIF orientation 6: rotate 90 degrees to display): every
    reader gives the pixels as stored, the grid the calibration describes (OpenCV's colour
    and grey reads would rotate it by default)."""
    from PIL import Image

    from calibrate.detect import read_gray_image
    from capture.keying.cli import read_image as key_read_image
    from rig.formats.frames import read_jpeg_planes

    img = np.zeros((40, 60, 3), np.uint8)
    img[:10, :20] = 255
    exif = Image.Exif()
    exif[0x0112] = 6
    path = tmp_path / "portrait.jpg"
    Image.fromarray(img).save(path, exif=exif.tobytes())
    assert cv2.imread(str(path), cv2.IMREAD_COLOR).shape[:2] == (60, 40)  # OpenCV's default
    for got in (read_image(path), read_rgb(path), read_mask(path), read_gray_image(path),
                read_jpeg_planes(path)[0], key_read_image(path)):
        assert got.shape[:2] == (40, 60)

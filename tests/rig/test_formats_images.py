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
    from rig.formats.images import read_jpeg_planes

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


def _jpeg(params: list[int]) -> bytes:
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.integers(0, 256, (64, 80, 3), dtype=np.uint8), (5, 5), 0)
    ok, buf = cv2.imencode(".jpg", img, params)
    assert ok
    return buf.tobytes()


def test_jpeg_structure(tmp_path) -> None:
    """``jpeg_problem`` walks the markers: baseline, progressive and restart-marker JPEGs are
    whole; cut anywhere they are truncated; a trailer after the end marker (a phone's motion
    photo) and a thumbnail with its own end marker inside an APP1 segment are no error."""
    from rig.formats.images import jpeg_problem

    path = tmp_path / "x.jpg"
    for params in ([], [cv2.IMWRITE_JPEG_PROGRESSIVE, 1], [cv2.IMWRITE_JPEG_RST_INTERVAL, 2]):
        data = _jpeg(params)
        path.write_bytes(data)
        assert jpeg_problem(path) is None, params
        for cut in (3, 100, len(data) // 3, len(data) // 2, len(data) - 2, len(data) - 1):
            path.write_bytes(data[:cut])
            assert "truncated" in jpeg_problem(path), (params, cut)
        path.write_bytes(data + b"\x00\x00\x00\x18ftypmp42" + bytes(300))
        assert jpeg_problem(path) is None
    thumb = _jpeg([cv2.IMWRITE_JPEG_QUALITY, 50])
    whole = _jpeg([])
    app1 = b"\xff\xe1" + (len(thumb) + 2 + 6).to_bytes(2, "big") + b"Exif\x00\x00" + thumb
    with_thumb = whole[:2] + app1 + whole[2:]
    path.write_bytes(with_thumb)
    assert jpeg_problem(path) is None
    assert cv2.imdecode(np.frombuffer(with_thumb, np.uint8), cv2.IMREAD_COLOR).shape == (64, 80, 3)
    path.write_bytes(with_thumb[: len(app1) + 2 + (len(whole) - 2) // 2])
    assert "truncated" in jpeg_problem(path)
    path.write_bytes(b"not a jpeg at all")
    assert jpeg_problem(path) == "not a JPEG (no start-of-image marker)"

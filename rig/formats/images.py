"""Single image files (PNG, JPEG, TIFF, BMP): the one reader of frames, plates, masks and
label images kept as files, with one error for a file that cannot be decoded.

Images are returned RGB (never BGR), with their pixels as stored: an EXIF orientation tag (a
phone's portrait JPEG) is ignored by every reader of the suite, as FFmpeg, COLMAP and video
decoders ignore it, so the keyer, the template, the training set and the calibration all see
the sensor's pixel grid the calibration describes. Video and recorder sessions are read by
:mod:`rig.formats.frames`; the calibration detector's fast grey decode
(``calibrate.detect``) is its own.

Shapes: H, W image rows and columns.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from rig.errors import FileFormatError


def read_image(path: str | Path, *, camera: str | None = None) -> np.ndarray:
    """The image as stored: (H, W, 3) RGB or (H, W) single channel, uint8 or uint16 (an alpha
    channel dropped; no EXIF orientation applied). FileFormatError naming the file (and ``camera``) when it cannot be
    decoded."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise FileFormatError(Path(path), "cannot decode the image (corrupt, truncated or "
                                          "not an image)", camera=camera)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    if img.ndim == 3:
        img = np.ascontiguousarray(img[..., ::-1])
    return img


def to_rgb8(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image as :func:`read_image` returns it: a single channel
    repeated, 16 bits shifted to their high byte."""
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    return np.ascontiguousarray(image)


def read_rgb(path: str | Path, *, camera: str | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file (:func:`read_image`, :func:`to_rgb8`)."""
    return to_rgb8(read_image(path, camera=camera))


def read_mask(path: str | Path, *, camera: str | None = None,
              size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) bool foreground of a mask image (grey above 127; a colour mask by its luma).
    ``size``: the ``(width, height)`` the mask must have (the camera's image), else
    FileFormatError naming both sizes."""
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
    if m is None or m.size == 0:
        raise FileFormatError(Path(path), "cannot decode the mask image", camera=camera)
    if size is not None and (m.shape[1], m.shape[0]) != tuple(size):
        raise FileFormatError(Path(path), f"the mask is {m.shape[1]}x{m.shape[0]}, the image "
                                          f"{size[0]}x{size[1]}", camera=camera)
    return m > 127


def read_jpeg_planes(path: str | Path) -> tuple[np.ndarray, np.ndarray | None, tuple[int, int]]:
    """A JPEG file decoded by FFmpeg's JPEG decoder (PyAV), the way
    :meth:`rig.formats.frames.VideoSource.read_rgb_luma` gives a video frame: the (H, W, 3)
    uint8 RGB with each chroma sample repeated over its block (libjpeg, and so OpenCV and
    Pillow, interpolate it instead), the (H, W) float32 luma in 8-bit codes
    (:func:`rig.formats.frames.luma_codes`; None for a JPEG without one, CMYK) and the chroma
    subsampling (:func:`rig.formats.frames.chroma_factors`: (2, 2) for the usual 4:2:0).

    Raises FileFormatError naming the file when FFmpeg cannot decode it."""
    path = Path(path)
    try:
        import av
    except ModuleNotFoundError:
        raise FileFormatError(path, "reading JPEG planes needs PyAV (pip install av)") from None
    try:
        with av.open(str(path)) as c:
            frame = next(c.decode(video=0))
            rgb = np.ascontiguousarray(frame.to_ndarray(format="rgb24"))
    except Exception as err:  # noqa: BLE001 - any FFmpeg failure: not a decodable JPEG
        raise FileFormatError(path, f"cannot decode the JPEG ({err})") from None
    from rig.formats.frames import chroma_factors, luma_codes

    luma = luma_codes(frame)
    return rgb, luma, chroma_factors(frame) if luma is not None else (1, 1)


_TRUNCATED = "the JPEG is truncated (it ends before its end-of-image marker)"


def jpeg_problem(path: str | Path) -> str | None:
    """What is wrong with a JPEG file's structure, or None when it is whole.

    libjpeg and FFmpeg decode a truncated JPEG without an error, its lost rows grey, so the
    file is walked marker by marker from its start-of-image marker: each segment's length
    must fit in the file, and after each scan's entropy-coded data (byte-stuffed ``FF 00``,
    restart markers ``FF D0``-``FF D7``) the next marker must follow, until the end-of-image
    marker ``FF D9``. What comes after that marker is not read: a phone's trailer (a motion
    photo's video, maker notes) is no error, nor is an embedded thumbnail's own end marker
    earlier in the file."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        return f"cannot be read ({err.strerror or err})"
    if data[:2] != b"\xff\xd8":
        return "not a JPEG (no start-of-image marker)"
    n, pos = len(data), 2
    while True:
        if pos + 2 > n:
            return _TRUNCATED
        if data[pos] != 0xFF:
            return f"the JPEG is corrupt (no marker at byte {pos})"
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        if marker == 0xD9:
            return None
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # markers without a segment
            pos += 2
            continue
        if pos + 4 > n:
            return _TRUNCATED
        end = pos + 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
        if end > n:
            return _TRUNCATED
        pos = end
        if marker == 0xDA:  # start of scan: entropy-coded data up to the next marker
            while True:
                q = data.find(b"\xff", pos)
                if q < 0 or q + 1 >= n:
                    return _TRUNCATED
                nxt = data[q + 1]
                if nxt == 0x00 or 0xD0 <= nxt <= 0xD7:
                    pos = q + 2
                elif nxt == 0xFF:
                    pos = q + 1
                else:
                    pos = q
                    break


__all__ = ["jpeg_problem", "read_image", "read_jpeg_planes", "read_mask", "read_rgb",
           "to_rgb8"]

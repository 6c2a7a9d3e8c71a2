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


__all__ = ["read_image", "read_mask", "read_rgb", "to_rgb8"]

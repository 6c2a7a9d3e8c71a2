"""The square person crops the networks see (DeepCap Sec. 3.1: the image cut to a box around
the person and resized to 256 x 256, the background removed), one home for the training set's
builder (``studio dataset``) and deployment (``studio infer``), so both crop alike.

Crop convention: ``u_crop = (u - x0 + 0.5) * scale - 0.5`` per axis (``cv2.resize`` of the
window of ``side`` pixels at (x0, y0) to ``size``), stored as ``[x0, y0, scale_x, scale_y,
size]``.
"""

from __future__ import annotations

import cv2
import numpy as np

from rig.camera import Camera


def input_box(mask: np.ndarray | None, uv: np.ndarray, margin_frac: float,
              image_size: tuple[int, int] | None = None) -> tuple[int, int, int]:
    """Square box (x0, y0, side) in image pixels around the mask's bounding box and the given
    keypoints (M', 2) that lie in the image, ``margin_frac`` of its longer side wider on every
    side; it may reach beyond the image. Without a mask (``None``: ``image_size`` (W, H) is
    then needed) the keypoints alone make the box."""
    if mask is not None:
        h, w = mask.shape
    elif image_size is not None:
        w, h = image_size
    else:
        raise ValueError("input_box needs a mask or the image size")
    inside = uv[np.all((uv >= -0.5) & (uv <= np.array([w, h]) - 0.5), axis=-1)]
    if mask is not None and mask.any():
        ys = np.flatnonzero(mask.any(axis=1))
        xs = np.flatnonzero(mask.any(axis=0))
        lo = np.array([xs[0], ys[0]], np.float64)
        hi = np.array([xs[-1], ys[-1]], np.float64)
        if inside.size:
            lo = np.minimum(lo, np.floor(inside.min(axis=0)))
            hi = np.maximum(hi, np.ceil(inside.max(axis=0)))
    elif inside.size:
        lo, hi = np.floor(inside.min(axis=0)), np.ceil(inside.max(axis=0))
    else:
        raise ValueError("input_box needs a non-empty mask or keypoints inside the image")
    extent = float(np.max(hi - lo + 1))
    side = int(np.ceil(extent * (1 + 2 * margin_frac)))
    centre2 = lo + hi  # twice the centre
    x0 = int(np.floor((centre2[0] + 1 - side) / 2))
    y0 = int(np.floor((centre2[1] + 1 - side) / 2))
    return x0, y0, side


def crop_padded(image: np.ndarray, x0: int, y0: int, side: int) -> np.ndarray:
    """The (side, side, ...) window of ``image`` at (x0, y0); outside the image: zeros."""
    h, w = image.shape[:2]
    out = np.zeros((side, side) + image.shape[2:], image.dtype)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + side, w), min(y0 + side, h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = image[sy0:sy1, sx0:sx1]
    return out


def crop_camera(cam: Camera, x0: float, y0: float, side: float, size: int) -> Camera:
    """The camera of the ``size x size`` image resized (like ``cv2.resize``) from the square
    window of ``side`` image pixels at (x0, y0)."""
    out = cam.cropped(x0, y0, int(round(side)), int(round(side))).scaled(size / side)
    out.image_size = (size, size)
    return out


def person_crop(image: np.ndarray, mask: np.ndarray | None, uv: np.ndarray, size: int,
                margin_frac: float) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """The network input of one image.

    Args:
        image: (H, W, 3) uint8 RGB; mask: (H, W) bool person mask or None; uv: (M', 2)
            confident keypoints, image pixels; size: output side (256); margin_frac: box margin.
    Returns:
        the crop (size, size, 3) uint8 with the background 0 (where a mask is given), its mask
        (size, size) bool or None, and the crop row ``[x0, y0, scale_x, scale_y, size]``.
    """
    h, w = image.shape[:2]
    x0, y0, side = input_box(mask, uv, margin_frac, (w, h))
    interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    img = cv2.resize(crop_padded(image, x0, y0, side), (size, size), interpolation=interp)
    m = None
    if mask is not None:
        m = cv2.resize(crop_padded(mask.astype(np.float32), x0, y0, side), (size, size),
                       interpolation=interp) >= 0.5
        img[~m] = 0
    return img, m, np.array([x0, y0, size / side, size / side, size], np.float64)

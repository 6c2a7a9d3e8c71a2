"""Distance-transform images for DeepCap's silhouette loss (paper Eq. 11 and Sec. 4).

Eq. 11 penalises ``D_c(pi_c(V_i))^2`` for the mesh's boundary vertices, so ``D_c`` must be zero
on the silhouette and grow away from it on both sides: a boundary vertex that projects inside
the mask is pulled out as much as one outside is pulled in. The paper then crops each image's
DT to the mask's bounding box with a conservative margin and resizes it to 350 x 350.

Definitions (pixel centres at integer coordinates; a pixel covers +-0.5 around its centre):

- ``d_fg(x)``: Euclidean distance from pixel centre ``x`` to the nearest foreground pixel
  centre, ``d_bg(x)`` to the nearest background pixel centre (exact, OpenCV
  ``DIST_MASK_PRECISE``; outside the image counts as background).
- **signed** DT: ``+(d_fg - 1/2)`` on background pixels, ``-(d_bg - 1/2)`` on foreground pixels.
  Its zero set is the silhouette's outline half-way between foreground and background pixel
  centres; the pixels on either side of the outline have ``+-1/2``; it is exact for straight
  axis-aligned outlines and within half a pixel otherwise.
- **boundary** DT (the default, what Eq. 11 samples): ``|signed|``: zero on the outline,
  positive inside and outside. Inside pixels are *not* zero.
- **outside** DT: ``max(signed, 0)``: zero on and inside the silhouette (a one-sided loss).

The crop is square (so that one scale serves both axes and distances stay Euclidean), centred
on the mask's bounding box, ``margin_frac`` of the box's longer side wider on every side (at
least ``min_margin_px``); it may reach beyond the image (outside is background). The signed
DT is computed at full resolution over the window, resampled to ``size x size`` (area
averaging when shrinking, bilinear when enlarging: the zero set survives resampling), and only
then folded to ``boundary`` or ``outside``. Values are in **crop pixels** by default (image
pixels times the scale: the units of the crop coordinates a loss projects into), or in image
pixels with ``units="image"``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from rig.errors import ConfigError, ShapeError, check_shape

DT_SIZE = 350
"""The paper's crop resolution."""


@dataclass(frozen=True)
class CropParams:
    """Where a ``size x size`` crop lies in its image.

    The crop window starts at image pixel ``(x0, y0)`` (its top-left pixel; integers, negative
    when the window reaches beyond the image) and is ``size / scale_x`` image pixels wide and
    ``size / scale_y`` high (equal for the square crops made here). Crop pixel centres follow
    the same convention as image pixel centres (OpenCV's ``resize``):
    ``u_crop = (u - x0 + 1/2) * scale_x - 1/2``.
    """

    x0: int
    y0: int
    scale_x: float
    """Crop pixels per image pixel along x."""
    scale_y: float
    """Crop pixels per image pixel along y."""
    size: int
    """Crop width = height, pixels."""

    def image_to_crop(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) image pixel coordinates -> (..., 2) crop pixel coordinates."""
        uv = np.asarray(uv, dtype=np.float64)
        check_shape(uv, (..., 2), "uv")
        off = np.array([self.x0, self.y0], np.float64)
        scale = np.array([self.scale_x, self.scale_y], np.float64)
        return (uv - off + 0.5) * scale - 0.5

    def crop_to_image(self, uv_crop: np.ndarray) -> np.ndarray:
        """(..., 2) crop pixel coordinates -> (..., 2) image pixel coordinates (exact inverse
        of :meth:`image_to_crop`)."""
        uv_crop = np.asarray(uv_crop, dtype=np.float64)
        check_shape(uv_crop, (..., 2), "uv_crop")
        off = np.array([self.x0, self.y0], np.float64)
        scale = np.array([self.scale_x, self.scale_y], np.float64)
        return (uv_crop + 0.5) / scale - 0.5 + off

    @property
    def window_px(self) -> tuple[float, float]:
        """(width, height) of the crop window in image pixels."""
        return self.size / self.scale_x, self.size / self.scale_y

    def to_array(self) -> np.ndarray:
        """(5,) float64 [x0, y0, scale_x, scale_y, size] (for npz files)."""
        return np.array([self.x0, self.y0, self.scale_x, self.scale_y, self.size], np.float64)

    @classmethod
    def from_array(cls, a: np.ndarray) -> CropParams:
        """Inverse of :meth:`to_array`."""
        a = np.asarray(a, dtype=np.float64).reshape(-1)
        if a.shape != (5,):
            raise ShapeError(f"crop parameters must have 5 values, got {a.shape}")
        return cls(int(a[0]), int(a[1]), float(a[2]), float(a[3]), int(a[4]))


Mode = Literal["boundary", "signed", "outside"]
Border = Literal["background", "unknown"]


def _fold(signed: np.ndarray, mode: Mode) -> np.ndarray:
    if mode == "signed":
        return signed
    if mode == "boundary":
        return np.abs(signed)
    if mode == "outside":
        return np.maximum(signed, 0.0)
    raise ConfigError(f"mode must be boundary, signed or outside, got {mode!r}")


def signed_distance(mask: np.ndarray, border: Border = "background") -> np.ndarray:
    """(H, W) float32 signed DT of a boolean mask (H, W), image pixels (module docstring).

    ``border="background"``: outside the image counts as background, so foreground pixels on
    the image border are 1/2 from the outline (a silhouette is closed at the frame's edge). An
    all-background mask gives +inf everywhere. ``border="unknown"``: outside the image says
    nothing, distances go to the image's own pixels of the other label only (a silhouette cut
    by the frame's edge stays open there, as a visual hull needs); a mask without pixels of
    one label gives +-inf on the other's.
    """
    check_shape(mask, (None, None), "mask")
    if border not in ("background", "unknown"):
        raise ConfigError(f"border must be background or unknown, got {border!r}")
    m = np.ascontiguousarray(mask, dtype=bool)
    if border == "unknown":
        if m.all() or not m.any():
            return np.full(m.shape, -np.inf if m.all() else np.inf, np.float32)
        u = m.astype(np.uint8)
        d_bg = _exact(cv2.distanceTransform(u, cv2.DIST_L2, cv2.DIST_MASK_PRECISE))
        d_fg = _exact(cv2.distanceTransform(1 - u, cv2.DIST_L2, cv2.DIST_MASK_PRECISE))
        return np.where(m, -(d_bg - 0.5), d_fg - 0.5).astype(np.float32)
    if not m.any():
        return np.full(m.shape, np.inf, np.float32)
    padded = np.pad(m, 1, constant_values=False).astype(np.uint8)
    # distanceTransform: distance of every non-zero pixel to the nearest zero pixel
    d_bg = _exact(cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE))[1:-1, 1:-1]
    d_fg = _exact(cv2.distanceTransform(1 - padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE))[1:-1, 1:-1]
    return np.where(m, -(d_bg - 0.5), d_fg - 0.5).astype(np.float32)


def _exact(d: np.ndarray) -> np.ndarray:
    """OpenCV's precise distances as the correctly rounded square roots of the integer squared
    distances they are. Its row pass returns one of two neighbouring floats for the same input
    from call to call (seen with OpenCV 5.1 on one thread: sqrt(37) as 6.0827622 or 6.0827627,
    so two runs of ``studio key --dt`` differed); rounding the square to the integer it must be
    is exact while the float's error stays below 1/2 in the square, up to about 1,400 px."""
    return np.sqrt(np.rint(d.astype(np.float64) ** 2)).astype(np.float32)


def distance_transform(mask: np.ndarray, mode: Mode = "boundary") -> np.ndarray:
    """(H, W) float32 DT of ``mask`` (H, W) bool at full resolution, image pixels."""
    return _fold(signed_distance(mask), mode)


def crop_for_mask(mask: np.ndarray, margin_frac: float = 0.15, size: int = DT_SIZE,
                  min_margin_px: int = 8) -> CropParams:
    """The square crop around the mask's bounding box (module docstring); the whole image
    (as a square) when the mask is empty."""
    check_shape(mask, (None, None), "mask")
    if margin_frac < 0 or size < 1 or min_margin_px < 0:
        raise ConfigError("need margin_frac >= 0, size >= 1, min_margin_px >= 0")
    h, w = mask.shape
    ys = np.flatnonzero(mask.any(axis=1))
    if ys.size == 0:
        side = max(h, w)
        return CropParams((w - side) // 2, (h - side) // 2, size / side, size / side, size)
    xs = np.flatnonzero(mask.any(axis=0))
    bw, bh = xs[-1] - xs[0] + 1, ys[-1] - ys[0] + 1
    margin = max(int(np.ceil(margin_frac * max(bw, bh))), min_margin_px)
    side = int(max(bw, bh) + 2 * margin)
    cx2, cy2 = xs[0] + xs[-1], ys[0] + ys[-1]  # twice the box centre (integers)
    x0 = (cx2 + 1 - side) // 2
    y0 = (cy2 + 1 - side) // 2
    return CropParams(int(x0), int(y0), size / side, size / side, size)


def _window(mask: np.ndarray, crop: CropParams) -> np.ndarray:
    """The crop window of ``mask`` (outside the image: background)."""
    h, w = mask.shape
    side_x, side_y = (int(round(s)) for s in crop.window_px)
    out = np.zeros((side_y, side_x), bool)
    sx0, sy0 = max(crop.x0, 0), max(crop.y0, 0)
    sx1, sy1 = min(crop.x0 + side_x, w), min(crop.y0 + side_y, h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - crop.y0:sy1 - crop.y0, sx0 - crop.x0:sx1 - crop.x0] = mask[sy0:sy1, sx0:sx1]
    return out


def distance_transform_crop(mask: np.ndarray, margin_frac: float = 0.15, size: int = DT_SIZE,
                            *, mode: Mode = "boundary", units: Literal["crop", "image"] = "crop",
                            min_margin_px: int = 8) -> tuple[np.ndarray, CropParams]:
    """The paper's cropped distance-transform image of one camera's mask.

    Args:
        mask: (H, W) bool foreground mask.
        margin_frac: margin on every side, as a fraction of the bounding box's longer side.
        size: crop resolution (350 in the paper).
        mode: ``boundary`` (|signed|, zero on the outline, the default), ``signed`` (negative
            inside) or ``outside`` (zero inside); see the module docstring.
        units: ``crop`` (default): distances in crop pixels; ``image``: in image pixels.
        min_margin_px: the margin is at least this many image pixels.
    Returns:
        (dt (size, size) float32, crop :class:`CropParams`). For an empty mask the crop is the
        whole image (as a centred square) and ``dt`` is the crop's diagonal everywhere
        (``-`` that in signed mode is never produced: it stays positive).
    """
    crop = crop_for_mask(mask, margin_frac, size, min_margin_px)
    win = _window(np.asarray(mask, dtype=bool), crop)
    if not win.any():
        diag = float(np.hypot(*win.shape)) * (crop.scale_x if units == "crop" else 1.0)
        return np.full((size, size), diag, np.float32), crop
    # the window is padded with background on every side (margin >= 1 unless min_margin_px = 0
    # and margin_frac = 0): distances inside it are those of the whole image
    signed = signed_distance(win)
    interp = cv2.INTER_AREA if win.shape[0] > size else cv2.INTER_LINEAR
    small = cv2.resize(signed, (size, size), interpolation=interp)
    if units == "crop":
        small = small * np.float32(crop.scale_x)
    elif units != "image":
        raise ConfigError(f"units must be crop or image, got {units!r}")
    return _fold(small, mode).astype(np.float32), crop


def sample_crop(dt: np.ndarray, crop: CropParams, uv: np.ndarray) -> np.ndarray:
    """(...,) bilinear samples of a crop DT (size, size) at image points ``uv`` (..., 2)
    (points outside the crop take the nearest border value)."""
    check_shape(dt, (crop.size, crop.size), "dt")
    c = crop.image_to_crop(uv)
    shape = c.shape[:-1]
    c = c.reshape(-1, 2)
    x = np.clip(c[:, 0], 0, crop.size - 1)
    y = np.clip(c[:, 1], 0, crop.size - 1)
    x0 = np.minimum(np.floor(x).astype(int), crop.size - 2)
    y0 = np.minimum(np.floor(y).astype(int), crop.size - 2)
    fx, fy = x - x0, y - y0
    d = dt.astype(np.float64)
    v = (d[y0, x0] * (1 - fx) * (1 - fy) + d[y0, x0 + 1] * fx * (1 - fy)
         + d[y0 + 1, x0] * (1 - fx) * fy + d[y0 + 1, x0 + 1] * fx * fy)
    return v.reshape(shape)


__all__ = ["DT_SIZE", "CropParams", "crop_for_mask", "distance_transform",
           "distance_transform_crop", "sample_crop", "signed_distance"]

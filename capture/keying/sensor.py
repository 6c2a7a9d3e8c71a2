"""What the camera did to the light, undone: tone curves and the colour filter array.

The key works in linear light on RGB images. Input arrives as 8- or 16-bit codes through a tone
curve (sRGB, a plain gamma or linear), and often from a Bayer sensor: either as the raw mosaic
(one measured channel per photosite) or as RGB a bilinear demosaic made from it, in which two of
every pixel's three channels are interpolated from its neighbours. This module linearises the
codes, demosaics a mosaic, detects the pattern behind demosaiced RGB and gives the per-channel
weights (measured or interpolated) the matte solves with (:mod:`capture.keying.matte`).

Shapes: H, W image rows and columns; images are RGB (never BGR).
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np

from rig.errors import ConfigError, ShapeError
from rig.formats.session.codecs import demosaic as session_demosaic

if TYPE_CHECKING:
    from capture.keying.matte import KeyConfig

CFA_PATTERNS = ("RGGB", "BGGR", "GRBG", "GBRG")
_CHANNEL = {"R": 0, "G": 1, "B": 2}


# --------------------------------------------------------------------------- linearisation
@functools.lru_cache(maxsize=8)
def tone_to_linear_lut(tone: str, gamma: float, bits: int) -> np.ndarray:
    """(2**bits,) float32: code -> linear value in [0, 1] for the tone curve."""
    x = np.arange(2 ** bits, dtype=np.float64) / (2 ** bits - 1)
    if tone == "srgb":
        y = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    elif tone == "gamma":
        y = x ** gamma
    else:
        y = x
    out = y.astype(np.float32)
    out.flags.writeable = False
    return out


def linear_to_tone(lin: np.ndarray, tone: str = "srgb", gamma: float = 2.2) -> np.ndarray:
    """Linear values in [0, 1] -> 8-bit codes (uint8) through the tone curve."""
    x = np.clip(lin, 0.0, 1.0).astype(np.float64)
    if tone == "srgb":
        y = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    elif tone == "gamma":
        y = x ** (1.0 / gamma)
    else:
        y = x
    return np.round(255.0 * y).astype(np.uint8)


def linearize(image: np.ndarray, config: KeyConfig) -> np.ndarray:
    """uint8 / uint16 image (..., H, W[, 3]) -> float32 linear values in [0, 1]."""
    if image.dtype == np.uint8:
        lut = tone_to_linear_lut(config.tone, float(config.gamma), 8)
        return cv2.LUT(np.ascontiguousarray(image), lut)
    if image.dtype == np.uint16:
        return tone_to_linear_lut(config.tone, float(config.gamma), 16)[image]
    raise ShapeError(f"image must be uint8 or uint16, got {image.dtype}")


# ------------------------------------------------------------------------ colour filter array
def demosaic(raw: np.ndarray, pattern: str = "RGGB") -> np.ndarray:
    """(H, W) uint8/uint16 Bayer mosaic -> (H, W, 3) RGB (OpenCV bilinear: keeps each
    photosite's own value, interpolates the other two channels)."""
    if raw.ndim != 2:
        raise ShapeError(f"a Bayer mosaic must have shape (H, W), got {raw.shape}")
    if pattern not in CFA_PATTERNS:
        raise ConfigError(f"unknown Bayer pattern {pattern!r}; use one of {CFA_PATTERNS}")
    # the GenICam name of a pattern is its top-left 2 x 2 row by row: RGGB is BayerRG
    return session_demosaic(raw, "Bayer" + pattern[:2])


@functools.lru_cache(maxsize=16)
def cfa_channel_map(height: int, width: int, pattern: str) -> np.ndarray:
    """(H, W) int8: the channel (0 R, 1 G, 2 B) each photosite measures under ``pattern``."""
    if pattern not in CFA_PATTERNS:
        raise ConfigError(f"unknown Bayer pattern {pattern!r}; use one of {CFA_PATTERNS}")
    tile = np.array([[_CHANNEL[pattern[0]], _CHANNEL[pattern[1]]],
                     [_CHANNEL[pattern[2]], _CHANNEL[pattern[3]]]], dtype=np.int8)
    out = np.tile(tile, ((height + 1) // 2, (width + 1) // 2))[:height, :width].copy()
    out.flags.writeable = False
    return out


def detect_cfa(rgb: np.ndarray, min_match: float = 0.9) -> str | None:
    """The Bayer pattern whose bilinear demosaic made ``rgb`` (H, W, 3) uint8, or None.

    Bilinear demosaicing keeps every photosite's own value and fills the others with means of
    the neighbours: green at a red or blue photosite is the mean of its four neighbours' green,
    red at a green photosite of a red row the mean of its left and right neighbours' red (blue
    likewise). For the right pattern all three hold (to rounding) at practically every site;
    sensor noise breaks them for the others. Tested on the central 256 x 256 pixels.
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        return None
    h, w = rgb.shape[:2]
    if h < 16 or w < 16:
        return None
    y0, x0 = max(2, (h // 2 - 128) & ~1), max(2, (w // 2 - 128) & ~1)
    y1, x1 = min(h - 2, y0 + 256), min(w - 2, x0 + 256)
    win = rgb[y0 - 1:y1 + 1, x0 - 1:x1 + 1].astype(np.int16)
    inner = np.zeros(win.shape[:2], bool)
    inner[1:-1, 1:-1] = True
    scores = {}
    for pattern in CFA_PATTERNS:
        # the window starts at an odd offset from (y0, x0), which are even
        ch = cfa_channel_map(win.shape[0] + 1, win.shape[1] + 1, pattern)[1:, 1:]
        ys, xs = np.nonzero((ch != 1) & inner)
        g = win[ys, xs, 1]
        g4 = (win[ys - 1, xs, 1] + win[ys + 1, xs, 1] + win[ys, xs - 1, 1]
              + win[ys, xs + 1, 1]) / 4.0
        rates = [float(np.mean(np.abs(g - g4) <= 0.5))]
        for c in (0, 2):
            row_has = (ch == c).any(axis=1)
            ys, xs = np.nonzero((ch == 1) & row_has[:, None] & inner)
            v = win[ys, xs, c]
            pred = (win[ys, xs - 1, c] + win[ys, xs + 1, c]) / 2.0
            rates.append(float(np.mean(np.abs(v - pred) <= 0.5)))
        scores[pattern] = min(rates)
    ranked = sorted(scores, key=scores.__getitem__, reverse=True)
    best, second = scores[ranked[0]], scores[ranked[1]]
    if best < min_match or best - second < 0.2:
        return None
    return ranked[0]


@functools.lru_cache(maxsize=4)
def channel_weights(shape: tuple[int, int], cfa: str | None, interpolated: float) -> np.ndarray:
    """(H, W, 3) float32 per-channel weights: 1 for measured channels, ``interpolated`` for
    channels a demosaic filled in (all 1 without a CFA)."""
    h, w = shape
    if cfa is None:
        out = np.ones((h, w, 3), np.float32)
    else:
        ch = cfa_channel_map(h, w, cfa)
        out = np.full((h, w, 3), np.float32(interpolated))
        for c in range(3):
            out[..., c][ch == c] = 1.0
    out.flags.writeable = False
    return out


# ------------------------------------------------------------------------- frames as read
def as_rgb(image: np.ndarray, config: KeyConfig, raw_pattern: str | None = None
           ) -> tuple[np.ndarray, str | None]:
    """Image as read -> ((H, W, 3) RGB codes, the raw pattern or None): an (H, W) Bayer
    mosaic is demosaiced with ``raw_pattern`` (default: the config's pattern, else RGGB)."""
    if image.ndim == 2:
        pattern = raw_pattern or (config.cfa if config.cfa in CFA_PATTERNS else "RGGB")
        return demosaic(image, pattern), pattern
    if image.ndim != 3 or image.shape[2] != 3:
        raise ShapeError(f"image must be (H, W, 3) RGB or an (H, W) Bayer mosaic, got "
                         f"{image.shape}")
    return image, None


def resolve_cfa(rgb: np.ndarray, config: KeyConfig, raw_pattern: str | None = None,
                known: str | None | Literal["unknown"] = "unknown") -> str | None:
    """The CFA the matte weights channels by (see :attr:`KeyConfig.cfa`): the raw pattern,
    the configured one, ``known`` (e.g. the background model's) or one detected in ``rgb``."""
    if raw_pattern is not None:
        return raw_pattern
    if config.cfa == "none":
        return None
    if config.cfa in CFA_PATTERNS:
        return config.cfa
    return detect_cfa(rgb) if known == "unknown" else known


def prepare_frame(image: np.ndarray, config: KeyConfig, raw_pattern: str | None = None
                  ) -> tuple[np.ndarray, str | None]:
    """Image as read (H, W, 3) RGB or (H, W) Bayer mosaic -> (linear RGB (H, W, 3), cfa)."""
    rgb, raw = as_rgb(image, config, raw_pattern)
    return linearize(rgb, config), resolve_cfa(rgb, config, raw)


__all__ = ["CFA_PATTERNS", "as_rgb", "cfa_channel_map", "channel_weights",
           "demosaic", "detect_cfa", "linear_to_tone", "linearize", "prepare_frame",
           "resolve_cfa", "tone_to_linear_lut"]

"""What a video codec did to the frames, undone where it can be: chroma subsampling and coding
error (docs/keying.md, "Compressed video").

Most cameras and recorders store green-screen takes as H.264 or HEVC in 4:2:0: the luma ``Y`` at
every pixel, the two chroma channels at one sample per 2 x 2 block, all of it quantised in
blocks. Decoded to RGB (PyAV / FFmpeg's converter repeats each chroma sample over its block),
``RGB - Y`` is constant over every block: the chroma edge of the silhouette is a block wide and
sits up to a pixel from the luma edge, and the key puts the mask there. The coding error itself
is several codes next to every strong edge (ringing), where a sensor-noise model measured on a
smooth, well-compressed plate calls it foreground.

- :func:`restore_chroma`: the chroma rebuilt from the full-resolution luma (guided filter, He
  et al., "Guided Image Filtering", TPAMI 2013): in every small window ``RGB - Y`` is fitted as a
  linear function of the luma at the chroma's resolution (each block's luma low-passed by the
  triangle filter over it and half a block around, as encoders low-pass the chroma before
  decimating it, repeated over the block or interpolated as the frame's chroma is) and
  evaluated on the full-resolution luma. At an edge between two
  colours chroma and luma are both linear in the coverage, so the fit is exact there and the
  chroma edge lands on the luma edge; where luma does not change (an edge between two colours of
  the same luma) the chroma stays as decoded.
- :func:`chroma_siting`: whether the chroma samples sit at their blocks' centres (JPEG,
  swscale) or on the blocks' first columns (MPEG-2 and H.264's default), told from a decoded
  frame by which guide the block chroma fits better; :func:`restore_chroma` takes the siting.
- :func:`code_noise`: a coding error of ``sigma`` codes in the tone-curve domain as the
  ``(gain, floor)`` of the key's linear-light noise model (``var = gain * value + floor**2``),
  added to the sensor noise of the camera's background model.

Shapes: H, W image rows and columns; images are RGB (never BGR).
"""

from __future__ import annotations

import cv2
import numpy as np

from rig.errors import ConfigError, ShapeError

LOSSLESS_CODECS = frozenset({"ffv1", "ffvhuff", "huffyuv", "utvideo", "magicyuv", "rawvideo",
                             "png", "apng", "qtrle", "tiff", "dpx", "v210", "v410", "r210",
                             "r10k", "ayuv", "y41p", "yuv4", "v308", "v408", "012v",
                             "cllc", "lagarith", "zlib", "zmbv"})
"""FFmpeg decoder names of lossless codecs (their frames carry no coding error). Every other
codec is taken as lossy, H.264 and HEVC included (their rarely used lossless modes can be keyed
with ``--codec-noise off``)."""

CHROMA_EPS = 10.0
"""Regularisation of the guided filter's slope, in squared 8-bit codes of luma variance: windows
whose luma varies by less than about 3 codes keep the decoded chroma."""


def is_lossy(codec: str) -> bool:
    """Whether frames of the FFmpeg decoder ``codec`` carry coding error."""
    return codec.lower() not in LOSSLESS_CODECS


def _box(x: np.ndarray, rx: int, ry: int) -> np.ndarray:
    return cv2.boxFilter(x, -1, (2 * rx + 1, 2 * ry + 1), borderType=cv2.BORDER_REFLECT_101)


SITINGS = ("centre", "left")
"""Where a chroma sample sits horizontally: at the centre of its block (JPEG, swscale) or on
its block's first column (MPEG-2 and H.264's default for 4:2:0 and 4:2:2)."""


def _taps(f: int, left: bool = False) -> tuple[int, np.ndarray]:
    """``(first, weights)``: the triangle (linear) filter of half-width ``f`` for the chroma
    sample of a block of ``f`` pixels, centred on the block (``2 f`` weights from pixel
    ``-(f // 2)``; for 2: 1/8, 3/8, 3/8, 1/8) or on its first pixel (``left``: ``2 f - 1``
    weights from pixel ``1 - f``; for 2: 1/4, 1/2, 1/4); (0, [1]) for 1."""
    if f == 1:
        return 0, np.ones(1, np.float32)
    if left:
        x = np.arange(1 - f, f)
        t = 1.0 - np.abs(x) / f
    else:
        x = np.arange(2 * f) - f // 2
        t = np.maximum(0.0, 1.0 - np.abs(x - (f - 1) / 2.0) / f)
    return int(x[0]), (t / t.sum()).astype(np.float32)


def _block_luma(y: np.ndarray, fx: int, fy: int, siting: str = "centre") -> np.ndarray:
    """(ceil(H / fy), ceil(W / fx)) the luma (H, W) at the chroma's resolution, the guide of
    :func:`restore_chroma`: the triangle filter (:func:`_taps`) over each block and half a
    block of its neighbours, separable, at the chroma sample's place (``siting``, along the
    rows; down the columns always the block's centre) (module doc)."""
    h, w = y.shape
    hb, wb = -(-h // fy), -(-w // fx)
    out = y
    for axis, f, n, left in ((0, fy, hb, False), (1, fx, wb, siting == "left")):
        first, k = _taps(f, left)
        widths = [(0, 0), (0, 0)]
        widths[axis] = (-first, n * f - out.shape[axis] + len(k))
        pad = np.pad(out, widths, mode="edge")
        acc = np.zeros((n, out.shape[1]) if axis == 0 else (out.shape[0], n), np.float32)
        for j, kj in enumerate(k):
            sl = slice(j, j + n * f, f)
            acc += kj * (pad[sl] if axis == 0 else pad[:, sl])
        out = acc
    return out


def _block_chroma(d: np.ndarray, fx: int, fy: int) -> np.ndarray:
    """(ceil(H / fy), ceil(W / fx), 3) the mean of each block of the (H, W, 3) chroma."""
    h, w = d.shape[:2]
    hb, wb = -(-h // fy), -(-w // fx)
    pad = np.pad(d, ((0, hb * fy - h), (0, wb * fx - w), (0, 0)), mode="edge")
    return pad.reshape(hb, fy, wb, fx, -1).mean(axis=(1, 3))


SITING_MARGIN = 0.85
""":func:`chroma_siting` takes the chroma for left-sited where the left guide's median fit
residual is below this fraction of the centred guide's."""


def chroma_siting(rgb: np.ndarray, luma: np.ndarray, factors: tuple[int, int]) -> str:
    """Where the chroma samples of a decoded frame (repeated over their blocks) sit
    horizontally, told from the frame (docs/keying.md, "Compressed video"): the block chroma
    is fitted in every 3 x 3 window of blocks as a linear function of the block luma made by
    each siting's guide (:func:`_block_luma`); across a two-colour edge the fit is exact with
    the encoder's siting. Over the windows whose luma and chroma vary and that one of the
    guides fits within 5 % of the chroma's variance, the left guide's median relative
    residual below :data:`SITING_MARGIN` of the centred one's says ``"left"``; fewer than 200
    such windows, horizontal factors other than 2, or interpolated chroma say ``"centre"``."""
    fx, fy = (int(f) for f in factors)
    y = luma.astype(np.float32)
    d = rgb.astype(np.float32) - y[..., None]
    if fx != 2 or not chroma_repeated(d, fx, fy):
        return "centre"
    cb = _block_chroma(d, fx, fy).astype(np.float32)

    def box(x: np.ndarray) -> np.ndarray:
        return _box(x, 1, 1)

    mc = box(cb)
    var_c = (box(cb * cb) - mc * mc).sum(axis=-1)
    residual, var_y = [], []
    for siting in SITINGS:
        yb = _block_luma(y, fx, fy, siting)
        my = box(yb)
        vy = box(yb * yb) - my * my
        cov = box(yb[..., None] * cb) - my[..., None] * mc
        a = cov / (vy[..., None] + np.float32(1.0))
        residual.append(var_c - (2 * a * cov - a * a * vy[..., None]).sum(axis=-1))
        var_y.append(vy)
    r = np.stack(residual, axis=-1)
    keep = (var_y[0] > 100.0) & (var_c > 50.0) & (r.min(axis=-1) < 0.05 * var_c)
    if np.count_nonzero(keep) < 200:
        return "centre"
    rel = np.median(r[keep] / var_c[keep, None], axis=0)
    return "left" if rel[1] < SITING_MARGIN * rel[0] else "centre"


def restore_chroma(rgb: np.ndarray, luma: np.ndarray, factors: tuple[int, int],
                   eps: float = CHROMA_EPS, siting: str = "centre") -> np.ndarray:
    """The chroma of a decoded frame rebuilt from its full-resolution luma (module doc).

    Args:
        rgb: (H, W, 3) uint8 RGB as decoded (each chroma sample repeated over its block, or
            interpolated: :func:`chroma_repeated` tells which).
        luma: (H, W) the decoded luma in full-range 8-bit code values (float; limited range
            expanded), the ``Y`` that ``rgb`` was converted from.
        factors: ``(fx, fy)`` chroma subsampling: (2, 2) for 4:2:0, (2, 1) for 4:2:2, (4, 1)
            for 4:1:1; (1, 1) returns ``rgb`` unchanged (as uint16).
        eps: :data:`CHROMA_EPS`.
        siting: where the chroma samples sit along the rows (:data:`SITINGS`;
            :func:`chroma_siting` tells from the frame).
    Returns:
        (H, W, 3) uint16 RGB (codes times 257: the fit's fractions kept).
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ShapeError(f"expected an (H, W, 3) uint8 RGB frame, got {rgb.shape} {rgb.dtype}")
    h, w = rgb.shape[:2]
    if luma.shape != (h, w):
        raise ShapeError(f"luma is {luma.shape}, the frame {(h, w)}")
    fx, fy = (int(f) for f in factors)
    if fx < 1 or fy < 1:
        raise ConfigError(f"chroma subsampling factors must be >= 1, got {factors}")
    out = rgb.astype(np.float32)
    if (fx, fy) != (1, 1):
        y = luma.astype(np.float32)
        d = out - y[..., None]  # (H, W, 3) chroma only, whatever the codec's matrix
        # the luma at the chroma's resolution, brought back to full size the way the decoder
        # brought the chroma: repeated over each block (FFmpeg's converter) or interpolated
        hb, wb = -(-h // fy), -(-w // fx)
        if siting not in SITINGS:
            raise ConfigError(f"chroma siting must be one of {', '.join(SITINGS)}, got {siting!r}")
        blocks = _block_luma(y, fx, fy, siting)
        if chroma_repeated(d, fx, fy):
            yb = np.repeat(np.repeat(blocks, fy, axis=0), fx, axis=1)[:h, :w]
        else:
            yb = cv2.resize(blocks, (wb * fx, hb * fy), interpolation=cv2.INTER_LINEAR)[:h, :w]
        rx, ry = max(fx // 2, 1) if fx > 1 else 0, max(fy // 2, 1) if fy > 1 else 0
        my = _box(yb, rx, ry)[..., None]
        var = _box(yb * yb, rx, ry)[..., None] - my * my
        md = _box(d, rx, ry)  # the three channels at once
        slope = (_box(yb[..., None] * d, rx, ry) - my * md) / (var + np.float32(eps))
        offset = md - slope * my
        out = y[..., None] + _box(slope, rx, ry) * y[..., None] + _box(offset, rx, ry)
    return np.clip(np.rint(out * 257.0), 0, 65535).astype(np.uint16)


def chroma_repeated(chroma: np.ndarray, fx: int, fy: int, tolerance: float = 0.5) -> bool:
    """Whether the (H, W, 3) chroma ``RGB - Y`` of a decoded frame is constant over its
    ``fx`` x ``fy`` blocks (each sample repeated, as FFmpeg's converter does) rather than
    interpolated between them.

    Judged where the chroma changes: at the blocks whose mean differs from a neighbour's by
    more than 16 codes (at least 50 of them), repeated chroma keeps each block flat (median
    spread 0 from FFmpeg's JPEG decoder, 0.5 on real H.264 footage, against jumps of about 22
    codes) and interpolated chroma spreads half the jump over it (12 from libjpeg's): the
    median spread there below a quarter of the median jump. A frame with fewer such blocks
    (a flat screen) is judged by the mean spread of all blocks, below ``tolerance`` codes
    (8-bit rounding alone leaves about 0.05)."""
    h, w = chroma.shape[:2]
    hb, wb = h // fy, w // fx
    if hb == 0 or wb == 0:
        return True
    blocks = chroma[:hb * fy, :wb * fx].reshape(hb, fy, wb, fx, -1)
    per_channel = blocks.max(axis=(1, 3)) - blocks.min(axis=(1, 3))  # (hb, wb, 3)
    spread = per_channel.max(axis=-1)
    means = blocks.mean(axis=(1, 3))
    jump = np.zeros((hb, wb), np.float32)
    if wb > 1:
        dx = np.abs(np.diff(means, axis=1)).max(axis=-1)
        jump[:, :-1], jump[:, 1:] = np.maximum(jump[:, :-1], dx), np.maximum(jump[:, 1:], dx)
    if hb > 1:
        dy = np.abs(np.diff(means, axis=0)).max(axis=-1)
        jump[:-1], jump[1:] = np.maximum(jump[:-1], dy), np.maximum(jump[1:], dy)
    edges = jump > 16.0
    if np.count_nonzero(edges) >= 50:
        return float(np.median(spread[edges])) < 0.25 * float(np.median(jump[edges]))
    return float(np.mean(per_channel)) < tolerance


def code_noise(sigma_codes: float, tone: str = "srgb", gamma: float = 2.2
               ) -> tuple[float, float]:
    """``(gain, floor)``: a coding error of ``sigma_codes`` 8-bit codes (standard deviation) in
    the tone-curve domain, as linear-light variance ``gain * value + floor**2``: the exact
    ``(sigma / 255 * dlinear/dcode)**2`` fitted by least squares (relative) over linear values
    0.002-1 (for sRGB within a factor of 0.7-2 of it, the largest
    just above the curve's linear toe). (0, 0) for ``sigma_codes`` 0."""
    if not sigma_codes >= 0:
        raise ConfigError(f"the coding error must be >= 0 codes, got {sigma_codes}")
    if sigma_codes == 0:
        return 0.0, 0.0
    from capture.keying.sensor import tone_to_linear_lut

    lut = tone_to_linear_lut(tone, float(gamma), 16).astype(np.float64)
    slope = np.gradient(lut) * 65535.0 / 255.0  # dlinear / d(8-bit code)
    keep = (lut >= 0.002) & (lut <= 1.0)
    v, var = lut[keep], (sigma_codes * slope[keep]) ** 2
    A = np.stack([v, np.ones_like(v)], axis=1) / var[:, None]
    gain, f2 = np.linalg.lstsq(A, np.ones_like(v), rcond=None)[0]
    return float(max(gain, 0.0)), float(np.sqrt(max(f2, 0.0)))


__all__ = ["CHROMA_EPS", "LOSSLESS_CODECS", "SITINGS", "chroma_repeated", "chroma_siting",
           "code_noise", "is_lossy", "restore_chroma"]

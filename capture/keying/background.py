"""Per-camera background models for keying: from empty-studio plates, or estimated from the take.

A :class:`BackgroundModel` is the screen's linear colour at every pixel (smoothed: the screen's
light and paint vary slowly, sensor noise does not) plus a sensor-noise model
``var = gain * value + floor**2`` (linear units) fitted to the plate's own residuals.

Without plates (:func:`estimate_background`): the screen's chroma is first modelled as a smooth
function of the pixel position (a quadratic in (u, v) of ``R/G`` and ``B/G``) fitted to clearly
green pixels; a pixel of a frame counts as screen when its chroma is close to that model and
it is not next to a pixel that is not; the model's colour is the per-pixel median over the
frames in which the pixel was screen. Pixels the subject covered in every frame are filled in
by harmonic interpolation from their surroundings. Shadows only scale the colour, which the
key's chroma is blind to (the key estimates a local shadow factor), and the median over a
moving subject's frames rarely sees them.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from capture.keying.matte import (
    KeyConfig,
    area_mean,
    chroma_distance,
    dilate,
    gaussian,
    linear_gain,
)
from capture.keying.sensor import cfa_channel_map, prepare_frame
from rig.errors import ConfigError, FileFormatError, ShapeError
from rig.fileio import atomic_path
from rig.formats.arrays import ArraySpec, read_npz

DEFAULT_NOISE = (1.0 / 8000.0, 6.0 / 8000.0)
"""(gain, floor) used when a plate cannot tell: 8000 e- full well, 6 e- read noise."""


@dataclass
class BackgroundModel:
    """One camera's background for the key. H, W: the camera's image size."""

    camera: str
    linear: np.ndarray
    """(H, W, 3) float32 linear RGB of the screen (smoothed)."""
    noise: tuple[float, float] = DEFAULT_NOISE
    """(gain, floor): sensor noise variance ``gain * value + floor**2`` in linear units."""
    source: str = "plates"
    """'plates' (empty-studio frames) or 'estimated' (from the take itself)."""
    n_frames: int = 1
    """Frames the model was built from."""
    coverage: float = 1.0
    """Fraction of pixels seen as screen in at least one frame (1 for plates)."""
    cfa: str | None = None
    """Bayer pattern behind the camera's RGB (raw input, or detected bilinear demosaic)."""
    coding_error: float = 0.0
    """The codec's error (8-bit codes) included in :attr:`noise` (``studio key
    --codec-noise``; :func:`capture.keying.codec.code_noise`)."""
    chroma_siting: str | None = None
    """Where the chroma samples of the video the model was built from sit (``studio key
    --chroma-siting``; :func:`capture.keying.codec.chroma_siting`); None for other input."""
    shift_px: tuple[float, float] = (0.0, 0.0)
    """How far the plates were moved to match the take (``studio key``'s registration,
    :func:`register_plates`; (0, 0): not moved)."""
    _lowres: dict = field(default_factory=dict, repr=False, compare=False)

    def lowres(self, factor: int) -> np.ndarray:
        """(H // factor, W // factor, 3) float32 area-downscaled :attr:`linear` (cached)."""
        if factor <= 1:
            return self.linear
        if factor not in self._lowres:
            self._lowres[factor] = area_mean(self.linear, factor)
        return self._lowres[factor]

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.linear.shape[1], self.linear.shape[0]


@dataclass(frozen=True)
class BackgroundConfig:
    """How background models are built."""

    smooth_sigma_px: float = 2.0
    """Gaussian smoothing of the plate (removes its sensor noise)."""
    max_frames: int = 40
    """Estimation: at most this many frames, evenly spread over the take."""
    screen_chroma: float = 0.05
    """Estimation: chroma distance to the smooth screen model below which a pixel is screen."""
    guard_px: int = 1
    """Estimation: pixels this close to a non-screen pixel are not used (edges, demosaicing)."""
    min_green_excess: float = 0.3
    """Estimation: (G - max(R, B)) / G above which a pixel seeds the smooth chroma model."""
    plate_outlier_sigma: float = 5.0
    """Three or more plates: a plate's pixel further than this many noise sigmas (per channel,
    root mean square over the three) from the plates' median is not the empty studio
    (:func:`robust_plate_mean`)."""
    plate_outlier_grow_px: int = 2
    """... and neither are its neighbours this close (the blurred edge of what was there)."""
    detail_sigma: float = 5.0
    """Plates: where their mean leaves its smoothed self by more than this many noise sigmas
    (root mean square over the channels) the screen has detail the model keeps unsmoothed
    (:func:`keep_detail`)."""
    detail_grow_px: int = 2
    """... and so do its neighbours this close (the blurred edge of the detail)."""


# ------------------------------------------------------------------------------ noise model
def fit_noise(plate_lin: np.ndarray, smooth_lin: np.ndarray, cfa: str | None,
              where: np.ndarray | None = None) -> tuple[float, float]:
    """(gain, floor) of ``var = gain * value + floor**2`` from one plate's residuals (H, W, 3)
    against its smoothed self (measured channels only when a CFA is known; only pixels where
    ``where`` (H, W) is True when given)."""
    resid = plate_lin - smooth_lin
    h, w = resid.shape[:2]
    if cfa is not None:
        idx = cfa_channel_map(h, w, cfa)[..., None] == np.arange(3)[None, None, :]
    else:
        idx = np.ones((h, w, 3), bool)
    if where is not None:
        idx = idx & where[..., None]
    values, res = smooth_lin[idx], resid[idx]
    if values.size < 1000:
        return DEFAULT_NOISE
    edges = np.quantile(values, np.linspace(0.0, 1.0, 17))
    xs, vs = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (values >= lo) & (values <= hi)
        if sel.sum() < 200:
            continue
        r = res[sel]
        mad = np.median(np.abs(r - np.median(r)))
        xs.append(float(np.mean(values[sel])))
        vs.append(float((1.4826 * mad) ** 2))
    if len(xs) < 3:
        return DEFAULT_NOISE
    A = np.stack([np.asarray(xs), np.ones(len(xs))], axis=1)
    gain, f2 = np.linalg.lstsq(A, np.asarray(vs), rcond=None)[0]
    gain = float(max(gain, 1e-7))
    floor = float(np.sqrt(max(f2, 1e-10)))
    # a smoothed plate leaves a little of its own noise in the residual: never go below 1/4
    # of the default model, which keeps the matte's weights sane on odd input
    return max(gain, DEFAULT_NOISE[0] / 4), max(floor, DEFAULT_NOISE[1] / 4)


def _linear_frames(camera: str, frames: Iterable[np.ndarray], key: KeyConfig,
                   raw_pattern: str | None, what: str) -> tuple[list[np.ndarray], str | None]:
    """Each of ``frames`` ((H, W, 3) RGB or (H, W) Bayer) in linear RGB (H, W, 3), and the CFA
    behind them (the last frame's); ``what`` names them in the error when sizes differ."""
    lins: list[np.ndarray] = []
    cfa = None
    for f in frames:
        lin, cfa = prepare_frame(f, key, raw_pattern)
        if lins and lin.shape != lins[0].shape:
            raise ShapeError(f"camera {camera!r}: {what} differ in size")
        lins.append(lin)
    return lins, cfa


# ---------------------------------------------------------------------------- from plates
def robust_plate_mean(lins: Sequence[np.ndarray], cfa: str | None, key: KeyConfig,
                      cfg: BackgroundConfig) -> tuple[np.ndarray, np.ndarray]:
    """(the mean (H, W, 3) of three or more linear plates (H, W, 3) without what is not the
    empty studio in them, the plate most like the others, for the noise fit).

    Each plate is first brought to the per-pixel median's white balance and exposure
    (:func:`capture.keying.matte.screen_gains`: a plate video's automatic modes still
    settling); then a plate's pixel more than ``plate_outlier_sigma`` noise sigmas (over the
    three channels) from the median, grown by ``plate_outlier_grow_px``, is left out of the
    mean there: someone walking out of the volume in the first frames of a plate video, a
    door, a flicker. Where every plate is left out the median stands."""
    stack = np.stack([np.asarray(x, np.float32) for x in lins])  # (n, H, W, 3)
    med = np.median(stack, axis=0)
    k = int(np.argmin([np.mean(np.abs(x - med)) for x in stack]))
    noise = fit_noise(stack[k], gaussian(med, cfg.smooth_sigma_px), cfa)
    for i in range(len(stack)):
        g = linear_gain(stack[i], med, noise, key)
        if g is not None:
            stack[i] /= g
    med = np.median(stack, axis=0)
    var = noise[0] * np.maximum(gaussian(med, cfg.smooth_sigma_px), 0.0) + noise[1] ** 2
    kernel = np.ones((2 * cfg.plate_outlier_grow_px + 1,) * 2, np.uint8)
    keep = np.empty(stack.shape[:3], bool)
    for i in range(len(stack)):
        z2 = np.sum((stack[i] - med) ** 2 / var, axis=-1)
        bad = (z2 > 3.0 * cfg.plate_outlier_sigma ** 2).astype(np.uint8)
        keep[i] = cv2.dilate(bad, kernel) == 0
    count = keep.sum(axis=0)
    total = np.einsum("nhw,nhwc->hwc", keep.astype(np.float32), stack)
    mean = np.where(count[..., None] > 0, total / np.maximum(count, 1)[..., None], med)
    return mean.astype(np.float32), stack[k]


def background_from_plates(camera: str, plates: Sequence[np.ndarray], key: KeyConfig | None = None,
                           config: BackgroundConfig | None = None,
                           raw_pattern: str | None = None) -> BackgroundModel:
    """The background model of ``camera`` from empty-studio frames (each (H, W, 3) RGB or an
    (H, W) Bayer mosaic)."""
    key = key or KeyConfig()
    cfg = config or BackgroundConfig()
    if not plates:
        raise ConfigError(f"camera {camera!r}: no background plates")
    lins, cfa = _linear_frames(camera, plates, key, raw_pattern, "background plates")
    if len(lins) >= 3:
        mean, typical = robust_plate_mean(lins, cfa, key, cfg)
    else:
        mean = np.asarray(np.mean(lins, axis=0, dtype=np.float32)) if len(lins) > 1 else lins[0]
        typical = lins[0]
    smooth = gaussian(mean, cfg.smooth_sigma_px)
    noise = fit_noise(typical, smooth, cfa)
    model = keep_detail(mean, smooth, noise, len(lins), cfg)
    return BackgroundModel(camera=camera, linear=model, noise=noise,
                           source="plates", n_frames=len(lins), cfa=cfa)


def detail_mask(mean: np.ndarray, smooth: np.ndarray, noise: tuple[float, float], n: int,
                cfg: BackgroundConfig) -> np.ndarray:
    """(H, W) bool where ``mean`` (H, W, 3; of ``n`` plates, ``noise`` of one) leaves its
    smoothed self ``smooth`` by more than ``cfg.detail_sigma`` noise sigmas (root mean square
    over the channels): the screen's own detail (:func:`keep_detail`, :func:`register_plates`)."""
    var = (noise[0] * np.maximum(smooth, 0.0) + noise[1] ** 2) / max(n, 1)
    return np.sum((mean - smooth) ** 2 / var, axis=-1) > 3.0 * cfg.detail_sigma ** 2


def keep_detail(mean: np.ndarray, smooth: np.ndarray, noise: tuple[float, float], n: int,
                cfg: BackgroundConfig) -> np.ndarray:
    """(H, W, 3) float32 the plates' model: their ``mean`` (H, W, 3) of ``n`` plates smoothed
    (``smooth``, its sensor noise averaged away) where the screen is smooth, and the mean
    itself where it holds what the smoothing would blur (tracking marks, tape, seams,
    creases, a light stand's edge): where it leaves the smoothed mean by more than
    ``detail_sigma`` noise sigmas (root mean square over the channels; ``noise`` of one plate,
    divided by ``n``), grown by ``detail_grow_px`` and feathered over a pixel. Else such a
    mark, sharp in every frame, is keyed as foreground against its blurred self."""
    detail = detail_mask(mean, smooth, noise, n, cfg).astype(np.uint8)
    if not detail.any():
        return smooth.astype(np.float32)
    size = 2 * cfg.detail_grow_px + 1
    grown = cv2.dilate(detail, np.ones((size, size), np.uint8)).astype(np.float32)
    w = np.clip(gaussian(grown, 1.0) * 2.0, 0.0, 1.0)[..., None]
    return (smooth + w * (mean - smooth)).astype(np.float32)


# ------------------------------------------------------------------------------ estimated
def _quadratic_design(h: int, w: int, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    u = (xs.astype(np.float64) - w / 2) / w
    v = (ys.astype(np.float64) - h / 2) / h
    return np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=-1)


def smooth_screen_chroma(lin: np.ndarray, min_green_excess: float) -> np.ndarray:
    """(H, W, 3) a colour whose chroma is the screen's, modelled as quadratic in the pixel
    position, fitted to clearly green pixels of ``lin`` (H, W, 3) (robust: refit on inliers)."""
    h, w = lin.shape[:2]
    step = max(1, min(h, w) // 128)
    sub = lin[::step, ::step]
    g = sub[..., 1]
    excess = (g - np.maximum(sub[..., 0], sub[..., 2])) / np.maximum(g, 1e-6)
    sel = (excess > min_green_excess) & (g > 0.01)
    if sel.sum() < 50:
        raise ConfigError("no green screen found in the frames: cannot estimate a background; "
                          "record empty-studio plates or check the tone curve")
    ys, xs = np.nonzero(sel)
    A = _quadratic_design(h, w, ys * step, xs * step)
    targets = np.stack([sub[..., 0][sel] / g[sel], sub[..., 2][sel] / g[sel]], axis=-1)
    coef = np.linalg.lstsq(A, targets, rcond=None)[0]
    for _ in range(2):
        resid = np.linalg.norm(A @ coef - targets, axis=-1)
        inl = resid < max(3.0 * np.median(resid), 1e-3)
        coef = np.linalg.lstsq(A[inl], targets[inl], rcond=None)[0]
    yy, xx = np.mgrid[0:h, 0:w]
    k = (_quadratic_design(h, w, yy.ravel(), xx.ravel()) @ coef).reshape(h, w, 2)
    out = np.ones((h, w, 3), np.float32)
    out[..., 0], out[..., 2] = k[..., 0], k[..., 1]
    return out


def fill_unseen(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill ``values`` (H, W, 3) where ``valid`` (H, W) is False with the harmonic
    interpolation of the seen pixels around each hole (Laplace's equation with the seen
    values as boundary; the image border reflects). A harmonic fill continues linear
    brightness gradients (the cove between floor and wall) exactly, where averaging over a
    neighbourhood would pull in the brightness of far-away screen, and stays within the
    range of its boundary values."""
    if valid.all():
        return values
    if not valid.any():
        raise ConfigError("the subject covered every pixel in every frame: no screen seen")
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    h, w = valid.shape
    ys, xs = np.nonzero(~valid)
    n = ys.size
    index = np.full((h, w), -1, np.int64)
    index[ys, xs] = np.arange(n)
    rows, cols, vals = [np.arange(n)], [np.arange(n)], []
    diag = np.zeros(n)
    rhs = np.zeros((n, 3))
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        ny, nx = ys + dy, xs + dx
        inside = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
        diag += inside
        ny, nx, k = ny[inside], nx[inside], np.flatnonzero(inside)
        unknown = index[ny, nx] >= 0
        rows.append(k[unknown])
        cols.append(index[ny[unknown], nx[unknown]])
        rhs[k[~unknown]] += values[ny[~unknown], nx[~unknown]]
    vals = [diag] + [-np.ones(r.size) for r in rows[1:]]
    A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n, n))
    out = values.copy()
    out[ys, xs] = splu(A).solve(rhs).astype(np.float32)
    return out


def estimate_background(camera: str, frames: Iterable[np.ndarray], key: KeyConfig | None = None,
                        config: BackgroundConfig | None = None,
                        raw_pattern: str | None = None) -> BackgroundModel:
    """A background model of ``camera`` from frames of the take (the subject moving in them).

    Args:
        frames: (H, W, 3) RGB or (H, W) Bayer frames; use frames spread over the take.
    """
    key = key or KeyConfig()
    cfg = config or BackgroundConfig()
    lins, cfa = _linear_frames(camera, frames, key, raw_pattern, "frames")
    if not lins:
        raise ConfigError(f"camera {camera!r}: no frames to estimate a background from")
    stack = np.stack(lins)  # (F, H, W, 3)
    smooth, screen, seen = _screen_median(stack, key, cfg)
    # the noise model from the first frame's screen pixels
    noise = _fit_noise_masked(lins[0], screen[0], cfa, cfg.smooth_sigma_px)
    # frames of another white balance or exposure: each brought to the first estimate's screen
    gains = [linear_gain(x, smooth, noise, key) for x in stack]
    if any(g is not None for g in gains):
        for i, g in enumerate(gains):
            if g is not None:
                stack[i] /= g
        smooth, screen, seen = _screen_median(stack, key, cfg)
        # the first frame as it was (the keyer rescales the model, not the frame), on the
        # screen the rebalanced frames agree on
        noise = _fit_noise_masked(lins[0], screen[0], cfa, cfg.smooth_sigma_px)
    return BackgroundModel(camera=camera, linear=smooth.astype(np.float32), noise=noise,
                           source="estimated", n_frames=len(lins),
                           coverage=float(seen.mean()), cfa=cfa)


def _screen_median(stack: np.ndarray, key: KeyConfig, cfg: BackgroundConfig
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(the smoothed screen (H, W, 3), per frame where it saw the screen (F, H, W), where any
    frame did (H, W)) of linear frames ``stack`` (F, H, W, 3): :func:`estimate_background`'s
    per-pixel median over the frames whose pixel is screen, the unseen filled in."""
    model = smooth_screen_chroma(np.median(stack, axis=0), cfg.min_green_excess)
    screen = np.zeros(stack.shape[:3], bool)
    for i, lin in enumerate(stack):
        d = chroma_distance(lin, model, key.eps)
        screen[i] = ~dilate(d > cfg.screen_chroma, cfg.guard_px)
    # per-pixel median over the frames that saw the screen (NaN elsewhere)
    masked = np.where(screen[..., None], stack, np.nan)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(masked, axis=0).astype(np.float32)
    seen = np.asarray(screen.any(axis=0))  # (H, W)
    med = np.where(seen[..., None], med, 0.0).astype(np.float32)
    return gaussian(fill_unseen(med, seen), cfg.smooth_sigma_px), screen, seen


def _fit_noise_masked(lin: np.ndarray, screen: np.ndarray, cfa: str | None, sigma: float
                      ) -> tuple[float, float]:
    """The noise model from one frame's screen pixels (away from the subject) against the
    frame's own smoothed self, as for a plate (a temporal model would add moving shadows)."""
    guard = cv2.erode(screen.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    if guard.sum() < 1000:
        return DEFAULT_NOISE
    return fit_noise(lin, gaussian(lin, sigma), cfa, where=guard)


# ------------------------------------------------------------------------------- storage
REGISTER_HIGHPASS_PX = 6.0
""":func:`register_plates` looks at structure finer than this (the screen's marks, tape and
seams move with the scene; a lens's vignetting stays with the sensor)."""
REGISTER_MAX_SE_PX = 0.05
""":func:`register_plates` gives a shift only where the screen's structure pins it down to
this standard error (px) in both directions."""
REGISTER_MIN_PX = 0.25
""":func:`register_plates` gives no shift below this (px)."""
REGISTER_MIN_DETAIL_PX = 50
""":func:`register_plates` needs this many pixels of detail in the plates' model."""
REGISTER_REACH_PX = 6
""":func:`register_plates` looks for shifts up to about this far (px)."""


def register_plates(model: BackgroundModel, frames: Sequence[np.ndarray], key: KeyConfig,
                    raw_pattern: str | None = None, levels: int = 3, rounds: int = 6
                    ) -> tuple[float, float] | None:
    """The shift ``(dx, dy)`` (px) of the take's image against the plates' model (a camera
    bumped, or its mount settled, after the plates were shot: the scene moved on the sensor),
    such that the frames ``frames`` ((H, W, 3) RGB or (H, W) Bayer, spread over the take) show
    the screen at ``model(x + dx, y + dy)``; None where the plates hold too little detail to
    tell one (a smooth screen, where a small shift hardly matters: fewer than
    :data:`REGISTER_MIN_DETAIL_PX` pixels that :func:`keep_detail` kept) or the shift is below
    :data:`REGISTER_MIN_PX`.

    Lucas-Kanade for one translation shared by all frames, coarse to fine over ``levels``
    halvings, within :data:`REGISTER_REACH_PX` of the plates' detail (marks, tape, seams:
    what moves with the scene; not the vignetting, which stays with the sensor, nor the
    edges of the subject's shadows), on the log of green high-passed at
    :data:`REGISTER_HIGHPASS_PX`, each frame with its own offset (exposure); Tukey weights
    at 4.685 robust sigmas of the residual leave the subject, its shadows and spill out. The shift is taken when its
    standard error (from the weighted normal equations, the residual's variance inflated by
    the smoothing's correlation) is below :data:`REGISTER_MAX_SE_PX` in both directions."""
    lins, _ = _linear_frames(model.camera, frames, key, raw_pattern, "frames")
    cfg = BackgroundConfig()
    # where the plates hold detail (keep_detail kept it), grown by the shifts looked for
    detail = detail_mask(model.linear, gaussian(model.linear, cfg.smooth_sigma_px), model.noise,
                         1, cfg)
    if not lins or detail.sum() < REGISTER_MIN_DETAIL_PX:
        return None
    grow = 2 * REGISTER_REACH_PX + 1
    support0 = cv2.dilate(detail.astype(np.uint8), np.ones((grow, grow), np.uint8)) > 0

    def structure(lin: np.ndarray) -> np.ndarray:
        g = np.log(np.maximum(lin[..., 1], 1e-4)).astype(np.float32)
        g = gaussian(g, 1.0)
        return (g - gaussian(g, REGISTER_HIGHPASS_PX)).astype(np.float32)

    ref0 = structure(model.linear)
    takes0 = [structure(x) for x in lins]
    d = np.zeros(2)
    cov = None
    for level in reversed(range(levels)):
        f = 2 ** level
        ref = area_mean(ref0, f) if f > 1 else ref0
        takes = [area_mean(t, f) if f > 1 else t for t in takes0]
        h, w = ref.shape
        border = np.zeros((h, w), bool)
        m = max(2, int(np.ceil(8 / f)))
        border[m:h - m, m:w - m] = True
        border &= (area_mean(support0.astype(np.float32), f) > 0) if f > 1 else support0
        for _ in range(rounds):
            warp = np.array([[1, 0, d[0] / f], [0, 1, d[1] / f]], np.float32)
            moved = cv2.warpAffine(ref, warp, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                   borderMode=cv2.BORDER_REFLECT_101)
            gx = cv2.Sobel(moved, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
            gy = cv2.Sobel(moved, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)
            A = np.zeros((2, 2))
            b = np.zeros(2)
            r2w, wsum = 0.0, 0.0
            for t in takes:
                r = t - moved
                r = r - np.median(r[border])
                scale = 1.4826 * np.median(np.abs(r[border])) + 1e-9
                u = r / (4.685 * scale)
                wt = np.where(border & (np.abs(u) < 1), (1 - u * u) ** 2, 0.0).astype(np.float32)
                A += [[np.sum(wt * gx * gx), np.sum(wt * gx * gy)],
                      [np.sum(wt * gx * gy), np.sum(wt * gy * gy)]]
                b += [np.sum(wt * gx * r), np.sum(wt * gy * r)]
                r2w += float(np.sum(wt * r * r))
                wsum += float(np.sum(wt))
            if np.linalg.det(A) <= 1e-12 * max(np.trace(A), 1e-30) ** 2:
                return None
            step = np.linalg.solve(A, b) * f
            d = d + step
            # residual variance per pixel, times the pixels its smoothing correlates
            cov = np.linalg.inv(A) * (r2w / max(wsum, 1.0)) * (2 * np.pi) * f * f
            if np.abs(step).max() < 0.01:
                break
    if cov is None or np.sqrt(np.diag(cov)).max() > REGISTER_MAX_SE_PX \
            or np.hypot(*d) < REGISTER_MIN_PX:
        return None
    return float(d[0]), float(d[1])


def shifted_model(model: BackgroundModel, shift: tuple[float, float]) -> BackgroundModel:
    """``model`` with its screen moved by ``shift`` (dx, dy) px (:func:`register_plates`):
    ``linear`` at x is the old one at ``x + shift`` (bilinear; the border repeated)."""
    h, w = model.linear.shape[:2]
    warp = np.array([[1, 0, shift[0]], [0, 1, shift[1]]], np.float32)
    moved = cv2.warpAffine(model.linear, warp, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                           borderMode=cv2.BORDER_REPLICATE)
    return replace(model, linear=moved.astype(np.float32), shift_px=(float(shift[0]),
                                                                      float(shift[1])),
                   _lowres={})


def save_background(model: BackgroundModel, path: str | Path) -> None:
    """Write ``model`` to an ``.npz`` file atomically (linear colour as float16)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, format=np.array("studio-key-background/1"), camera=np.array(model.camera),
                     linear=model.linear.astype(np.float16), noise=np.asarray(model.noise),
                     source=np.array(model.source), n_frames=np.int64(model.n_frames),
                     coverage=np.float64(model.coverage), cfa=np.array(model.cfa or ""),
                     coding_error=np.float64(model.coding_error),
                     chroma_siting=np.array(model.chroma_siting or ""),
                     shift_px=np.asarray(model.shift_px, np.float64))


def load_background(path: str | Path) -> BackgroundModel:
    """Read a model written by :func:`save_background`."""
    path = Path(path)
    text = ArraySpec((), kind="U")
    z = read_npz(path, {"format": text, "camera": text,
                        "linear": ArraySpec((None, None, 3), kind="f", finite=True),
                        "noise": ArraySpec((2,), kind="f", finite=True), "source": text,
                        "n_frames": ArraySpec((), kind="iu"),
                        "coverage": ArraySpec((), kind="f", finite=True), "cfa": text},
                 {"coding_error": ArraySpec((), kind="f", finite=True), "chroma_siting": text,
                  "shift_px": ArraySpec((2,), kind="f", finite=True)},
                 expected="a keying background model written by `studio key`")
    if str(z["format"]) != "studio-key-background/1":
        raise FileFormatError(path, "not a keying background model", field="format")
    shift = z.get("shift_px", (0.0, 0.0))
    return BackgroundModel(camera=str(z["camera"]), linear=z["linear"].astype(np.float32),
                           noise=(float(z["noise"][0]), float(z["noise"][1])),
                           source=str(z["source"]), n_frames=int(z["n_frames"]),
                           coverage=float(z["coverage"]), cfa=str(z["cfa"]) or None,
                           coding_error=float(z.get("coding_error", 0.0)),
                           chroma_siting=str(z.get("chroma_siting", "")) or None,
                           shift_px=(float(shift[0]), float(shift[1])))


__all__ = ["BackgroundConfig", "BackgroundModel", "background_from_plates",
           "estimate_background", "fit_noise", "load_background", "register_plates",
           "save_background", "shifted_model"]

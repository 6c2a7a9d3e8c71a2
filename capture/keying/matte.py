"""Chroma keying against a per-camera background model: soft matte, mask, spill suppression.

The key works in linear light (the 8-bit input is linearised through its tone curve first,
and the channels a demosaic interpolated are known: :mod:`capture.keying.sensor`),
where a shadow on the screen scales all three channels by one factor ``s`` and green spill on
the subject adds light of the screen's colour. The steps (docs/keying.md has the reasons):

1. **Where to look**: the frame downscaled to about 256 px (noise averaged away) against the
   downscaled background gives the subject's box; everything below runs inside it.
2. **Plate test** (``plate_test``): the 3x3 mean of the pixel against its background
   ``b``: ``s = p.b / b.b`` (brightness along the background's colour) and ``D``, the
   distance of ``p`` from the line ``s b`` in noise sigmas. ``D > plate_fg_sigma`` (or, against
   a plate, ``s > plate_bright``) is foreground whatever the chroma (near-black clothing, a
   screen-green garment in more light); ``D < plate_bg_sigma`` and not brighter is shadow
   (background), however dark. It raises or lowers the chroma distance below (both regions
   eroded by a pixel: the edge is the matte's).
3. **Coarse key**: the chroma distance to the background model
   ``d = |(R - kR G, B - kB G)| / (R + G + B + eps)`` with ``kR = Rb / Gb``,
   ``kB = Bb / Gb`` of the background at that pixel. The numerator vanishes for any multiple
   of the background colour, so shadows (any ``s``) and added screen-coloured spill leave it
   unchanged; ``d`` is near 0 on the screen and large on a subject that is not green, but it
   is not linear in coverage (a pixel 30 % covered by skin already has a large ``d``).
   Behind a Bayer sensor each pixel measured one channel and got the other two from its
   neighbours, across the silhouette where it matters: the coarse boundary is **peeled**
   where the measured channel agrees with the (shadow-scaled) background within
   ``peel_sigma`` noise sigmas.
4. **Matte in the uncertain band** around the coarse boundary: least squares for the
   coverage ``a`` in ``p = alpha F + (1 - a) s b`` over the channels of the pixel and its 3x3
   neighbours, weighted by noise and by whether the channel was measured; ``alpha``, the
   foreground's share, is pulled towards ``a`` by ``brightness_prior`` but left free, so a
   foreground darker or brighter at its edge than ``F`` (grazing shading, the shaded side of
   a limb) is counted by how much of the background is left (:func:`unmix_coverage`; the
   colour filter array is that of raw input, or detected in RGB made by bilinear
   demosaicing, as OpenCV's and this suite's recorder make it). ``F`` is the local
   foreground colour (normalised convolution over the sure foreground, spill included),
   ``s`` the local shadow factor (the same over the sure background). A pixel that leaves
   the background (measured channel, or three of its four neighbours), misses the mixing
   line through ``F`` by ``offline_sigma`` and is darker than
   both the background and ``F`` (no mix of the two is) is a **spill-lit** dark surface
   (undersides of arms and hands lit by the green floor) and foreground. For point-sampled
   colour (``step_ratio`` > 0; the studio sessions of the simulator) a **sharp edge** (the
   contrast to the background halves within one pixel outwards) takes the contrast relative
   to the strongest neighbour as a lower bound of the coverage, and the spill-lit rule holds
   there too; on area-sampled edges (real optics) this pulls the edge out by about a pixel,
   so it is off by default.
   With the width of the motion smear (:mod:`capture.keying.motion`, measured against the
   neighbouring frames), the coarse key less deep than the smear joins the band, strong
   chroma or not, and is unmixed against the colour furthest from the background's colour
   line along the inward normal within the smear's reach (the most covered pixel of the
   smear: a limb smeared across its whole width has no sure foreground at all).
5. **Clean-up** of ``alpha > 0.5`` (the soft matte's 0.5 level is the mask edge):
   connected components smaller than ``min_area_frac`` of the image or without a
   sure-foreground core are dropped (sensor noise); components with a core are kept however
   far from the body they are (a hand); holes smaller than ``max_hole_frac`` are filled
   unless they are mostly clean screen (a real gap between an arm and the body).

Shapes: H, W image rows and columns; images are RGB (never BGR).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np

from capture.keying.motion import outward_normal
from capture.keying.sensor import (
    CFA_PATTERNS,
    as_rgb,
    channel_weights,
    linear_to_tone,
    linearize,
    resolve_cfa,
)
from rig.errors import ConfigError, ShapeError

if TYPE_CHECKING:
    from capture.keying.background import BackgroundModel


@dataclass(frozen=True)
class KeyConfig:
    """Parameters of the chroma key. Distances are in pixels of the image being keyed."""

    tone: Literal["srgb", "gamma", "linear"] = "srgb"
    """Tone curve of the input: how 8-bit (or 16-bit) codes are linearised."""
    gamma: float = 2.2
    """Exponent of the ``gamma`` tone curve."""
    cfa: Literal["auto", "none", "RGGB", "BGGR", "GRBG", "GBRG"] = "auto"
    """Colour filter array behind RGB input. ``auto``: detect a bilinear demosaic (else none);
    ``none``: all channels measured. Raw mosaics always use their own pattern."""
    chroma_key: float = 0.06
    """Chroma distance above which a pixel is in the coarse foreground."""
    chroma_bg: float = 0.035
    """Chroma distance below which a pixel may serve as sure background."""
    chroma_fg: float = 0.12
    """Chroma distance above which a pixel may serve as sure foreground."""
    core_erode_px: int = 1
    """Sure foreground lies at least this far inside the coarse key."""
    bg_clear_px: int = 2
    """Sure background (the shadow factor's samples, never in the band) lies more than this
    many pixels outside the coarse key. A spill-lit rim (a dark underside lit by the screen's
    bounce, a surface catching the screen at grazing angles) has the screen's chroma and can
    miss the coarse key by a pixel or two; counted as sure background it is keyed out and
    darkens the shadow factor of the edge next to it. Measured with the motion key (docs/keying.md,
    "Motion blur"): 1 px (with ``shadow_sigma_px`` 4, the old default) 0.9894 mean IoU on the
    hard-case take and 0.9799 at 384 px; 2 px with 4 px 0.9898 and 0.9795, keying twice the
    contact shadows' pixels as foreground; 2 px with 2 px 0.9896 and 0.9801."""
    peel_px: int = 2
    """Coarse-boundary pixels peeled where the measured channel agrees with the background."""
    peel_sigma: float = 5.0
    """Agreement: the measured channels within this many noise sigmas of the background."""
    band_px: int = 3
    """Half width of the uncertain band around the coarse boundary where the matte is solved."""
    fg_sigma_px: float = 1.0
    """Gaussian scale of the local foreground colour estimate."""
    fg_far_sigma_px: float = 3.0
    """Fallback scale where no sure foreground lies within a few ``fg_sigma_px``."""
    shadow_sigma_px: float = 2.0
    """Gaussian scale of the local shadow factor estimate, from the sure background
    ``bg_clear_px`` out: the background nearest the edge says most about its shadow (a
    contact shadow darkens within a few pixels of the feet; 4 px left it too bright there)."""
    interpolated_weight: float = 0.05
    """Weight of demosaiced (interpolated) channels relative to the measured one."""
    step_ratio: float = 0.0
    """A sharp edge: the contrast to the background falls below this ratio one pixel out.
    0 (the default) turns the sharp-edge rule off: made for point-sampled colour, it pulls an
    area-sampled edge out by about a pixel (the contrast it reads includes the demosaic's
    interpolated channels); 0.5 brings it back."""
    step_min_alpha: float = 0.25
    """Sharp-edge coverage is only considered where unmixing gives at least this alpha."""
    bounce_dark_ratio: float = 0.7
    """A band pixel is a dark surface (for ``offline_sigma``) only where its luminance is below
    this fraction of both the background's and the local foreground's."""
    offline_sigma: float = 6.0
    """A band pixel whose measured channel misses the mixing line by more than this many noise
    sigmas, and leaves the background, is foreground (dark, spill-lit surfaces)."""
    min_contrast: float = 2.0
    """Below this foreground/background contrast (noise sigmas over the 3x3 window) the
    matte falls back to the coarse chroma ramp."""
    min_area_frac: float = 2e-5
    """Components smaller than this fraction of the image are dropped (21 px at 1024 x 1024)."""
    core_frac: float = 0.2
    """A kept component needs this fraction of its pixels above ``chroma_fg`` (or an area of
    at least ``10 * min_area_frac``)."""
    max_hole_frac: float = 5e-4
    """Holes smaller than this fraction of the image are filled unless mostly clean screen."""
    eps: float = 0.01
    """Added to the intensity in the chroma distance: tames the noise of dark pixels."""
    plate_test: bool = True
    """Correct the chroma distance by the pixel's distance to its background model in noise
    sigmas (:func:`plate_distance`): far from the plate's colour line is foreground whatever
    the chroma (near-black clothing), on it and darker is shadow (background)."""
    plate_fg_sigma: float = 5.0
    """Off the plate's colour line by more than this many sigmas (3x3 mean): foreground."""
    plate_bg_sigma: float = 3.0
    """On the line within this many sigmas, and not brighter than ``plate_bright``: shadow."""
    plate_bright: float = 1.25
    """Brighter than the plate by this factor along its colour: foreground (a lit garment of
    the screen's own chroma; the screen under the studio's lights never gets brighter)."""
    plate_erode_px: int = 1
    """The plate test's regions are eroded by this much (the 3x3 mean smears the silhouette
    by one pixel)."""
    plate_rel_error: float = 0.02
    """Relative error of the background model's colour, added to the noise (plate smoothing,
    light drift between plate and take)."""
    brightness_prior: float = 1.0
    """Weight of the prior that a band pixel's foreground is as bright as its estimate ``F``
    (relative to the contrast ``|F - s b|^2``; :func:`unmix_coverage`). Large values give the
    one-parameter unmix ``p - s b = a (F - s b)``; on the hard-case take 0.01, 0.1 and 1 gave
    mean IoU 0.9857, 0.9862 and 0.9865 against 0.9860 for the one-parameter unmix
    (docs/keying.md)."""
    smear_margin_px: int = 2
    """With a motion smear (:func:`solve_matte`'s ``smear``): ``F`` of a smeared pixel is
    searched up to this far beyond the smear along the inward normal (its last pixels are
    mixed too)."""
    smear_brightness_prior: float = 0.03
    """:attr:`brightness_prior` of the smeared pixels, unmixed against the background model
    itself: across a smear the limb's shading changes (0.03, 0.1 and 0.3 gave 0.9889,
    0.9887 and 0.9882)."""
    smear_normal_sigma_px: float = 2.0
    """Smoothing of the coarse key's signed distance whose gradient gives the inward normal
    along which a smeared pixel's ``F`` is searched."""
    balance: bool = True
    """Re-measure the screen's colour in every frame (:func:`screen_gains`): the background
    model scaled per channel by the ratio of the frame's screen to it, so that a white
    balance or exposure that changed between the plate and the take (a webcam's automatic
    modes, a light warming up) is not keyed as foreground."""
    balance_window: float = 0.03
    """Half-width (natural log of the ratio, about 3 %) of the cluster of screen pixels
    :func:`screen_gains` averages."""
    balance_min_frac: float = 0.1
    """:func:`screen_gains` needs at least this fraction of the frame in the screen's cluster
    (else the frame keeps the model's colour)."""

    def __post_init__(self) -> None:
        if self.tone not in ("srgb", "gamma", "linear"):
            raise ConfigError(f"tone must be srgb, gamma or linear, got {self.tone!r}")
        if self.cfa not in ("auto", "none", *CFA_PATTERNS):
            raise ConfigError(f"cfa must be auto, none or one of {CFA_PATTERNS}, got {self.cfa!r}")
        if not 0 < self.chroma_bg < self.chroma_key < self.chroma_fg:
            raise ConfigError("need 0 < chroma_bg < chroma_key < chroma_fg, got "
                              f"{self.chroma_bg}, {self.chroma_key}, {self.chroma_fg}")
        if self.band_px < 1 or self.core_erode_px < 0 or self.bg_clear_px < 0:
            raise ConfigError("band_px must be >= 1, core_erode_px and bg_clear_px >= 0, got "
                              f"{self.band_px}, {self.core_erode_px}, {self.bg_clear_px}")
        if not (self.brightness_prior > 0 and self.smear_brightness_prior > 0):
            raise ConfigError("brightness_prior and smear_brightness_prior must be > 0, got "
                              f"{self.brightness_prior}, {self.smear_brightness_prior}")


@dataclass
class KeyResult:
    """One keyed frame."""

    alpha: np.ndarray
    """(H, W) float32 soft matte in [0, 1] (foreground coverage)."""
    mask: np.ndarray
    """(H, W) bool cleaned-up foreground mask."""
    box: tuple[slice, slice] | None = None
    """The rows and columns keyed at full resolution (alpha is 0 outside); None: empty."""
    cfa: str | None = None
    """The colour filter array the matte weighted channels by (None: all measured)."""
    screen_gain: np.ndarray | None = None
    """Per-channel scale of the background model to this frame's screen, (3,) or a field
    (hb, wb, 3) over the frame (:func:`screen_gains`, :func:`gain_image`); None: keyed
    against the model as it is."""



# ------------------------------------------------------------------------------- primitives
def chroma_distance(lin: np.ndarray, bg: np.ndarray, eps: float = 0.01) -> np.ndarray:
    """(H, W) float32 shadow- and spill-invariant chroma distance of linear ``lin`` (H, W, 3)
    to the background colour ``bg`` (H, W, 3) (see the module docstring)."""
    g_b = np.maximum(bg[..., 1], 1e-6)
    k_r, k_b = bg[..., 0] / g_b, bg[..., 2] / g_b
    r, g, b = lin[..., 0], lin[..., 1], lin[..., 2]
    q1 = r - k_r * g
    q2 = b - k_b * g
    return (np.sqrt(q1 * q1 + q2 * q2) / (r + g + b + np.float32(eps))).astype(np.float32)


def _square(radius: int) -> np.ndarray:
    return np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)


def erode(mask: np.ndarray, radius: int) -> np.ndarray:
    """Binary erosion by a (2r+1)^2 square; outside the image counts as neither (no effect)."""
    if radius <= 0:
        return mask.copy()
    return cv2.erode(mask.astype(np.uint8), _square(radius)).astype(bool)


def dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """Binary dilation by a (2r+1)^2 square."""
    if radius <= 0:
        return mask.copy()
    return cv2.dilate(mask.astype(np.uint8), _square(radius)).astype(bool)


def gaussian(image: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur, 4 sigma radius, border reflect-101 (as torch_key replicates)."""
    radius = max(1, int(np.ceil(4 * sigma)))
    k = cv2.getGaussianKernel(2 * radius + 1, sigma, cv2.CV_32F)
    return cv2.sepFilter2D(image, cv2.CV_32F, k, k, borderType=cv2.BORDER_REFLECT_101)


CROSS_KERNEL = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], np.float32)
AGGREGATE_KERNEL = np.array([[0.25, 0.5, 0.25], [0.5, 1.0, 0.5], [0.25, 0.5, 0.25]], np.float32)
"""Neighbourhood of the matte's least squares: the pixel itself counts most."""


def normalized_convolution(values: np.ndarray, weight: np.ndarray, sigma: float
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Weighted Gaussian average of ``values`` (H, W[, C]) over ``weight`` (H, W):
    returns (average, smoothed weight). The average is 0 where the weight is 0."""
    w = weight.astype(np.float32)
    den = gaussian(w, sigma)
    num = gaussian(values * (w[..., None] if values.ndim == 3 else w), sigma)
    inv = np.where(den > 1e-6, 1.0 / np.maximum(den, 1e-6), 0.0).astype(np.float32)
    return num * (inv[..., None] if values.ndim == 3 else inv), den


# ------------------------------------------------------------------------- the plate test
PLATE_NEFF = 4.0
"""Independent samples behind a 3x3 mean of a bilinearly demosaiced channel (at least the
photosites of the sparsest channel it reads): divides the noise variance."""


def plate_distance(lin: np.ndarray, bg: np.ndarray, noise: tuple[float, float],
                   rel_error: float, mean: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(D (H, W), s (H, W)) float32 of the 3x3 mean ``p`` of ``lin`` (H, W, 3) against the 3x3
    mean ``b`` of the background ``bg`` (H, W, 3; the same mean, so that a mark on the screen
    the model holds sharp is compared with itself): ``s = (p . b) / (b . b)`` the brightness
    along the background's colour
    (a shadow's factor) and ``D`` the distance of ``p`` from that line, ``|p - s b|``, in noise
    sigmas (variance ``(gain p + floor^2) / PLATE_NEFF + (rel_error s b)^2`` per channel).
    Unlike the chroma distance no intensity is added to tame dark pixels: the noise model says
    how far a dark pixel may stray. ``mean``: that 3x3 mean where the caller has it."""
    p = mean if mean is not None else cv2.blur(lin, (3, 3), borderType=cv2.BORDER_REFLECT_101)
    bg = cv2.blur(bg, (3, 3), borderType=cv2.BORDER_REFLECT_101)
    s = _rows_dot(p, bg) / (_rows_dot(bg, bg) + np.float32(1e-12))
    sb = s[..., None] * bg
    r = p - sb
    var = (np.float32(noise[0]) * np.maximum(p, 0) + np.float32(noise[1] ** 2)) \
        / np.float32(PLATE_NEFF) + (np.float32(rel_error) * sb) ** 2
    return np.sqrt(np.sum(r * r / var, axis=-1)).astype(np.float32), s.astype(np.float32)


def plate_corrected_distance(d: np.ndarray, lin: np.ndarray, bg: np.ndarray,
                             noise: tuple[float, float], config: KeyConfig,
                             bright_test: bool = True) -> np.ndarray:
    """(H, W) the chroma distance ``d`` (H, W) corrected by the plate test: raised to
    ``chroma_fg`` where the pixel is off the background's colour line by ``plate_fg_sigma``
    or brighter than ``plate_bright`` times the background (foreground whatever its chroma:
    near-black clothing, a screen-green garment in more light than the screen), lowered to 0
    where it is on the line within ``plate_bg_sigma`` and not brighter (shadow: background).
    Both regions are eroded by one pixel first: the 3x3 mean smears the silhouette by one,
    and the edge itself is the matte's to place. ``bright_test`` False (a background estimated
    from the take, which may hold a shadow that stayed for most frames): brightness alone
    never makes foreground."""
    cfg = config
    D, s = plate_distance(lin, bg, noise, cfg.plate_rel_error)
    bright = s > cfg.plate_bright if bright_test else np.zeros(s.shape, bool)
    fg = erode((D > cfg.plate_fg_sigma) | bright, cfg.plate_erode_px)
    shadow = erode((D < cfg.plate_bg_sigma) & ~bright, cfg.plate_erode_px)
    out = np.where(fg, np.maximum(d, np.float32(cfg.chroma_fg * 1.001)), d)
    return np.where(shadow & ~fg, np.float32(0.0), out).astype(np.float32)



def mask_box(mask: np.ndarray, margin: int, scale: int = 1,
             shape: tuple[int, int] | None = None) -> tuple[slice, slice] | None:
    """Bounding box of ``mask`` (in pixels ``scale`` times larger), grown by ``margin``."""
    ys = np.flatnonzero(mask.any(axis=1))
    if ys.size == 0:
        return None
    xs = np.flatnonzero(mask.any(axis=0))
    h, w = shape or mask.shape
    return (slice(max(0, ys[0] * scale - margin), min(h, (ys[-1] + 1) * scale + margin)),
            slice(max(0, xs[0] * scale - margin), min(w, (xs[-1] + 1) * scale + margin)))


def context_margin(config: KeyConfig) -> int:
    """Pixels of context around the uncertain band that the band's estimates depend on."""
    sig = max(config.fg_far_sigma_px, config.shadow_sigma_px)
    return int(np.ceil(4 * sig)) + config.band_px \
        + max(config.core_erode_px, config.bg_clear_px) + 2


def _rows_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(...,) sum over the last axis of ``a * b`` (faster than np.sum(a * b, -1))."""
    return np.einsum("...c,...c->...", a, b)


def unmix_coverage(cc, cb, bb, cr, br, prior: float):
    """Coverage ``a`` (unclipped) of the mix ``p = alpha F + (1 - a) B`` from the (weighted,
    aggregated) dot products of the contrast ``C = F - B``, the background ``B`` and the
    residual ``r = p - B``: ``cc = C.C``, ``cb = C.B``, ``bb = B.B``, ``cr = C.r``,
    ``br = B.r``, arrays of one shape (numpy or torch: only arithmetic is used).

    Least squares for the foreground's share ``alpha`` and the coverage ``a`` (the
    background's share is ``1 - a``) in ``r = alpha F - a B = alpha C + (alpha - a) B``, plus
    ``prior |C|^2 (alpha - a)^2``: ``alpha = a`` is the one-parameter unmix ``r = a C``
    (``a = cr / cc``), which ``prior`` -> infinity gives; a small prior lets the foreground be
    darker or brighter than ``F`` (grazing shading, the shaded side of a smeared limb) and
    counts the coverage by the background that is left. The normal equations' determinant is
    the Gram determinant of ``C`` and ``B`` plus ``prior cc^2``, so ``prior`` > 0 keeps the
    2x2 system regular wherever ``cc > 0`` (a foreground of the background's hue, darker or
    brighter, has only the prior to go on)."""
    b22 = bb + prior * cc
    det = cc * b22 - cb * cb
    return ((b22 + cb) * cr - (cb + cc) * br) / (det + 1e-30)


def solve_matte(lin: np.ndarray, bg: np.ndarray, d: np.ndarray, weights: np.ndarray,
                noise: tuple[float, float], config: KeyConfig,
                smear: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float32 soft matte of linear ``lin`` (H, W, 3) against the background ``bg``
    (H, W, 3) given the chroma distance ``d`` (H, W), per-channel ``weights`` (H, W, 3) and the
    noise model ``(gain, floor)``: var = gain * value + floor**2.

    ``smear`` (H, W), optional: the width in pixels of the motion smear across the edge near
    each pixel (0: none; :mod:`capture.keying.motion` measures it from the neighbouring
    frames). Coarse-key pixels less deep than it plus the band are not sure foreground,
    however strong their chroma: :func:`_smeared_coverage` unmixes them.

    Whole-image steps run on the box; per-pixel steps only on the uncertain band (and its
    3x3 neighbours), which is what makes it fast. :mod:`capture.keying.torch_key` computes
    the same on whole images. The steps: the local shadow factor of the background
    (:func:`_shadow_factor`), the coarse key's boundary peeled where it agrees with the
    background (:func:`_peel`), per-pixel terms on the band (:func:`_band_terms`), unmixing
    (:func:`_unmix`) and the dark, bounce-lit surfaces that are not a mix (:func:`_bounce_lit`).
    """
    cfg = config
    h, w = d.shape
    gain, floor2 = np.float32(noise[0]), np.float32(noise[1] ** 2)
    coarse = d > cfg.chroma_key
    s, bg_core = _shadow_factor(lin, bg, d, coarse, cfg)
    res = _Residuals(lin, bg, s, weights, gain, floor2)
    coarse = _peel(coarse, res, cfg)
    fg_core = erode(coarse, cfg.core_erode_px) & (d > cfg.chroma_fg)
    band = dilate(coarse, cfg.band_px) & ~erode(coarse, cfg.band_px) & ~fg_core \
        & ~(bg_core & ~coarse)
    smeared = smear_fg = None
    if smear is not None and np.any(smear > 0):
        smeared = _smear_region(coarse, smear, cfg)
        fg_core &= ~smeared
        band |= smeared
    alpha = coarse.astype(np.float32)
    alpha[fg_core] = 1.0
    if not band.any():
        return alpha
    if smeared is not None and smear is not None:
        smear_fg = _smear_colour(lin, bg, coarse, smear, smeared, noise, cfg)
    terms = _band_terms(lin, res, band, fg_core, cfg, smear_fg)
    bi = np.flatnonzero(band)
    a, c, c_out = _unmix(terms, bi, d, res, cfg)
    a = np.where(_bounce_lit(terms, bi, a, c, c_out, res, cfg), np.float32(1.0), a)
    if smear_fg is not None:
        sel = np.isin(bi, smear_fg[0])
        a[sel] = _smeared_coverage(terms, bi[sel], res, cfg)
    alpha.reshape(-1)[bi] = a
    return alpha


def _smear_region(coarse: np.ndarray, smear: np.ndarray, cfg: KeyConfig) -> np.ndarray:
    """(H, W) bool: the coarse-key pixels less deep than the smear width ``smear`` (H, W)
    plus the band, and the pixels next to them outside the coarse key where the smear reaches
    (its last mixed pixels, which the chroma of a dark limb does not lift above the key)."""
    depth = cv2.distanceTransform(coarse.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    smeared = coarse & (smear > 0) & (depth <= smear + np.float32(cfg.band_px))
    return smeared | (dilate(smeared, 1) & ~coarse & (smear > 0))


def _smear_colour(lin: np.ndarray, bg: np.ndarray, coarse: np.ndarray, smear: np.ndarray,
                  smeared: np.ndarray, noise: tuple[float, float], cfg: KeyConfig
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """``(idx (n,), F (n, 3))``: the foreground colour of the smeared pixels (flat indices
    ``idx``), the 3x3 mean colour of the coarse-key pixel furthest from the background's
    colour line (the plate test's ``D``: brightness-free, so a shadow is not foreground) on
    the inward normal of the coarse key, up to the smear width plus ``band_px`` and
    ``smear_margin_px`` in. Across a smear the coverage rises inwards to the limb's most
    covered pixels, whose colour is the foreground's; they lie beyond the smear or, where the
    limb is smeared across its whole width, inside it. None where no pixel has a coarse-key
    pixel on its normal."""
    h, w = coarse.shape
    idx = np.flatnonzero(smeared)
    if idx.size == 0:
        return None
    mean = cv2.blur(lin, (3, 3), borderType=cv2.BORDER_REFLECT_101)
    dist, _ = plate_distance(lin, bg, noise, cfg.plate_rel_error, mean)
    dist = np.where(coarse, dist, np.float32(-1.0))
    normal = outward_normal(coarse, cfg.smear_normal_sigma_px).reshape(-1, 2)[idx]
    reach = smear.reshape(-1)[idx] + np.float32(cfg.band_px + cfg.smear_margin_px)
    steps = np.arange(int(np.ceil(reach.max())) + 1, dtype=np.float32)
    y0, x0 = np.divmod(idx, w)
    xs = np.clip(np.rint(x0[:, None] - steps * normal[:, :1]), 0, w - 1).astype(np.int64)
    ys = np.clip(np.rint(y0[:, None] - steps * normal[:, 1:]), 0, h - 1).astype(np.int64)
    along = np.where(steps <= reach[:, None], dist[ys, xs], np.float32(-1.0))
    best = np.argmax(along, axis=1)
    rows = np.arange(idx.size)
    found = along[rows, best] >= 0
    if not found.any():
        return None
    return idx[found], mean[ys[rows, best], xs[rows, best]][found]


def _smeared_coverage(t: _BandTerms, idx: np.ndarray, res: _Residuals, cfg: KeyConfig
                      ) -> np.ndarray:
    """(n,) coverage of the motion-smeared pixels ``idx`` (n,) (flat indices):
    :func:`unmix_coverage` of ``p = alpha F + (1 - a) b`` over the three channels with
    ``smear_brightness_prior``, ``F`` from :func:`_smear_colour`. Against the background
    model itself, not a local shadow factor (that comes from sure background a few pixels
    away, which a wide smear does not have), and with the channels equally weighted (a smear
    is wide and smooth, so the demosaic's interpolated channels are as good as the measured
    one; the weighting is for edges a pixel wide). In float64: the prior is small."""
    b = res.bg[idx].astype(np.float64)
    f = t.fg_col[t.rows(idx)].astype(np.float64)
    r = res.lin[idx] - b
    c = f - b
    a = unmix_coverage(_rows_dot(c, c), _rows_dot(c, b), _rows_dot(b, b), _rows_dot(c, r),
                       _rows_dot(b, r), cfg.smear_brightness_prior)
    return np.clip(a, 0.0, 1.0).astype(np.float32)


class _Residuals:
    """The measured colour less the shadowed background, ``p - s b``, at flat pixel indices,
    and the noise model's variance terms (``gain``, ``floor2``)."""

    def __init__(self, lin: np.ndarray, bg: np.ndarray, s: np.ndarray, weights: np.ndarray,
                 gain: np.float32, floor2: np.float32) -> None:
        self.shape = s.shape
        self.lin, self.bg = lin.reshape(-1, 3), bg.reshape(-1, 3)
        self.s, self.weights = s.reshape(-1), weights.reshape(-1, 3)
        self.gain, self.floor2 = gain, floor2

    def at(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(p - s b, s b)``, each (n, 3), at the flat indices ``idx`` (n,)."""
        sb = self.s[idx, None] * self.bg[idx]
        return self.lin[idx] - sb, sb

    def background_z2(self, idx: np.ndarray, r: np.ndarray, sb: np.ndarray) -> np.ndarray:
        """(n,) squared noise-normalised distance of the measured channels to the background."""
        return np.sum(np.where(self.weights[idx] >= 1.0,
                               r * r / (self.gain * sb + self.floor2), 0.0), axis=-1)


def _shadow_factor(lin: np.ndarray, bg: np.ndarray, d: np.ndarray, coarse: np.ndarray,
                   cfg: KeyConfig) -> tuple[np.ndarray, np.ndarray]:
    """The local shadow factor s (H, W): the least-squares scale of the background colour at
    sure background (``bg_core``, returned too), smoothly filled in between (1 far from it)."""
    bg_core = ~dilate(coarse, cfg.bg_clear_px) & (d < cfg.chroma_bg)
    ratio = _rows_dot(lin, bg) / (_rows_dot(bg, bg) + np.float32(1e-12))
    s, s_w = normalized_convolution(ratio, bg_core, cfg.shadow_sigma_px)
    return np.where(s_w > 1e-3, s, np.float32(1.0)), bg_core


def _peel(coarse: np.ndarray, res: _Residuals, cfg: KeyConfig) -> np.ndarray:
    """The coarse key with its boundary peeled (up to ``peel_px``) where the measured channel
    agrees with the background: the chroma of those pixels is off only through demosaicing
    from the other side."""
    h, w = res.shape
    outer = np.flatnonzero(coarse & ~erode(coarse, cfg.peel_px))
    r, sb = res.at(outer)
    agrees = np.zeros(h * w, bool)
    agrees[outer] = res.background_z2(outer, r, sb) < np.float32(cfg.peel_sigma ** 2)
    agrees = agrees.reshape(h, w)
    for _ in range(cfg.peel_px):
        coarse = coarse & ~(coarse & ~erode(coarse, 1) & agrees)
    return coarse


@dataclass
class _BandTerms:
    """Per-pixel terms on the band and its 3x3 neighbours (flat indices ``near_set``, n)."""

    near_set: np.ndarray
    r: np.ndarray
    """(n, 3) measured colour less the shadowed background, ``p - s b``."""
    sb: np.ndarray
    """(n, 3) shadowed background ``s b``."""
    fg_col: np.ndarray
    """(n, 3) local foreground colour F (spill included): the nearest sure foreground."""
    has_fg: np.ndarray
    """(H W,) bool: a sure foreground is near enough to estimate F."""

    def rows(self, idx: np.ndarray) -> np.ndarray:
        """(k,) the rows of the flat pixel indices ``idx`` (k,), all in ``near_set`` (sorted)."""
        return np.searchsorted(self.near_set, idx)


def _band_terms(lin: np.ndarray, res: _Residuals, band: np.ndarray, fg_core: np.ndarray,
                cfg: KeyConfig, smear_fg: tuple[np.ndarray, np.ndarray] | None = None
                ) -> _BandTerms:
    """The band's terms; ``smear_fg`` ``(idx (n,), F (n, 3))``: the foreground colour of the
    smeared pixels (:func:`_smear_colour`; a smear is wider than the Gaussians reach)."""
    f_near, w_near = normalized_convolution(lin, fg_core, cfg.fg_sigma_px)
    f_far, w_far = normalized_convolution(lin, fg_core, cfg.fg_far_sigma_px)
    near_set = np.flatnonzero(dilate(band, 1))
    r, sb = res.at(near_set)
    near = w_near.reshape(-1)[near_set] > 0.02
    fg_col = np.where(near[:, None], f_near.reshape(-1, 3)[near_set],
                      f_far.reshape(-1, 3)[near_set])
    has_fg = (w_near.reshape(-1) > 0.02) | (w_far.reshape(-1) > 1e-3)
    if smear_fg is not None:
        idx, colour = smear_fg
        # the smeared pixels are band pixels, so in near_set (sorted: flatnonzero)
        fg_col[np.searchsorted(near_set, idx)] = colour
        has_fg[idx] = True
    return _BandTerms(near_set, r, sb, fg_col, has_fg)


def _unmix(t: _BandTerms, bi: np.ndarray, d: np.ndarray, res: _Residuals, cfg: KeyConfig
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coverage ``a`` of the band pixels ``bi`` (B,): weighted least squares for a in
    ``p = alpha F + (1 - a) s b``, per channel, over 3x3 (:func:`unmix_coverage` with
    ``brightness_prior``); the chroma ramp where there is no
    foreground colour or contrast; at sharp edges the contrast relative to the strongest
    neighbour. Also returns the contrast to the background ``c`` and its 3x3 minimum ``c_out``
    at the band pixels."""
    h, w = res.shape
    gain, floor2 = res.gain, res.floor2
    f, sb = t.fg_col, t.sb
    wt = res.weights[t.near_set] / (gain * (np.abs(f) + sb) * np.float32(0.5) + floor2)
    img = np.zeros((6, h * w), np.float32)
    contrast = f - sb
    wc, wsb = wt * contrast, wt * sb
    for k, v in enumerate((_rows_dot(wc, contrast), _rows_dot(wc, sb), _rows_dot(wsb, sb),
                           _rows_dot(wc, t.r), _rows_dot(wsb, t.r))):
        img[k, t.near_set] = v
    img[5, t.near_set] = np.sqrt(_rows_dot(t.r, t.r))
    img = img.reshape(6, h, w)
    den, cb, bb, cr, br = (cv2.filter2D(img[k], cv2.CV_32F, AGGREGATE_KERNEL,
                                        borderType=cv2.BORDER_REFLECT_101).reshape(-1)[bi]
                           for k in range(5))  # den: the weighted contrast |F - s b|^2
    # sharp edges of pure samples: a surface darkening or catching the green rim towards its
    # silhouette moves towards the screen's colour without being mixed with it, and unmixing
    # against the brighter interior undercounts it. Where the contrast to the background
    # drops by more than ``step_ratio`` within one pixel outwards (an edge, not a blur ramp),
    # take the contrast relative to the strongest neighbour as the coverage.
    c = img[5]
    c_in, c_out = cv2.dilate(c, _square(1)), cv2.erode(c, _square(1))
    c, c_in, c_out = (x.reshape(-1)[bi] for x in (c, c_in, c_out))
    a = np.clip(unmix_coverage(den.astype(np.float64), cb, bb, cr, br, cfg.brightness_prior),
                0.0, 1.0).astype(np.float32)
    ramp = np.clip((d.reshape(-1)[bi] - cfg.chroma_bg) / (cfg.chroma_fg - cfg.chroma_bg),
                   0.0, 1.0)
    a = np.where(t.has_fg[bi] & (den > np.float32(cfg.min_contrast ** 2)), a, ramp)
    a_step = np.clip(c / np.maximum(c_in, np.float32(1e-6)), 0.0, 1.0)
    step = (c_out < np.float32(cfg.step_ratio) * c) & (a >= np.float32(cfg.step_min_alpha))
    return np.where(step, np.maximum(a, a_step), a), c, c_out


def _bounce_lit(t: _BandTerms, bi: np.ndarray, a: np.ndarray, c: np.ndarray, c_out: np.ndarray,
                res: _Residuals, cfg: KeyConfig) -> np.ndarray:
    """(B,) bool: band pixels on dark surfaces lit by the screen's bounce light (undersides of
    arms and hands), neither screen nor a mix of the screen with the brighter foreground next
    to them: the measured channel leaves the background (``nonbg``, or three of the four
    neighbours do, when the measured channel happens to match), the mixing line through F
    (``off``), and the pixel is darker than both F and the background by
    ``bounce_dark_ratio`` (a mix is not), or, with ``step_ratio`` > 0, sits at a sharp edge."""
    h, w = res.shape
    gain, floor2 = res.gain, res.floor2
    z2 = res.background_z2(t.near_set, t.r, t.sb)
    nonbg = np.zeros(h * w, np.float32)
    nonbg[t.near_set] = z2 > np.float32(cfg.peel_sigma ** 2)
    votes = cv2.filter2D(nonbg.reshape(h, w), cv2.CV_32F, CROSS_KERNEL,
                         borderType=cv2.BORDER_REFLECT_101).reshape(-1)[bi]
    j = t.rows(bi)
    # all three channels here: a single measured channel always fits the line exactly
    miss = t.r[j] - a[:, None] * (t.fg_col[j] - t.sb[j])
    chi2 = np.sum(miss * miss / (gain * (np.abs(t.fg_col[j]) + t.sb[j]) * np.float32(0.5)
                                 + floor2), axis=-1)
    # a mix of the screen and F has a luminance between theirs: a pixel much darker than
    # both is a surface, not a mix (the rule holds for area-sampled and point-sampled edges
    # alike; the sharp-edge test it replaces pulled area-sampled edges out)
    lum = np.array([0.2126, 0.7152, 0.0722], np.float32)
    dark = (t.r[j] + t.sb[j]) @ lum < np.float32(cfg.bounce_dark_ratio) \
        * np.minimum(t.fg_col[j] @ lum, t.sb[j] @ lum)
    sharp = c_out < np.float32(cfg.step_ratio) * c  # the point-sampled rule (step_ratio > 0)
    return (chi2 > np.float32(cfg.offline_sigma ** 2)) & ((nonbg[bi] > 0) | (votes >= 3)) \
        & (dark | sharp)


def clean_mask(alpha: np.ndarray, d: np.ndarray, config: KeyConfig,
               image_area: int | None = None) -> np.ndarray:
    """(h, w) bool mask from the matte (h, w) and chroma distance (h, w): threshold at 0.5,
    drop noise components, fill small holes (see the module docstring). The arrays may be a
    box of a larger image of ``image_area`` pixels (area limits are fractions of it); a
    background region touching the box's border is never a hole."""
    h, w = alpha.shape
    area_px = float(image_area or h * w)
    mask = alpha > 0.5
    # labels: (h, w) int32; cv2's stub says int or float, hence the two index ignores below
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask
    area = stats[1:, cv2.CC_STAT_AREA]
    strong = np.bincount(labels.ravel(), weights=(d > config.chroma_fg).ravel(),
                         minlength=n)[1:]
    min_area = max(1.0, config.min_area_frac * area_px)
    keep = (area >= min_area) & ((strong >= config.core_frac * area) | (area >= 10 * min_area))
    mask = np.concatenate([[False], keep])[labels]  # type: ignore[index]  # int32 labels
    # holes: background components that do not touch the image border
    inv = (~mask).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    if n <= 2:
        return mask
    x, y = stats[1:, cv2.CC_STAT_LEFT], stats[1:, cv2.CC_STAT_TOP]
    bw, bh = stats[1:, cv2.CC_STAT_WIDTH], stats[1:, cv2.CC_STAT_HEIGHT]
    area = stats[1:, cv2.CC_STAT_AREA]
    inner = (x > 0) & (y > 0) & (x + bw < w) & (y + bh < h)
    clean = np.bincount(labels.ravel(), weights=(d < config.chroma_bg).ravel(), minlength=n)[1:]
    fill = inner & (area <= config.max_hole_frac * area_px) & (clean < 0.5 * area)
    if fill.any():
        mask |= np.concatenate([[False], fill])[labels]  # type: ignore[index]  # int32 labels
    return mask


def area_mean(image: np.ndarray, f: int) -> np.ndarray:
    """(H // f, W // f, ...) ``image`` (H, W[, C]) averaged over whole f x f blocks (what
    torch's avg_pool2d computes; integer input rounded to its codes); itself for f <= 1."""
    if f <= 1:
        return image
    h, w = image.shape[:2]
    return cv2.resize(image[:h // f * f, :w // f * f], (w // f, h // f),
                      interpolation=cv2.INTER_AREA)


def _block_means(rgb: np.ndarray, f: int, config: KeyConfig) -> np.ndarray:
    """(H // f, W // f, 3) linear RGB of ``rgb`` (H, W, 3) codes averaged over f x f blocks
    (:func:`area_mean`)."""
    return linearize(area_mean(rgb, f), config)


_LOG_SPAN = 0.7
"""Ratios of frame to model beyond exp(+-0.7) (a factor of 2) are not looked for."""
_LOG_BIN = 0.01


def _log_mode(x: np.ndarray, y: np.ndarray | None = None) -> tuple[float, ...]:
    """The mode of 1-D ``x`` (or of the points ``(x, y)``) by a histogram of
    :data:`_LOG_BIN` bins over +-:data:`_LOG_SPAN`, smoothed over 3 bins."""
    n = int(round(2 * _LOG_SPAN / _LOG_BIN))
    rng = (-_LOG_SPAN, _LOG_SPAN)
    if y is None:
        hist = np.histogram(x, bins=n, range=rng)[0].astype(np.float32)
        i = int(np.argmax(np.convolve(hist, np.ones(3, np.float32), mode="same")))
        return (rng[0] + (i + 0.5) * _LOG_BIN,)
    hist2 = np.histogram2d(x, y, bins=n, range=(rng, rng))[0].astype(np.float32)
    i2, j2 = np.unravel_index(int(np.argmax(cv2.blur(hist2, (3, 3)))), hist2.shape)
    return rng[0] + (int(i2) + 0.5) * _LOG_BIN, rng[0] + (int(j2) + 0.5) * _LOG_BIN


SCREEN_LOG_REACH = 0.25
""":func:`screen_gains`: blocks within this log ratio of the screen's tint (about 28 %) are the
screen, whatever their light; a subject's colour is further from the screen's."""
CLEAR_FRAC = 0.5
""":func:`screen_gains`: the densest cluster must hold at least this share of the screen's
blocks (and of those, one level this share) to stand for a change of the whole screen."""
BALANCE_PX = 96
""":func:`screen_gains` looks at the frame in blocks, about this many across (sensor noise
averaged away: the screen's red and blue are a few codes)."""


def screen_gains(lin: np.ndarray, bg: np.ndarray, noise: tuple[float, float],
                 config: KeyConfig, block_px: int = 1, field: bool = True
                 ) -> np.ndarray | None:
    """float32 per-channel scale ``g`` that brings the background model ``bg`` to the
    screen of the frame ``lin`` (both (h, w, 3) linear, means over blocks of ``block_px`` x
    ``block_px`` pixels: :func:`balance_blocks`; ``noise`` the model's ``(gain, floor)`` of
    one pixel): (3,) for one change of the whole screen, (h, w, 3) per block for a tint that
    changes across it (below; :func:`gain_image` applies either), or None: no clear screen
    (fewer than ``balance_min_frac`` of the blocks in its cluster), no change this function
    can tell from the subject (below), or ``g`` within 0.2 % of 1.

    Every screen block's ratio to its model is the same up to noise, whatever the screen's
    unevenness (the model holds it), so the frame's screen is the densest cluster of the
    blocks' log ratios: its chroma (red and blue against green, which a shadow leaves
    unchanged) is the mode of a 2-D histogram, its level the mode of the green ratio among
    those blocks (the unshadowed screen outnumbers shadows). The cluster's reach is
    ``balance_window`` or three noise sigmas of the channel, whichever is wider; ``g`` is the
    least-squares scale over the blocks within it. The subject's blocks scatter and do not
    move the mode while the screen is the largest uniform region of the frame.

    A tint that changes across the screen (a light changed differently across the set,
    colour shading) leaves screen blocks (those within :data:`SCREEN_LOG_REACH` of its
    tint, or three times the cluster's reach) out of the tint's cluster. Beyond
    :data:`TINT_FIELD_GAIN` of them a smooth field is fitted (:func:`_tint_field`) and taken
    when it holds that share of the blocks more within the cluster's reach, and at least
    :data:`CLEAR_FRAC` of the blocks around it (not a patchwork of tints, which the subject's
    colours could hide in; ``field`` False: never). Neither a field nor :data:`CLEAR_FRAC`
    of the screen's blocks in the tint's cluster gives None. Fewer of the tint's blocks
    than that share at one level gives the tint only (green 1: a light dimmed on one side is
    a brightness the local shadow factor follows)."""
    valid = np.all(bg > np.float32(1e-3), axis=-1) & np.all(lin > np.float32(1e-4), axis=-1)
    if valid.sum() < config.balance_min_frac * valid.size:
        return None
    p, b = lin[valid].astype(np.float64), bg[valid].astype(np.float64)  # (n, 3)
    lr = np.log(p / b)
    sigma = np.sqrt(noise[0] * b + noise[1] ** 2) / (b * block_px)  # of the log ratio, (n, 3)
    reach = np.maximum(config.balance_window, 3.0 * np.median(sigma, axis=0))  # (3,)
    c1, c2 = lr[:, 0] - lr[:, 1], lr[:, 2] - lr[:, 1]
    r1, r2 = float(np.hypot(reach[0], reach[1])), float(np.hypot(reach[2], reach[1]))
    m1, m2 = _log_mode(c1, c2)
    near = (np.abs(c1 - m1) < r1) & (np.abs(c2 - m2) < r2)
    # the screen's blocks, however tinted (a subject's colour is far from the screen's)
    wide1, wide2 = max(SCREEN_LOG_REACH, 3.0 * r1), max(SCREEN_LOG_REACH, 3.0 * r2)
    screen = (np.abs(c1 - m1) < wide1) & (np.abs(c2 - m2) < wide2)
    tint_field = None
    extra = TINT_FIELD_GAIN * screen.sum()
    if field and near.sum() < screen.sum() - extra:  # one tint leaves screen out: a field?
        fit = _tint_field(np.argwhere(valid), valid.shape, c1, c2, screen, (r1, r2),
                          (wide1, wide2))
        if (fit is not None and fit[1].sum() >= near.sum() + extra
                and fit[1].sum() >= max(config.balance_min_frac * valid.size,
                                        CLEAR_FRAC * fit[2].sum())):
            tint_field, near = fit[0], fit[1]
    if tint_field is None and near.sum() < max(config.balance_min_frac * valid.size,
                                          CLEAR_FRAC * screen.sum()):
        return None  # neither one tint nor a smooth field of them
    (lg,) = _log_mode(lr[near, 1])
    level = near & (np.abs(lr[:, 1] - lg) < reach[1])
    one_level = level.sum() >= CLEAR_FRAC * near.sum()
    if tint_field is not None:  # R and B follow the tint field, G the one level (or none)
        sel = level
        gg = float(np.sum(p[sel, 1] * b[sel, 1]) / np.sum(b[sel, 1] ** 2)) if one_level else 1.0
        g = (gg * np.exp(tint_field)).astype(np.float32)
        return None if np.all(np.abs(g - 1.0) < 0.002) else g
    if one_level:
        sel = level
        g = np.sum(p[sel] * b[sel], axis=0) / np.sum(b[sel] * b[sel], axis=0)
    else:  # no single level (a light dimmed on one side): the tint only, the local shadow
        # factor follows the brightness
        g = np.exp(np.array([np.median(c1[near]), 0.0, np.median(c2[near])]))
    g = g.astype(np.float32)
    return None if np.all(np.abs(g - 1.0) < 0.002) else g


TINT_FIELD_GAIN = 0.05
""":func:`screen_gains` fits a tint field when one tint leaves more than this share of the
screen's blocks out of its cluster, and takes it when the field holds that share more."""
TINT_FIELD_ROUNDS = 5
""":func:`_tint_field`: rounds of fit and re-selection; the reach around the field halves
from :data:`SCREEN_LOG_REACH` each round down to the screen cluster's own."""


def _tint_field(ij: np.ndarray, shape: tuple[int, int], c1: np.ndarray, c2: np.ndarray,
                screen: np.ndarray, near_reach: tuple[float, float],
                wide_reach: tuple[float, float]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(the log gain field (h, w, 3) of the tint: ``(log R/G, 0, log B/G)`` of the frame's
    screen against the model, the blocks (n,) within ``near_reach`` of it, those within
    ``wide_reach``), or None (too few screen blocks to fit).

    A light that changed differently across the set (one lamp warmer, daylight from one side)
    tints the screen smoothly across the frame: each of ``c1`` and ``c2`` (n,) (the blocks'
    log red and blue against green, at block rows and columns ``ij`` (n, 2) of a grid of
    ``shape``) is fitted with a quadratic in the block's place, by least squares over the
    screen's blocks (``screen`` (n,): within the wide reach of the tint's mode), then again
    over those within a reach of the fit that halves every round (:data:`TINT_FIELD_ROUNDS`);
    a subject's colour lies further from the screen's and drops out. The field is held to
    the range of the blocks it was fitted on where the subject hid the screen (no
    extrapolation)."""
    h, w = shape
    design = _quadratic_terms(ij, shape)  # (n, 6)
    sel = screen
    t1 = t2 = np.zeros_like(c1)
    k1 = k2 = np.zeros(6)
    for rnd in range(TINT_FIELD_ROUNDS):
        if sel.sum() < 4 * design.shape[1]:
            return None
        k1 = np.linalg.lstsq(design[sel], c1[sel], rcond=None)[0]
        k2 = np.linalg.lstsq(design[sel], c2[sel], rcond=None)[0]
        t1, t2 = design @ k1, design @ k2
        shrink = 0.5 ** (rnd + 1)
        q1 = max(near_reach[0], wide_reach[0] * shrink)
        q2 = max(near_reach[1], wide_reach[1] * shrink)
        sel = (np.abs(c1 - t1) < q1) & (np.abs(c2 - t2) < q2)
    near = (np.abs(c1 - t1) < near_reach[0]) & (np.abs(c2 - t2) < near_reach[1])
    around = (np.abs(c1 - t1) < wide_reach[0]) & (np.abs(c2 - t2) < wide_reach[1])
    if not near.any():
        return None
    grid = _quadratic_terms(np.argwhere(np.ones(shape, bool)), shape)  # every block
    f1 = np.clip(grid @ k1, t1[near].min(), t1[near].max()).reshape(h, w)
    f2 = np.clip(grid @ k2, t2[near].min(), t2[near].max()).reshape(h, w)
    return np.stack([f1, np.zeros_like(f1), f2], axis=-1), near, around


def _quadratic_terms(ij: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(n, 6) ``1, x, y, x^2, x y, y^2`` of the blocks at rows and columns ``ij`` (n, 2) of a
    grid of ``shape`` (h, w), ``x`` and ``y`` of the block centres from -1 to 1 across it."""
    y = (ij[:, 0] + 0.5) / shape[0] * 2.0 - 1.0
    x = (ij[:, 1] + 0.5) / shape[1] * 2.0 - 1.0
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1)


def gain_image(gain: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray:
    """The screen's gain (:func:`screen_gains`) as a factor of a background image of
    ``shape`` (h, w) covering the whole frame: ``gain`` itself when it is one scale (3,), the
    field (hb, wb, 3) resized to (h, w, 3) (bilinear: it is smooth), ones (3,) for None."""
    if gain is None:
        return np.ones(3, np.float32)
    if gain.ndim == 1:
        return gain
    h, w = shape
    return cv2.resize(gain, (w, h), interpolation=cv2.INTER_LINEAR)


def balance_blocks(rgb: np.ndarray, background: BackgroundModel, config: KeyConfig
                   ) -> tuple[np.ndarray, np.ndarray, int]:
    """(the frame's linear block means (h, w, 3), the background model's (h, w, 3), the
    block size f) for :func:`screen_gains`: blocks of ``f = min(H, W) // BALANCE_PX``
    pixels (at least 1) of ``rgb`` (H, W, 3)."""
    f = max(1, min(rgb.shape[:2]) // BALANCE_PX)
    return _block_means(rgb, f, config), background.lowres(f), f


def linear_gain(lin: np.ndarray, ref: np.ndarray, noise: tuple[float, float],
                config: KeyConfig) -> np.ndarray | None:
    """(3,) the scale of the linear image ``ref`` (H, W, 3) to the screen of the linear image
    ``lin`` (H, W, 3) (:func:`screen_gains` on blocks of ``min(H, W) // BALANCE_PX``; ``noise``
    of one pixel), or None (none, or ``config.balance`` off): how plates and the frames of an
    estimated background are brought to one screen (capture.keying.background). One scale,
    never a tint field: ``ref`` there is a first median, whose screen can be a patchwork of
    the frames' (a field would follow it)."""
    if not config.balance:
        return None
    f = max(1, min(lin.shape[:2]) // BALANCE_PX)
    return screen_gains(area_mean(lin, f), area_mean(ref, f), noise, config, f, field=False)


def frame_gain(rgb: np.ndarray, background: BackgroundModel, config: KeyConfig
               ) -> np.ndarray | None:
    """(3,) the scale of ``background`` to the screen of ``rgb`` (H, W, 3) RGB
    (:func:`balance_blocks`, :func:`screen_gains`), or None (none, or ``config.balance`` off)."""
    if not config.balance:
        return None
    lin_b, bg_b, f = balance_blocks(rgb, background, config)
    return screen_gains(lin_b, bg_b, background.noise, config, f)


def locate_subject(rgb: np.ndarray, background: BackgroundModel, config: KeyConfig,
                   gain: np.ndarray | None = None) -> tuple[slice, slice] | None:
    """The box (rows, columns) of ``rgb`` (H, W, 3) worth keying at full resolution: where a
    downscaled frame (sensor noise averaged away) differs in chroma from the background
    (scaled by ``gain``: :func:`screen_gains`, :func:`gain_image`), grown by the matte's context. None when
    nothing differs."""
    h, w = rgb.shape[:2]
    f = lowres_factor(h, w)
    lin, bg = _block_means(rgb, f, config), background.lowres(f)
    if gain is not None:
        bg = bg * gain_image(gain, bg.shape[:2])
    d = chroma_distance(lin, bg, config.eps)
    if config.plate_test:  # block means: the noise variance over f * f pixels
        noise = (background.noise[0] / f ** 2, background.noise[1] / f)
        d = plate_corrected_distance(d, lin, bg, noise, config,
                                     bright_test=background.source == "plates")
    return mask_box(d > config.chroma_key, context_margin(config) + f, f, (h, w))


def lowres_factor(h: int, w: int) -> int:
    """Downscale factor of :func:`locate_subject` (frames about 256 px across)."""
    return max(1, min(h, w) // 256)


def key_frame(image: np.ndarray, background: BackgroundModel, config: KeyConfig | None = None,
              *, raw_pattern: str | None = None, smear: np.ndarray | None = None,
              screen_gain: np.ndarray | None | Literal["measure"] = "measure") -> KeyResult:
    """Key one frame of a camera against its background model.

    Args:
        image: (H, W, 3) uint8/uint16 RGB, or (H, W) Bayer mosaic (demosaiced first with
            ``raw_pattern``, default the config's pattern or RGGB).
        background: the camera's :class:`capture.keying.background.BackgroundModel` (its
            ``cfa`` serves RGB input when ``config.cfa`` is ``auto``).
        config: key parameters.
        smear: (H, W) width of the motion smear across the edge near each pixel, in pixels
            (:func:`solve_matte`; :func:`capture.keying.motion.key_moving` measures it), or
            None: the frame keyed on its own.
        screen_gain: the background model's scale to this frame's screen ((3,), a field
            (hb, wb, 3): :func:`screen_gains`) or None, as
            this frame's own key found it (:attr:`KeyResult.screen_gain`: the motion key keys
            a frame twice), or ``"measure"`` (:func:`frame_gain`).
    Returns:
        :class:`KeyResult` with alpha (H, W) float32, mask (H, W) bool.
    """
    cfg = config or KeyConfig()
    rgb, raw = as_rgb(image, cfg, raw_pattern)
    h, w = rgb.shape[:2]
    if background.linear.shape[:2] != (h, w):
        bw, bh = background.image_size
        raise ShapeError(f"frame is {w}x{h} but the background model of camera "
                         f"{background.camera!r} is {bw}x{bh}")
    cfa = resolve_cfa(rgb, cfg, raw, background.cfa)
    alpha = np.zeros((h, w), np.float32)
    mask = np.zeros((h, w), bool)
    # the screen as this frame sees it
    gain = frame_gain(rgb, background, cfg) if isinstance(screen_gain, str) else screen_gain
    # the subject covers a small part of the frame: key its box only
    box = locate_subject(rgb, background, cfg, gain)
    if box is None:
        return KeyResult(alpha=alpha, mask=mask, box=None, cfa=cfa, screen_gain=gain)
    ys, xs = box
    lin = linearize(rgb[ys, xs], cfg)
    bg = background.linear[ys, xs]
    if gain is not None:
        bg = bg * (gain if gain.ndim == 1 else gain_image(gain, (h, w))[ys, xs])
    d = chroma_distance(lin, bg, cfg.eps)
    if cfg.plate_test:
        d = plate_corrected_distance(d, lin, bg, background.noise, cfg,
                                     bright_test=background.source == "plates")
    weights = channel_weights((h, w), cfa, cfg.interpolated_weight)[ys, xs]
    if smear is not None and smear.shape != (h, w):
        raise ShapeError(f"the smear widths are {smear.shape[1]}x{smear.shape[0]}, the frame "
                         f"{w}x{h}")
    alpha[ys, xs] = solve_matte(lin, bg, d, weights, background.noise, cfg,
                                None if smear is None else smear[ys, xs])
    mask[ys, xs] = clean_mask(alpha[ys, xs], d, cfg, image_area=h * w)
    return KeyResult(alpha=alpha, mask=mask, box=box, cfa=cfa, screen_gain=gain)


# --------------------------------------------------------------------------- spill removal
def suppress_spill(lin: np.ndarray, bg: np.ndarray) -> np.ndarray:
    """(H, W, 3) linear foreground colour with the screen's light removed.

    Spill is light of the screen's colour added to the subject, so subtract the multiple
    ``lam * bg`` that brings green down to ``max(R, B)``:
    ``lam = max(0, (G - max(R, B)) / (Gb - max(Rb, Bb)))``, then clamp green to ``max(R, B)``
    for what rounding leaves. Colours that are not green-dominant are unchanged.
    """
    e = lin[..., 1] - np.maximum(lin[..., 0], lin[..., 2])
    e_b = np.maximum(bg[..., 1] - np.maximum(bg[..., 0], bg[..., 2]), 1e-6)
    lam = np.clip(e / e_b, 0.0, None)[..., None]
    out = np.clip(lin - lam * bg, 0.0, None)
    out[..., 1] = np.minimum(out[..., 1], np.maximum(out[..., 0], out[..., 2]))
    return out.astype(np.float32)


def foreground_rgba(image: np.ndarray, result: KeyResult, background: BackgroundModel,
                    config: KeyConfig | None = None) -> np.ndarray:
    """(H, W, 4) uint8 despilled foreground colour with the matte as alpha (straight, not
    premultiplied; the colour is 0 where alpha is 0)."""
    cfg = config or KeyConfig()
    lin = linearize(as_rgb(image, cfg)[0], cfg)
    bg = background.linear * gain_image(result.screen_gain, background.linear.shape[:2])
    fg = suppress_spill(lin, bg)
    rgb = linear_to_tone(fg, cfg.tone, cfg.gamma)
    rgb[~(result.alpha > 0)] = 0
    a = np.round(np.clip(result.alpha, 0, 1) * 255).astype(np.uint8)
    return np.concatenate([rgb, a[..., None]], axis=-1)


__all__ = ["KeyConfig", "KeyResult", "area_mean", "chroma_distance", "clean_mask",
           "foreground_rgba", "frame_gain", "gain_image", "key_frame", "linear_gain", "locate_subject", "mask_box", "plate_corrected_distance",
           "plate_distance", "screen_gains", "solve_matte", "suppress_spill"]

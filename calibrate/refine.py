"""Sub-pixel refinement of chessboard-style corners by point symmetry.

A checkerboard corner is point-symmetric about itself: each of the two edges through the corner
is a straight line through it (perspective keeps lines straight), the sectors between them
alternate in colour, and a symmetric blur keeps the symmetry, so ``I(c + d) = I(c - d)`` for
offsets ``d`` around the corner ``c``. The refinement minimises

    E(c) = sum_d w(d) (I(c + d) - I(c - d))^2

over ``c`` by Gauss-Newton, all corners at once, with bilinear sampling of a lightly smoothed
image (bicubic measured no better on renders). (A linear illumination gradient across the window, solved with the corner, measured no
better on renders with graded light and vignetting once the window is this large, and was
dropped.)

The window must stay inside the corner's symmetric zone: the two black squares and the two
white squares up to their markers' inner bits on a ChArUco board. That zone is a disc in
*board* units, which a tilted board squeezes into an ellipse in the image. The window is
therefore that ellipse: offsets ``d`` whose board-unit preimage ``A^-1 d`` (``A`` the local
board-to-image Jacobian) lies within ``radius_fraction`` squares. A circular window sized by
the longer side would reach past the zone on strongly foreshortened views, where it biased
corners by up to several pixels. The Gauss-Newton covariance gives each corner's standard
deviation, used as its weight in the solve.

This is the idea of Schops et al., "Why having 10,000 parameters in your camera model is
better than twelve" (CVPR 2020), reduced to an image-space point reflection.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class SymmetryRefineConfig:
    """Options of the point-symmetry corner refinement."""

    radius_fraction: float = 0.30
    """Window radius in board units, as a fraction of the square size (the window is that disc
    mapped into the image by the local board-to-image Jacobian)."""
    window: str = "disc"
    """``disc`` (|u| <= radius) or ``square`` (max(|u_x|, |u_y|) <= radius) in board units."""
    taper: float = 0.8
    """Gaussian taper of the weights: sigma = taper x radius."""
    min_radius_px: float = 2.5
    """The window's short semi-axis is at least this many pixels."""
    max_radius_px: float = 14.0
    """... and its long semi-axis at most this many (bounds the work per corner)."""
    smoothing_sigma_px: float = 0.7
    """Gaussian pre-smoothing; makes bilinear sampling's gradient continuous."""
    iterations: int = 12
    tolerance_px: float = 1e-3
    """Gauss-Newton stops when no corner moves more than this (well below the noise)."""
    max_shift_px: float = 2.0
    """Corners that move further than this from the detector's estimate are rejected."""


def _window_weights(A: np.ndarray, cfg: SymmetryRefineConfig) -> tuple[int, np.ndarray]:
    """Half-size ``n`` of the common (2n + 1)^2 pixel grid of offsets and per-corner taper
    weights (P, 2n + 1, 2n + 1), zero outside each corner's window (symmetric: w(d) = w(-d))."""
    sv = np.linalg.svd(A, compute_uv=False)  # (P, 2) descending
    rho = cfg.radius_fraction
    # scale each Jacobian so that the window's semi-axes respect the pixel bounds
    scale = np.where(rho * sv[:, 1] < cfg.min_radius_px,
                     cfg.min_radius_px / np.maximum(rho * sv[:, 1], 1e-9), 1.0)
    scale = np.minimum(scale, cfg.max_radius_px / np.maximum(rho * sv[:, 0], 1e-9))
    A = A * scale[:, None, None]
    reach = 1.0 if cfg.window == "disc" else np.sqrt(2.0)
    n = int(np.ceil(min(cfg.max_radius_px, float(np.max(rho * sv[:, 0] * scale))) * reach))
    e = np.arange(-n, n + 1, dtype=np.float32)
    dx, dy = np.meshgrid(e, e)  # (S, S), indexed [dy, dx]
    Ai = np.linalg.inv(A).astype(np.float32)[:, :, :, None, None]  # (P, 2, 2, 1, 1)
    ux = Ai[:, 0, 0] * dx + Ai[:, 0, 1] * dy  # board units (squares), (P, S, S)
    uy = Ai[:, 1, 0] * dx + Ai[:, 1, 1] * dy
    r2 = (ux * ux + uy * uy) / rho**2  # 1 at the window edge
    inside = r2 <= 1.0 if cfg.window == "disc" else np.maximum(np.abs(ux), np.abs(uy)) <= rho
    w = np.where(inside, np.exp(-0.5 * r2 / cfg.taper**2), 0.0)
    w[:, n, n] = 0.0  # the centre pairs with itself
    return n, w


def refine_corners_symmetry(
    gray: np.ndarray, corners: np.ndarray, square_px: np.ndarray,
    config: SymmetryRefineConfig | None = None, affine: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine corners of a chessboard pattern.

    Args:
        gray: (H, W) uint8 or float image.
        corners: (P, 2) initial corners (OpenCV pixel convention).
        square_px: (P,) local square size in pixels (used when ``affine`` is not given).
        config: options.
        affine: (P, 2, 2) local board-to-image Jacobian per corner: its columns are the image
            displacement, px, of one square step along the board's x and y. ``None``: an
            isotropic ``square_px`` (an untilted board).
    Returns:
        refined (P, 2), sigma_px (P,) estimated standard deviation per coordinate, ok (P,) bool.
    """
    cfg = config or SymmetryRefineConfig()
    P = len(corners)
    c0 = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    out = c0.copy()
    sigma = np.full(P, np.inf)
    ok = np.zeros(P, dtype=bool)
    if P == 0:
        return out, sigma, ok
    if affine is None:
        sq = np.broadcast_to(np.asarray(square_px, dtype=np.float64), (P,))
        affine = sq[:, None, None] * np.eye(2)
    A = np.asarray(affine, dtype=np.float64)
    # corners grouped by window size, so that small windows do not pay for the largest one
    sv = np.linalg.svd(A, compute_uv=False)
    reach = cfg.radius_fraction * sv[:, 0] * (1.0 if cfg.window == "disc" else np.sqrt(2.0))
    # window half-sizes rounded up to even pixels: fewer groups, little padding
    size = 2 * np.clip(np.ceil(np.minimum(reach, cfg.max_radius_px * 1.5) / 2.0), 1, None).astype(int)
    img = _smoothed_crop(gray, c0, int(size.max()) + int(np.ceil(cfg.max_shift_px)) + 8, cfg)
    for group in np.unique(size):
        sel = np.flatnonzero(size == group)
        out[sel], sigma[sel], ok[sel] = _refine_group(img, c0[sel], A[sel], cfg)
    return out, sigma, ok


def _smoothed_crop(img: np.ndarray, c0: np.ndarray, margin: int, cfg: SymmetryRefineConfig):
    """The smoothed crop around all corners: ((h, w) float32, x0, y0)."""
    h_img, w_img = img.shape[:2]
    x_lo = int(max(0, np.floor(c0[:, 0].min()) - margin))
    y_lo = int(max(0, np.floor(c0[:, 1].min()) - margin))
    x_hi = int(min(w_img, np.ceil(c0[:, 0].max()) + margin + 1))
    y_hi = int(min(h_img, np.ceil(c0[:, 1].max()) + margin + 1))
    crop = img[y_lo:y_hi, x_lo:x_hi].astype(np.float32)
    if cfg.smoothing_sigma_px > 0:
        crop = cv2.GaussianBlur(crop, (0, 0), cfg.smoothing_sigma_px, borderType=cv2.BORDER_REFLECT)
    return crop, x_lo, y_lo


def _gauss_newton_terms(patch: np.ndarray, q: np.ndarray, wh: np.ndarray, n: int, K: int):
    """Residuals (P, K), Jacobian (P, K, 2), normal matrix (P, 2, 2) and gradient (P, 2) of the
    symmetry cost of corners at patch positions q (P, 2); patches (P, L, L), weights (P, K)."""
    P = len(q)
    lin = np.arange(-(n + 1), n + 3)  # rows/cols of the (S + 3)^2 integer sub-patch
    qi = np.clip(np.floor(q).astype(np.int64), n + 1, patch.shape[1] - n - 3)
    f = (q - qi).astype(np.float32)
    sub = patch[np.arange(P)[:, None, None], (qi[:, 1, None] + lin)[:, :, None],
                (qi[:, 0, None] + lin)[:, None, :]]
    gx_ = sub[:, :, :-1] + f[:, 0, None, None] * (sub[:, :, 1:] - sub[:, :, :-1])
    G = gx_[:, :-1] + f[:, 1, None, None] * (gx_[:, 1:] - gx_[:, :-1])  # (P, S+2, S+2)
    v = G[:, 1:-1, 1:-1].reshape(P, -1)  # I(c + d) over the S x S grid
    dIx = (0.5 * (G[:, 1:-1, 2:] - G[:, 1:-1, :-2])).reshape(P, -1)
    dIy = (0.5 * (G[:, 2:, 1:-1] - G[:, :-2, 1:-1])).reshape(P, -1)
    # +d (the first half of the grid in raster order) against its mirror -d
    res = v[:, :K] - v[:, :K:-1]
    J = np.stack([dIx[:, :K] - dIx[:, :K:-1], dIy[:, :K] - dIy[:, :K:-1]], axis=-1)
    JwT = (J * wh[..., None]).transpose(0, 2, 1)
    H = (JwT @ J).astype(np.float64)
    g = (JwT @ res[..., None])[..., 0].astype(np.float64)
    eye = np.eye(2)
    H += 1e-9 * np.trace(H, axis1=1, axis2=2)[:, None, None] * eye + 1e-12 * eye
    return res, J, H, g


def _refine_group(smoothed, c0: np.ndarray, A: np.ndarray, cfg: SymmetryRefineConfig):
    """Gauss-Newton for corners (P, 2) with Jacobians A (P, 2, 2); returns (uv, sigma, ok).

    Every sample of a corner shares one sub-pixel phase, so the image at ``c + d`` over the
    whole grid of integer offsets ``d`` is a separable bilinear blend of one integer patch;
    ``c - d`` is the same grid reversed, and the image gradient is the grid's own central
    difference. Only half of the grid is used (the residual is odd in ``d``).
    """
    crop, x_lo, y_lo = smoothed
    P = len(c0)
    out = c0.copy()
    sigma = np.full(P, np.inf)
    ok = np.zeros(P, dtype=bool)
    n, w = _window_weights(A, cfg)
    S = 2 * n + 1
    K = (S * S - 1) // 2  # offsets before the centre in raster order: one of each +-d pair
    m = n + int(np.ceil(cfg.max_shift_px)) + 3
    base = np.rint(c0).astype(np.int64)  # (P, 2) patch centre
    hc, wc = crop.shape[:2]
    # near the image border the window shrinks to the offsets whose samples (and mirrors) stay
    # inside, wherever the corner moves within max_shift_px
    reach_x = np.minimum(base[:, 0] - x_lo, wc - 1 - (base[:, 0] - x_lo)) - int(np.ceil(cfg.max_shift_px)) - 2
    reach_y = np.minimum(base[:, 1] - y_lo, hc - 1 - (base[:, 1] - y_lo)) - int(np.ceil(cfg.max_shift_px)) - 2
    e = np.abs(np.arange(-n, n + 1))
    w = w * ((e[None, None, :] <= reach_x[:, None, None])
             & (e[None, :, None] <= reach_y[:, None, None]))
    wh = w.reshape(P, -1)[:, :K].astype(np.float32)
    inside = np.sum(wh > 0, axis=1) >= 8  # enough of a window left
    k = np.arange(-m, m + 2)
    rows = np.clip(base[:, 1, None] - y_lo + k, 0, hc - 1)  # (P, L)
    cols = np.clip(base[:, 0, None] - x_lo + k, 0, wc - 1)
    patch = crop[rows[:, :, None], cols[:, None, :]]  # (P, L, L) float32
    q0 = c0 - base + m  # corner position in patch coordinates, (P, 2)
    q = q0.copy()
    alive = inside.copy()
    active = alive.copy()  # still moving
    for _ in range(cfg.iterations):
        idx = np.flatnonzero(active)
        if len(idx) == 0:
            break
        _r, _j, H_a, g_a = _gauss_newton_terms(patch[idx], q[idx], wh[idx], n, K)
        try:
            step = -np.linalg.solve(H_a, g_a[..., None])[..., 0]
        except np.linalg.LinAlgError:
            break
        q[idx] += np.clip(step, -1.0, 1.0)
        alive &= np.hypot(*(q - q0).T) <= cfg.max_shift_px
        moving = np.zeros(P, dtype=bool)
        moving[idx] = np.hypot(step[:, 0], step[:, 1]) >= cfg.tolerance_px
        active &= alive & moving
    # the covariance at the final positions
    res, J, H, _g = _gauss_newton_terms(patch, q, wh, n, K)
    wsum = np.maximum(wh.sum(axis=1, dtype=np.float64), 1e-12)
    c = q + base - m
    # covariance of the weighted least-squares estimate (sandwich form)
    n_s = np.maximum(np.sum(wh > 0, axis=1), 3)
    var_res = np.sum(wh * res * res, axis=1, dtype=np.float64) / wsum * n_s / (n_s - 2)
    Jw2 = J * (wh * wh)[..., None]
    M = (Jw2.transpose(0, 2, 1) @ J).astype(np.float64)
    good = alive & np.all(np.isfinite(c), axis=1)
    try:
        Hinv = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return out, sigma, ok
    cov = Hinv @ M @ Hinv * var_res[:, None, None]
    # each residual pairs two samples: a coordinate's variance is half the pair variance. The
    # pre-smoothing correlates the noise of neighbouring samples (autocorrelation sigma
    # sqrt(2) s), leaving about n / (8 pi s^2) independent ones: scale by that square root.
    corr = max(1.0, np.sqrt(8.0 * np.pi) * cfg.smoothing_sigma_px)
    s = corr * np.sqrt(np.maximum(0.5 * (cov[:, 0, 0] + cov[:, 1, 1]) / 2.0, 1e-12))
    good &= np.isfinite(s)
    out[good] = c[good]
    sigma[good] = s[good]
    ok[good] = True
    return out, sigma, ok
